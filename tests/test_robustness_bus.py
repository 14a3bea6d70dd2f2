"""Attacks on the bus with real processes on loopback: two learners racing for one run, a flood
of large junk on a worker's transitions key, replayed signed control (ctl/credit, ctl/scale),
and a flood of liveliness tokens under alive/worker/*. docs/robustness.md has the rows."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import torch

from marl_zenoh import bus, codec, control, signing, wire
from tests.helpers import (
    ROOT,
    WorkerMetrics,
    fast_learner_args,
    fast_worker_args,
    status,
    until,
    wait_for,
)

KEYS = bus.Keys("default")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if "error:" in line]


# ---------------------------------------------------------------------------------------------
# one learner per run


def test_two_learners_started_together_one_gives_up_before_writing(
    procs, router, client, endpoint, small_config, tmp_path
) -> None:
    """Both share one run dir and start a second apart, inside the window in which each used to
    find no learner token and go on: exactly one keeps the run; the other exits 2 with one
    line, before writing anything, and the run's checkpoint is the survivor's."""
    run_dir = tmp_path / "run"
    a = procs("learner-a", fast_learner_args(small_config, endpoint, run_dir))
    time.sleep(1.0)  # the attack's stagger, not a wait for an event
    b = procs("learner-b", fast_learner_args(small_config, endpoint, run_dir))
    loser = wait_for(
        lambda: next((p for p in (a, b) if p.popen.poll() is not None), None),
        45,
        "one of the two learners to give up",
    )
    winner = b if loser is a else a
    assert loser.wait(5) == 2, loser.output()[-2000:]
    out = loser.output()
    assert "Traceback" not in out
    lines = error_lines(out)
    assert len(lines) == 1 and "already has a learner" in lines[0], out[-2000:]
    assert not (run_dir / "checkpoint.pt").exists()  # the loser wrote none

    procs("w0", fast_worker_args(small_config, endpoint, "w0"))
    st = until(client, lambda s: s["updates"] > 20, "the survivor training")
    assert winner.popen.poll() is None
    winner.signal(signal.SIGINT)
    assert winner.wait(60) == 130, winner.output()[-2000:]
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert ckpt["counters"]["updates"] >= st["updates"]


# ---------------------------------------------------------------------------------------------
# a worker slot floods its own transitions key with large junk


def test_a_flood_of_large_junk_keeps_the_learners_memory_bounded(
    procs, router, client, endpoint, small_config, tmp_path, secret
) -> None:
    learner = procs("learner", fast_learner_args(small_config, endpoint, tmp_path / "run"))
    procs("w0", fast_worker_args(small_config, endpoint, "w0"))
    st = until(client, lambda s: s["updates"] > 20, "training")
    pid = learner.popen.pid
    base = rss_mb(pid)
    junk = os.urandom(60 << 20)  # unsigned: the login, not the run secret
    # Three senders at once, each its own session, as fast as BLOCK lets them.
    links = [bus.open_client(bus.Link((endpoint,), wait_s=10)) for _ in range(3)]
    each = 8  # 1.4 GB in all: far past the bound the test allows (400 MB over the base)
    sent = each * len(links)

    def flood(session: Any) -> None:
        pub = bus.data_publisher(session, KEYS.transitions("junk"))  # BLOCK, as a worker's
        for _ in range(each):
            pub.put(junk)

    threads = [threading.Thread(target=flood, args=(s,), daemon=True) for s in links]
    for t in threads:
        t.start()
    peak = base
    try:
        while any(t.is_alive() for t in threads):
            peak = max(peak, rss_mb(pid))
            threads[0].join(0.05)
    finally:
        for t in threads:
            t.join(60)
        for s in links:
            s.close()
    st = until(client, lambda s: sum(s["rejected"].values()) >= sent, "every junk counted", 120)
    peak = max(peak, rss_mb(pid))
    print(f"learner RSS {base:.0f} -> peak {peak:.0f} MB")
    # 3.6 GB went by (before the inbox was bounded in bytes: 350 -> 2188 MB); it holds at most
    # 256 MiB, and junk over the size a transitions message may have never enters it.
    assert peak - base < 400, f"learner RSS {base:.0f} -> {peak:.0f} MB"
    before = st
    st = until(client, lambda s: s["updates"] > before["updates"] + 50
               and s["workers"]["w0"]["transitions"] > before["workers"]["w0"]["transitions"],
               "training after the flood")  # fmt: skip
    # Refused by size, before any signature is computed over 60 MB.
    assert st["rejected"] == {"too_large": sent}, st["rejected"]


# ---------------------------------------------------------------------------------------------
# replayed signed control


def test_a_replayed_credit_grant_is_refused_and_costs_nothing(
    procs, router, client, endpoint, small_config, tmp_path, secret
) -> None:
    """A client without the secret captures one signed ctl/credit and replays it every 2 ms:
    the worker refuses every copy (counted `replayed`) and keeps sending within fresh credit."""
    procs("learner", fast_learner_args(small_config, endpoint, tmp_path / "run"))
    procs("w0", fast_worker_args(small_config, endpoint, "w0"))
    metrics = WorkerMetrics(client)
    until(client, lambda s: s["updates"] > 20, "training")
    captured: list[tuple[bytes, bytes | None]] = []
    sub = bus.subscribe_signed(client, KEYS.ctl("credit"), lambda k, d, t: captured.append((d, t)))
    data, tag = wait_for(lambda: captured and captured[0], 10, "a credit grant to capture")
    del sub
    assert tag is not None  # signed: the replayer cannot make one, only repeat it
    pub = bus.control_publisher(client, KEYS.ctl("credit"))
    stop = threading.Event()

    def replay() -> None:
        while not stop.wait(0.002):  # the attack's cadence
            bus.put(pub, data, tag)

    before = status(client)
    assert before is not None
    replayer = threading.Thread(target=replay, daemon=True)
    replayer.start()
    try:
        wait_for(lambda: metrics.received("w0", "credit").get("replayed", 0) >= 300, 30,
                 "the worker to refuse the replays")  # fmt: skip
        w0 = before["workers"]["w0"]["transitions"]
        st = until(client, lambda s: s["workers"]["w0"]["transitions"] > w0 + 1000,
                   "w0 sending during the replay", 30)  # fmt: skip
    finally:
        stop.set()
        replayer.join(5)
    received = metrics.received("w0", "credit")
    assert received.get("accepted", 0) > 0 and received.get("bad_signature", 0) == 0, received
    assert st["rejected"] == {}, st["rejected"]


def scale(endpoint: str, run: str, n: int, secret: Path) -> subprocess.CompletedProcess[str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in (signing.SECRET_ENV, signing.SECRET_FILE_ENV)
    }
    env[signing.SECRET_FILE_ENV] = str(secret)
    cmd = [sys.executable, "-m", "marl_zenoh.services.cli", "scale", str(n), "--run", run,
           "--connect", endpoint, "--wait", "10"]  # fmt: skip
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60, env=env)


def test_a_replayed_scale_request_is_refused(
    procs, small_config, tmp_path, endpoint, monkeypatch
) -> None:
    monkeypatch.delenv(signing.SECRET_ENV, raising=False)  # `marl up` makes the run's secret
    monkeypatch.delenv(signing.SECRET_FILE_ENV, raising=False)
    run_dir = tmp_path / "run"
    up = procs("up", ["up", "--config", str(small_config), "--workers", "1", "--run", "sc",
                      "--run-dir", str(run_dir), "--listen", endpoint])  # fmt: skip
    wait_for(lambda: "started worker w0" in up.output(), 60, "marl up to start its worker")
    keys = bus.Keys("sc")
    session = bus.open_client(bus.Link((endpoint,), wait_s=10))
    try:
        requests: list[tuple[bytes, bytes | None]] = []
        acks: list[dict[str, Any]] = []
        subs = [
            bus.subscribe_signed(session, keys.ctl("scale"),
                                 lambda _k, d, t: requests.append((d, t))),
            bus.subscribe(session, keys.ctl("scale_ack"),
                          lambda _k, d: acks.append(control.decode_json(d))),
        ]  # fmt: skip
        assert scale(endpoint, "sc", 2, run_dir / "run.secret").returncode == 0
        wait_for(lambda: "started worker w1" in up.output(), 30, "the second worker")
        assert scale(endpoint, "sc", 1, run_dir / "run.secret").returncode == 0
        data, tag = wait_for(lambda: requests and requests[0], 10, "the captured request")
        ident = control.decode_json(data)["request"]
        bus.put(bus.request_publisher(session, keys.ctl("scale")), data, tag)
        refusal = wait_for(
            lambda: next((a for a in acks if a.get("request") == ident and "refused" in a), None),
            20,
            "the launcher's refusal of the replay",
        )
        assert refusal["refused"] == "replayed", refusal
        assert "started worker w2" not in up.output()
        del subs
    finally:
        session.close()
    up.signal(signal.SIGINT)
    assert up.wait(60) == 130, up.output()[-2000:]


def test_empty_messages_from_a_client_without_credentials_end_nothing(
    procs, small_config, tmp_path, endpoint, monkeypatch
) -> None:
    """Under `marl up` (a plain router, a run secret): a message and then an empty one on one
    transitions key, and an empty message on every topic, from a client holding nothing. The
    run goes on training, every process alive."""
    monkeypatch.delenv(signing.SECRET_ENV, raising=False)
    monkeypatch.delenv(signing.SECRET_FILE_ENV, raising=False)
    run_dir = tmp_path / "run"
    up = procs("up", ["up", "--config", str(small_config), "--workers", "1", "--run", "e",
                      "--run-dir", str(run_dir), "--listen", endpoint])  # fmt: skip
    keys = bus.Keys("e")
    session = bus.open_client(bus.Link((endpoint,), wait_s=10))
    try:
        st = wait_for(lambda: (s := status(session, "e")) and s["updates"] > 5 and s,
                      120, "training")  # fmt: skip
        for _ in range(3):
            pub = bus.data_publisher(session, keys.transitions("x"))
            pub.put(b"\x81\xa6schema\x01")
            pub.put(b"")
            for key in (keys.transitions("w0"), keys.weights, keys.ctl("credit"),
                        keys.ctl("stop"), keys.ctl("scale"), keys.metrics("worker/w0"),
                        keys.metrics("eval"), keys.status):  # fmt: skip
                bus.data_publisher(session, key).put(b"")
        bus.flush(session, keys.status)
        before = st["updates"]
        st = wait_for(lambda: (s := status(session, "e")) and s["updates"] > before + 20 and s,
                      60, "training after the empty messages")  # fmt: skip
        assert st["rejected"].get("internal", 0) == 0, st["rejected"]
        assert st["rejected"].get("not_msgpack", 0) >= 6, st["rejected"]
        assert st["workers"]["w0"]["alive"] and st["workers"]["w0"]["gaps"] == 0
        assert up.popen.poll() is None
    finally:
        session.close()
    up.signal(signal.SIGINT)
    assert up.wait(60) == 130, up.output()[-2000:]
    for log in [up.output(), *((run_dir / "logs").glob("*.log"))]:
        assert "Traceback" not in (log if isinstance(log, str) else log.read_text())


# ---------------------------------------------------------------------------------------------
# a flood of liveliness tokens: ghost workers


def test_ghost_worker_tokens_get_no_credit(
    procs, router, client, endpoint, small_config, tmp_path, secret
) -> None:
    """200 tokens under alive/worker/* from one client: no ghost is booked or named in any
    credit grant, and the real workers keep their credit past the silent timeout."""
    procs("learner", fast_learner_args(small_config, endpoint, tmp_path / "run"))
    procs("w0", fast_worker_args(small_config, endpoint, "w0"))
    procs("w1", fast_worker_args(small_config, endpoint, "w1"))
    until(client, lambda s: all(s["workers"].get(w, {}).get("transitions", 0) > 0
                                for w in ("w0", "w1")), "both workers sending")  # fmt: skip
    named: set[str] = set()  # every worker id any credit grant names
    sub = bus.subscribe(client, KEYS.ctl("credit"),
                        lambda k, d: named.update(control.decode_json(d)["workers"]))  # fmt: skip
    ghosts = [f"ghost{i}" for i in range(200)]
    tokens = [bus.declare_token(client, KEYS.alive("worker", g)) for g in ghosts]
    try:
        st = until(client, lambda s: len(s["workers"]) + s.get("unverified_tokens", 0) >= 202,
                   "the learner to see every token", 30)  # fmt: skip
        assert set(st["workers"]) == {"w0", "w1"}, sorted(st["workers"])[:10]
        before = {w: st["workers"][w]["transitions"] for w in ("w0", "w1")}
        # Past the silent timeout (2 s) the real workers still hold credit and send.
        st = until(client, lambda s: all(s["workers"][w]["transitions"] > before[w] + 1000
                                         for w in before), "both workers sending amid ghosts",
                   40)  # fmt: skip
        assert set(st["workers"]) == {"w0", "w1"}
        assert all(st["workers"][w]["alive"] for w in before)
    finally:
        for t in tokens:
            t.undeclare()
        del sub
    assert named.isdisjoint(ghosts), sorted(named & set(ghosts))[:10]


# ---------------------------------------------------------------------------------------------
# the same, in process: the pieces each row rests on


def test_size_and_header_are_checked_before_the_signature() -> None:
    from marl_zenoh.services.worker_inbox import Credit, Trust, WeightsInbox
    from marl_zenoh.specs import env_spec
    from tests.helpers import SPEC, random_transitions

    spec = env_spec(config_for_tests().env)
    limit = wire.max_transitions_bytes(SPEC)
    t = wire.encode_transitions(wire.TransitionMsg("w", "i", 0, 0, random_transitions(3, SPEC)))
    hello = wire.encode_hello(wire.HelloMsg("w", "i", "L", 1, 1))
    assert codec.peek_header(t, limit, ("transitions", "hello")) == "transitions"
    assert codec.peek_header(hello, limit, ("transitions", "hello")) == "hello"
    for junk, reason in [
        (b"", "not_msgpack"),
        (b"\x00\x01garbage", "not_msgpack"),
        (b"\x07" + os.urandom(999), "not_msgpack"),
        (b"\x93\x01\x02\x03", "bad_type"),
        (b"\x82\xa6schema\x01\xa4kindx", "bad_schema"),
        (b"\x82\xa6schema\x02\xa4kind\xa7weights", "bad_kind"),
        (b"\x80" * (limit + 1), "too_large"),
    ]:  # fmt: skip
        try:
            codec.peek_header(junk, limit, ("transitions", "hello"))
        except codec.WireError as e:
            assert e.reason == reason, (junk[:16], e)
        else:
            raise AssertionError(f"{junk[:16]!r} passed the header check")

    # The worker's handlers: an oversized credit and junk weights, wrongly signed, are refused
    # for what they are, before any signature is computed over them.
    trust = Trust(signing.Signer(b"secret"))
    credit = Credit("w", trust)
    credit.offer(KEYS.ctl("credit"), b" " * (control.MAX_CREDIT_BYTES + 1), b"x" * 32)
    assert credit.refused.snapshot() == {"too_large": 1}
    from marl_zenoh.rollout import joint_policy
    from marl_zenoh.roster import resolve

    cfg = config_for_tests()
    inbox = WeightsInbox(spec, joint_policy(0, spec, resolve(cfg, spec), "w"), trust)
    inbox.offer(KEYS.weights, b"\x00" * 1000, b"x" * 32)
    assert inbox.take(0) is None and inbox.refused.snapshot() == {"not_msgpack": 1}


def config_for_tests() -> Any:
    from marl_zenoh import config

    return config.load(ROOT / "configs/simple_speaker_listener.toml", ["algo.hidden=16"])


def test_control_is_taken_once() -> None:
    """Freshness by sender and counter: a replay is `replayed`; a sender that started before
    the receiver's horizon is `stale`; a newer counter or sender is taken."""
    from marl_zenoh.services.runtime import incarnation
    from marl_zenoh.services.worker_inbox import Credit, Trust

    fresh = signing.Freshness(since_ns=time.time_ns() - 10**9, most=2)
    me = incarnation()
    assert fresh.admit(me, 1) == "" and fresh.admit(me, 1) == "replayed"
    assert fresh.admit(me, 2) == ""
    assert fresh.admit(f"{time.time_ns() - 5 * 10**9}-00000000", 1) == "stale"
    assert fresh.admit("not-a-time", 1) == "stale"

    trust = Trust(signing.Signer(None))
    credit = Credit("w", trust)
    trust.learner = "L1"
    first = control.encode_credit("L1", 7, {"w": [1, 500]})
    credit.offer(KEYS.ctl("credit"), first)
    credit.offer(KEYS.ctl("credit"), control.encode_credit("L1", 8, {"w": [1, 900]}))
    for _ in range(3):
        credit.offer(KEYS.ctl("credit"), first)  # the old, lower limit again
    assert credit.received.snapshot() == {"accepted": 2, "replayed": 3}
    assert credit.state() == (("L1", 1), 900)


def test_a_token_alone_gets_no_books_and_a_replayed_hello_is_refused(tmp_path: Path) -> None:
    from marl_zenoh.services.learner import Learner

    cfg = config_for_tests()
    learner = Learner(cfg, KEYS, tmp_path, session=None)
    grants: list[bytes] = []
    learner.credit_pub = None
    learner.put = lambda _pub, _key, data: grants.append(data)  # type: ignore[method-assign]

    def hello(worker: str, counter: int, inc: str = "1-a", learner_id: str = "") -> None:
        msg = wire.HelloMsg(worker, inc, learner_id or learner.incarnation, counter, 1)
        learner.handle(KEYS.transitions(worker), wire.encode_hello(msg))

    for i in range(cfg.learner.max_workers + 10):
        learner.on_alive(KEYS.alive("worker", f"ghost{i}"), True)
    learner.on_alive(KEYS.alive("worker", "w0"), True)  # past the cap: its token is not held
    learner.grant_credit(force=True)
    assert learner.workers == {} and len(learner.tokens) == cfg.learner.max_workers
    assert control.decode_json(grants[-1])["workers"] == {}
    hello("w0", 1)  # a valid message: booked, credited
    hello("w0", 1)  # the same again
    hello("w0", 2, learner_id="another")
    learner.grant_credit(force=True)
    assert list(control.decode_json(grants[-1])["workers"]) == ["w0"]
    assert learner.rejected.snapshot() == {"replayed": 1, "other_learner": 1}
    assert learner.refused_ids.snapshot() == {"too_many_tokens": 11}
    hello("w0", 1, inc="2-b")  # a new incarnation of w0
    hello("w0", 9, inc="1-a")  # the earlier one's, replayed
    assert learner.rejected.snapshot() == {"replayed": 1, "other_learner": 1, "stale": 1}
    assert learner.workers["w0"].hellos == 2


def test_the_stop_is_repeated_while_a_worker_may_still_be_listening(
    client: Any, endpoint: str, tmp_path: Path
) -> None:
    """ctl/stop is DROP, so the learner sends copies while a worker's token is there (one that
    is stopped or slow to leave) and ends the repeats once no worker or evaluator is left."""
    from marl_zenoh.services import learner as learner_mod

    copies: list[bytes] = []
    watcher = bus.open_client(bus.Link((endpoint,), wait_s=10))
    try:
        sub = bus.subscribe(watcher, KEYS.ctl("stop"), lambda _key, data: copies.append(data))
        learner = learner_mod.Learner(config_for_tests(), KEYS, tmp_path, session=client)
        learner.connect()

        def send_stop() -> float:
            copies.clear()
            t = time.monotonic()
            learner.send_stop()
            return time.monotonic() - t

        assert send_stop() < learner_mod.STOP_EVERY_S  # nobody listens: one copy
        wait_for(lambda: copies, 5, "the copy")
        token = bus.declare_token(watcher, KEYS.alive("worker", "w0"))  # a worker that stays
        wait_for(lambda: learner.listeners_left(), 5, "the learner to see the worker's token")
        took = send_stop()
        assert took >= (learner_mod.STOP_REPEATS - 1) * learner_mod.STOP_EVERY_S, took
        wait_for(lambda: len(copies) == learner_mod.STOP_REPEATS, 5, "every copy")
        assert all(control.decode_stop(c)[0] == learner.incarnation for c in copies)
        token.undeclare()
        sub.undeclare()
    finally:
        watcher.close()


def test_a_stopped_workers_last_batch_arrives(procs, router, client, endpoint, small_config,
                                              tmp_path) -> None:  # fmt: skip
    """Ctrl-C on a worker, twice: the learner books every batch it sent, the last one
    too (closing a session drops what it still queues; the worker flushes first)."""
    import re

    procs("learner", fast_learner_args(small_config, endpoint, tmp_path / "run"))
    for i in range(2):
        ident = f"w{i}"
        worker = procs(ident, fast_worker_args(small_config, endpoint, ident))
        until(client, lambda s, w=ident: s["workers"].get(w, {}).get("transitions", 0) > 2000,
              f"{ident} sending")  # fmt: skip
        worker.signal(signal.SIGINT)
        assert worker.wait(60) == 130, worker.output()[-2000:]
        found = re.search(r"stopped \(.*\): (\d+) batches sent\n", worker.output())
        assert found, worker.output()[-2000:]
        sent = int(found.group(1))
        st = until(client, lambda s, w=ident, n=sent: s["workers"][w]["last_seq"] >= n - 1,
                   f"{ident}'s last batch", 10)  # fmt: skip
        assert st["workers"][ident]["last_seq"] == sent - 1 and st["workers"][ident]["gaps"] == 0


def test_a_publishers_last_message_arrives_when_it_flushes_before_closing(
    router, client, endpoint
) -> None:
    """20 rounds of 4 sessions at once, each putting 200 messages of 20 KB (reliable, BLOCK),
    flushing and closing at once: every session's last message arrives, every round. Closing
    without the flush drops what the session still queues (benchmarks/bus_ingest.py
    --no-flush lost the last messages in 5 of 8 runs)."""
    keys = bus.Keys("flush")
    got: dict[str, int] = {}
    lock = threading.Lock()

    def on(key: str, data: bytes) -> None:
        with lock:
            got[key] = max(got.get(key, -1), int.from_bytes(data[:4], "big"))

    sub = bus.subscribe(client, keys.all_transitions, on)
    bus.serve(client, keys.status, lambda: b"{}")
    body = os.urandom(20_000)

    def publish(name: str) -> None:
        session = bus.open_client(bus.Link((endpoint,)))
        pub = bus.data_publisher(session, keys.transitions(name))
        for i in range(200):
            pub.put(i.to_bytes(4, "big") + body)
        assert bus.flush(session, keys.status)
        session.close()

    for r in range(20):
        names = [f"r{r}p{i}" for i in range(4)]
        threads = [threading.Thread(target=publish, args=(n,)) for n in names]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        with lock:
            last = {n: got.get(keys.transitions(n), -1) for n in names}
        assert last == dict.fromkeys(names, 199), f"round {r}: {last}"
    del sub
