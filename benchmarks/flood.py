"""A flood of refused messages against a signed run: does the run go on?

A router, a learner and --workers workers with a run secret train on loopback; after a quiet
phase, one outside client without the secret sends tiny transitions messages (a valid msgpack
header, a bogus signature) as fast as it can, first on one key (an honest worker's own), then
spread over 100 made-up keys. Each phase prints the learner's updates/s, how long its status
took to answer (the worst of one query a second), the honest workers' messages taken, and
what the learner refused or dropped:

    python benchmarks/flood.py --config configs/simple_speaker_listener.toml --seconds 20 \
        --set algo.hidden=64 --set algo.batch_size=256

    RESULT phase=<quiet|one_key|many_keys> updates_per_s=... status_worst_s=... \
        honest_dropped=... refused_per_s=... flood_per_s=...

`honest_dropped` counts what the learner's books say it lost of the honest workers (seq gaps,
inbox_full on their keys): it must stay 0. The flooder shares the machine's cores with the
run, as a local attacker would.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_zenoh import bus, codec, control, signing  # noqa: E402
from marl_zenoh.services.launcher import free_port  # noqa: E402

FLOODER = """
import os, sys, time, msgpack
sys.path.insert(0, {root!r})
from marl_zenoh import bus, codec
keys = bus.Keys("flood")
session = bus.open_client(bus.Link(({endpoint!r},)))
names = {names!r}
pubs = [bus.data_publisher(session, keys.transitions(n)) for n in names]
data = msgpack.packb({{"schema": codec.SCHEMA, "kind": "transitions", "pad": "x" * 16}})
tag = os.urandom(32)
end = time.monotonic() + {seconds}
sent = 0
while time.monotonic() < end:
    for p in pubs:
        p.put(data, attachment=tag)
    sent += len(pubs)
print(sent, len(data), flush=True)
session.close()
"""


def marl(*args: str, env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    out = log.open("wb")
    return subprocess.Popen([sys.executable, "-m", "marl_zenoh.services.cli", *args], cwd=ROOT,
                            env=env, stdout=out, stderr=subprocess.STDOUT)  # fmt: skip


def status(session: Any, keys: bus.Keys, signer: signing.Signer) -> tuple[dict[str, Any], float]:
    """The learner's status and how long it took to come (a signed reply only)."""
    start = time.monotonic()
    for key, data, tag in bus.query_signed(session, keys.status, timeout_s=10.0):
        try:
            signer.check(key, data, tag)
            return control.decode_status(data), time.monotonic() - start
        except codec.WireError:
            continue
    return {}, time.monotonic() - start


def honest_losses(st: dict[str, Any], workers: list[str]) -> int:
    books = st.get("workers", {})
    return sum(int(books.get(w, {}).get("gaps", 0)) for w in workers)


def phase(name: str, seconds: float, session: Any, keys: bus.Keys, signer: signing.Signer,
          workers: list[str], flooder: subprocess.Popen[str] | None) -> dict[str, Any]:  # fmt: skip
    first, _ = status(session, keys, signer)
    start = time.monotonic()
    worst = 0.0
    while time.monotonic() - start < seconds:
        _, took = status(session, keys, signer)
        worst = max(worst, took)
        time.sleep(max(0.0, 1.0 - took))
    last, took = status(session, keys, signer)
    worst = max(worst, took)
    wall = time.monotonic() - start
    flood = 0
    if flooder is not None:
        out, _ = flooder.communicate(timeout=60)
        flood = int(out.split()[0]) if out.strip() else 0
    refused = sum(last["rejected"].values()) - sum(first["rejected"].values())
    inbox_full = last["rejected"].get("inbox_full", 0) - first["rejected"].get("inbox_full", 0)
    result = {
        "phase": name,
        "updates_per_s": round((last["updates"] - first["updates"]) / wall, 1),
        "status_worst_s": round(worst, 3),
        "honest_dropped": honest_losses(last, workers) - honest_losses(first, workers),
        "honest_messages": sum(
            last["workers"][w]["messages"] - first["workers"].get(w, {}).get("messages", 0)
            for w in workers
        ),
        "inbox_full": inbox_full,
        "refused_per_s": round(refused / wall),
        "flood_per_s": round(flood / wall),
    }
    print("RESULT " + " ".join(f"{k}={v}" for k, v in result.items()), flush=True)
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", default="configs/simple_speaker_listener.toml")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=20.0, help="per phase")
    ap.add_argument("--logs", default="runs/flood", help="the processes' logs and run dir")
    ap.add_argument("--set", action="append", default=[], help="a config override, for all")
    a = ap.parse_args()
    logs = Path(a.logs)
    logs.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    secret = secrets.token_hex(16)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", signing.SECRET_ENV: secret}
    keys = bus.Keys("flood")
    workers = [f"w{i}" for i in range(a.workers)]
    link = ["--connect", endpoint, "--run", "flood", *(x for v in a.set for x in ("--set", v))]
    procs = [marl("router", "--listen", endpoint, env=env, log=logs / "router.log")]
    session = None
    try:
        session = bus.open_client(bus.Link((endpoint,)))
        procs.append(marl("learner", "--config", a.config, *link, "--run-dir", str(logs / "run"),
                          "--set", "learner.learning_starts=1000", env=env,
                          log=logs / "learner.log"))  # fmt: skip
        for w in workers:
            procs.append(marl("worker", "--config", a.config, *link, "--id", w, env=env,
                              log=logs / f"{w}.log"))  # fmt: skip
        signer = signing.Signer(secret.encode())
        deadline = time.monotonic() + 300
        while True:  # training, every worker booked
            st, _ = status(session, keys, signer)
            if st and st["updates"] > 50 and all(w in st["workers"] for w in workers):
                break
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                raise SystemExit(f"the run did not start training: see {logs}")
            time.sleep(1.0)
        results = [phase("quiet", a.seconds, session, keys, signer, workers, None)]
        for name, names in [("one_key", [workers[0]]),
                            ("many_keys", [f"made-up-{i}" for i in range(100)])]:  # fmt: skip
            code = FLOODER.format(root=str(ROOT), endpoint=endpoint, names=names,
                                  seconds=a.seconds)  # fmt: skip
            flooder = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, text=True,
                                       stdout=subprocess.PIPE)  # fmt: skip
            results.append(phase(name, a.seconds, session, keys, signer, workers, flooder))
        quiet = results[0]["updates_per_s"] or 1e-9
        print(json.dumps({r["phase"]: round(r["updates_per_s"] / quiet, 2) for r in results}))
        return 0 if all(r["honest_dropped"] == 0 for r in results) else 1
    finally:
        if session is not None:
            session.close()
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()


if __name__ == "__main__":
    raise SystemExit(main())
