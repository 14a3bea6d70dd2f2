"""The bus into the learner: synthetic transition batches from P publisher processes through a
real router into one subscriber that runs the learner's decode-and-insert path (the same
bounded inbox, wire.decode_transitions against the run's spec, sequence bookkeeping, replay
insert), on loopback.

    python benchmarks/bus_ingest.py --config configs/simple_spread.toml --publishers 8

Each publisher sends --messages messages of worker.batch_transitions transitions, as fast as
BLOCK congestion control lets it. Prints
    RESULT transitions_per_s=<sustained insert rate> lost=<messages missing by seq>
"""

from __future__ import annotations

import argparse
import os
import queue
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_zenoh import bus, codec, wire  # noqa: E402
from marl_zenoh import config as config_mod  # noqa: E402
from marl_zenoh.replay import JointReplay  # noqa: E402
from marl_zenoh.services.launcher import free_port  # noqa: E402
from marl_zenoh.specs import env_spec  # noqa: E402

PUBLISHER = """
import sys, time
sys.path.insert(0, {root!r})
from marl_zenoh import bus, codec, config as config_mod, wire
from marl_zenoh.specs import env_spec
from tests.helpers import random_transitions
cfg = config_mod.load({config!r})
spec = env_spec(cfg.env)
t = random_transitions({n}, spec, seed={i})
t.act[0][:] = 0.5  # stored actions lie in [0, 1]
keys = bus.Keys("ingest")
session = bus.open_client(bus.Link(({endpoint!r},)))
pub = bus.data_publisher(session, keys.transitions("p{i}"))
msgs = [wire.encode_transitions(wire.TransitionMsg("p{i}", "inc", s, s * {n}, t, []))
        for s in range(min({messages}, 50))]
print("ready", flush=True)
sys.stdin.readline()
for s in range({messages}):
    data = msgs[s] if s < len(msgs) else wire.encode_transitions(
        wire.TransitionMsg("p{i}", "inc", s, s * {n}, t, []))
    pub.put(data)
if {flush}:
    bus.flush(session, keys.status)
session.close()
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--publishers", type=int, default=8)
    ap.add_argument("--messages", type=int, default=300, help="per publisher")
    ap.add_argument("--no-flush", action="store_true",
                    help="close each session right after its last put, unflushed")  # fmt: skip
    a = ap.parse_args()
    cfg = config_mod.load(a.config)
    spec = env_spec(cfg.env)
    n = cfg.worker.batch_transitions
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    router = subprocess.Popen([sys.executable, "-m", "marl_zenoh.services.cli",
                               "router", "--listen",
                               endpoint], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)  # fmt: skip
    pubs: list[subprocess.Popen[str]] = []
    session = None
    try:
        session = bus.open_client(bus.Link((endpoint,)))
        inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(4096)  # the learner's bound
        sub = bus.subscribe(session, bus.Keys("ingest").all_transitions,
                            lambda k, d: inbox.put((k, d)))  # fmt: skip
        # The learner's status queryable, which a publisher's flush asks before closing.
        served = bus.serve(session, bus.Keys("ingest").status, lambda: b"{}")
        replay = JointReplay(spec, 200_000)
        for i in range(a.publishers):
            code = PUBLISHER.format(root=str(ROOT), config=a.config, n=n, i=i,
                                    endpoint=endpoint, messages=a.messages,
                                    flush=not a.no_flush)  # fmt: skip
            pubs.append(subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env,
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         text=True))  # fmt: skip
        for p in pubs:
            assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        time.sleep(0.5)  # let the subscriptions reach every publisher through the router
        last_seq: dict[str, int] = {}
        lost = refused = inserted = 0
        expected = a.publishers * a.messages
        start = time.perf_counter()
        for p in pubs:
            assert p.stdin is not None
            p.stdin.write("go\n")
            p.stdin.flush()
        received = 0
        while received < expected:
            try:
                _, data = inbox.get(timeout=30)
            except queue.Empty:
                break
            received += 1
            try:
                msg = wire.decode_transitions(data, spec)
            except codec.WireError:
                refused += 1
                continue
            lost += msg.seq - last_seq.get(msg.worker, -1) - 1
            last_seq[msg.worker] = msg.seq
            replay.add(msg.transitions)
            inserted += len(msg.transitions)
        wall = time.perf_counter() - start
        lost += expected - received
        del sub, served
    finally:
        for p in pubs:
            p.wait(60)
        if session is not None:
            session.close()
        router.terminate()
        router.wait(10)
    print(
        f"{a.publishers} publishers x {a.messages} messages of {n} transitions "
        f"({Path(a.config).stem}); {received} received, {refused} refused, {wall:.2f} s"
    )
    print(f"RESULT transitions_per_s={inserted / wall:.0f} lost={lost}")
    return 0 if lost == 0 and refused == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
