"""Faults with real processes on loopback (issue 9): stopped, cut, killed and restarted peers,
and clients that send poison. Each test is one small run; docs/robustness.md has the numbers.

Budgets are small: the learner marks a worker silent after 2 s here (5 s by default).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import torch

from marl_zenoh import bus, control, wire
from marl_zenoh import config as config_mod
from marl_zenoh.specs import env_spec
from tests.helpers import (
    ROOT,
    WorkerMetrics,
    fast_learner_args,
    fast_worker_args,
    free_port,
    random_transitions,
    status,
    until,
    wait_for,
)


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


# ---------------------------------------------------------------------------------------------
# a stopped worker, a cut link, fake workers: no peer stalls the learner


def test_sigstopped_worker_costs_only_its_share(procs, router, client, endpoint, small_config,
                                                tmp_path) -> None:  # fmt: skip
    procs("learner", fast_learner_args(small_config, endpoint, tmp_path / "run"))
    w0 = procs("w0", fast_worker_args(small_config, endpoint, "w0"))
    procs("w1", fast_worker_args(small_config, endpoint, "w1"))
    st = until(client, lambda s: s["updates"] > 50 and len(s["workers"]) == 2, "training")
    os.kill(w0.popen.pid, signal.SIGSTOP)
    stopped = time.monotonic()
    try:
        # Status keeps answering and updates go on while w0 is stopped; w0 is marked gone
        # once it has held credit silently for worker_timeout_s (2 s).
        worst, gone_after, before = 0.0, None, st["updates"]
        # Until w0 is marked gone and w1 alone has fed 100 more updates, or 8 s.
        while time.monotonic() - stopped < 8.0:
            t = time.monotonic()
            st = status(client)
            worst = max(worst, time.monotonic() - t if st else 99.0)
            if st and gone_after is None and not st["workers"]["w0"]["alive"]:
                gone_after = time.monotonic() - stopped
            if gone_after is not None and st and st["updates"] - before > 100:
                break
        updates_during = st["updates"] - before
    finally:
        os.kill(w0.popen.pid, signal.SIGCONT)
    assert worst < 1.0, f"a status query took {worst:.2f} s"
    assert gone_after is not None and gone_after < 4.5, gone_after
    assert updates_during > 100, updates_during
    assert st["workers"]["w1"]["alive"]
    # Back: w0 sends again and is alive, with nothing lost and no gap blamed on it.
    st = until(client, lambda s: s["workers"]["w0"]["alive"]
               and s["workers"]["w0"]["transitions"] > st["workers"]["w0"]["transitions"],
               "w0 back after SIGCONT", 30)  # fmt: skip
    assert all(w["gaps"] == 0 for w in st["workers"].values()), st["workers"]
    assert st["rejected"] == {}


NS = "marlchaos"


def _sh(*cmd: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=10)


@pytest.fixture
def netns() -> Iterator[tuple[str, str]]:
    """A network namespace joined to this one by a veth pair: (router address, namespace)."""
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command")
    name = f"{NS}{os.getpid() % 10000}"
    host, peer = f"vh{os.getpid() % 10000}", f"vp{os.getpid() % 10000}"
    net = f"10.{200 + os.getpid() % 50}.{os.getpid() % 250}"
    steps = [
        ["ip", "netns", "add", name],
        ["ip", "link", "add", host, "type", "veth", "peer", "name", peer],
        ["ip", "link", "set", peer, "netns", name],
        ["ip", "addr", "add", f"{net}.1/30", "dev", host],
        ["ip", "link", "set", host, "up"],
        ["ip", "netns", "exec", name, "ip", "addr", "add", f"{net}.2/30", "dev", peer],
        ["ip", "netns", "exec", name, "ip", "link", "set", peer, "up"],
        ["ip", "netns", "exec", name, "ip", "link", "set", "lo", "up"],
    ]
    try:
        for step in steps:
            out = _sh(*step)
            if out.returncode != 0:
                pytest.skip(f"network namespaces unavailable: {' '.join(step)}: {out.stderr}")
        yield f"{net}.1", name
    finally:
        _sh("ip", "netns", "del", name)
        _sh("ip", "link", "del", host)


def test_partitioned_worker_costs_only_its_share(procs, netns, small_config, tmp_path) -> None:
    address, ns = netns
    endpoint = f"tcp/{address}:{free_port()}"
    router = procs("router", ["router", "--listen", endpoint])
    wait_for(lambda: "router ready" in router.output(), 30, "the router")
    session = bus.open_client(bus.Link((endpoint,), wait_s=10))
    log = (tmp_path / "cut.log").open("wb")
    inside = subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, "-m", "marl_zenoh.services.cli",
         *fast_worker_args(small_config, endpoint, "cut")],
        cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True,
    )  # fmt: skip
    try:
        procs("learner", fast_learner_args(small_config, endpoint, tmp_path / "run"))
        procs("w0", fast_worker_args(small_config, endpoint, "w0"))
        st = until(session, lambda s: s["updates"] > 50 and all(
            s["workers"].get(w, {}).get("transitions", 0) > 0 for w in ("w0", "cut")),
            "training with the worker in the namespace", 90)  # fmt: skip
        peer = _sh("ip", "netns", "exec", ns, "ip", "-o", "link").stdout
        dev = next(p.split(":")[1].strip().split("@")[0] for p in peer.splitlines()
                   if "lo:" not in p)  # fmt: skip
        _sh("ip", "netns", "exec", ns, "ip", "link", "set", dev, "down")
        cut_at, before = time.monotonic(), st["updates"]
        worst, gone_after = 0.0, None
        try:
            # Until the learner has dropped the cut worker and trained on without it, or 12 s.
            while time.monotonic() - cut_at < 12.0:
                t = time.monotonic()
                st = status(session)
                worst = max(worst, time.monotonic() - t if st else 99.0)
                if st and gone_after is None and not st["workers"]["cut"]["alive"]:
                    gone_after = time.monotonic() - cut_at
                if gone_after is not None and st and st["updates"] - before > 150:
                    break
        finally:
            _sh("ip", "netns", "exec", ns, "ip", "link", "set", dev, "up")
        assert worst < 1.0, f"a status query took {worst:.2f} s during the cut"
        assert gone_after is not None and gone_after < 4.5, gone_after
        assert st["updates"] - before > 150, st["updates"] - before
        assert st["workers"]["w0"]["alive"] and st["workers"]["w0"]["gaps"] == 0
        # The healthy worker was never dropped: its epoch never changed, so no rejoin log.
        st = until(session, lambda s: s["workers"]["cut"]["alive"], "the cut worker back", 60)
        assert st["workers"]["w0"]["gaps"] == 0
    finally:
        os.killpg(inside.pid, signal.SIGKILL)
        inside.wait(10)
        log.close()
        session.close()


def test_fake_worker_tokens_do_not_starve_the_learner(procs, router, client, endpoint,
                                                      small_config, tmp_path) -> None:  # fmt: skip
    procs("learner", fast_learner_args(small_config, endpoint, tmp_path / "run",
                                       "--set", "learner.max_workers=64"))  # fmt: skip
    procs("w0", fast_worker_args(small_config, endpoint, "w0"))
    until(client, lambda s: s["updates"] > 20, "training")
    tokens = [bus.declare_token(client, bus.Keys("default").alive("worker", f"fake{i}"))
              for i in range(400)]  # fmt: skip
    try:
        # Tokens alone are held apart, at most max_workers of them; none is booked or credited.
        st = until(client, lambda s: s["rejected"].get("too_many_tokens", 0) > 0, "the cap", 20)
        assert st["unverified_tokens"] <= 64 and set(st["workers"]) == {"w0"}
        before = st["updates"]
        st = until(client, lambda s: s["updates"] > before + 100, "updates with 400 fakes", 30)
        assert st["workers"]["w0"]["alive"] and set(st["workers"]) == {"w0"}
    finally:
        for t in tokens:
            t.undeclare()


# ---------------------------------------------------------------------------------------------
# kills and restarts keep the books true


def test_kills_and_restarts(procs, router, client, endpoint, small_config, tmp_path) -> None:
    run_dir = tmp_path / "run"
    every = ("--set", "learner.checkpoint_every_s=1.0")  # something to resume after SIGKILL
    learner = procs("learner", fast_learner_args(small_config, endpoint, run_dir, *every))
    w0 = procs("w0", fast_worker_args(small_config, endpoint, "w0"))
    procs("w1", fast_worker_args(small_config, endpoint, "w1"))
    st = until(client, lambda s: s["updates"] > 20 and len(s["workers"]) == 2, "training")

    # SIGKILL a worker: noticed at once, nothing lost on the other.
    w0.kill()
    killed = time.monotonic()
    until(client, lambda s: not s["workers"]["w0"]["alive"], "w0 gone", 10)
    assert time.monotonic() - killed < 2.0

    # SIGKILL the learner, resume: versions continue, w1 is back, no gap counted for what it
    # sent to the learner before.
    version = until(client, lambda s: s["version"] > st["version"], "a newer version")["version"]
    wait_for(lambda: (run_dir / "checkpoint.pt").exists(), 30, "a periodic checkpoint")
    os.killpg(learner.popen.pid, signal.SIGKILL)
    learner.popen.wait(10)
    learner = procs(
        "learner2", fast_learner_args(small_config, endpoint, run_dir, "--resume", *every)
    )
    st = until(client, lambda s: s["workers"].get("w1", {}).get("transitions", 0) > 0,
               "w1 back with the resumed learner", 60)  # fmt: skip
    assert st["version"] >= 1 and st["workers"]["w1"]["gaps"] == 0
    assert st["version"] > 0 and st["learner"]
    resumed_version = st["version"]
    st = until(client, lambda s: s["workers"]["w1"]["version"] >= resumed_version,
               "w1 acting with the resumed learner's weights", 30)  # fmt: skip

    # Restart the router on the same port: everyone reconnects.
    router.kill()
    new_router = procs("router2", ["router", "--listen", endpoint])
    wait_for(lambda: "router ready" in new_router.output(), 30, "the new router")
    before = st["workers"]["w1"]["transitions"]
    st = until(client, lambda s: s["workers"]["w1"]["transitions"] > before + 500,
               "data after the router restart", 60)  # fmt: skip
    assert st["workers"]["w1"]["gaps"] == 0, st["workers"]["w1"]
    assert version > 0


# ---------------------------------------------------------------------------------------------
# clients that send poison: nothing crashes, stops or hijacks the run


def test_poison_is_refused_and_counted(procs, router, client, endpoint, small_config, tmp_path,
                                       secret) -> None:  # fmt: skip
    learner = procs("learner", fast_learner_args(small_config, endpoint, tmp_path / "run"))
    w0 = procs("w0", fast_worker_args(small_config, endpoint, "w0"))
    metrics = WorkerMetrics(client)
    st = until(client, lambda s: s["updates"] > 20, "training")
    keys = bus.Keys("default")
    spec = env_spec(config_mod.load(small_config).env)

    def signed(key: str, data: bytes) -> None:  # a worker's message, signed with the secret
        bus.put(bus.data_publisher(client, key), data, secret.tag(key, data))

    # 3 bytes on ctl/stop, a forged stop, forged weights with the learner's id and a huge
    # version, a forged credit grant: all unsigned; the workers go on.
    forged = wire.encode_weights(
        wire.WeightsMsg(
            10**12, 0, st["spec"], st["learner"], {"all": [{"w": np.zeros(1, np.float32)}]}
        )
    )
    stop_pub = bus.control_publisher(client, keys.ctl("stop"))
    credit_pub = bus.control_publisher(client, keys.ctl("credit"))
    weights_pub = bus.broadcast_publisher(client, keys.weights)

    def forge() -> None:  # control goes best-effort (DROP): send again until it is counted
        stop_pub.put(b"abc")
        stop_pub.put(control.encode_json({"reason": "forged", "learner": st["learner"]}))
        weights_pub.put(forged)
        grant = {"learner": st["learner"], "workers": {"w0": [99, 10**9]}}
        credit_pub.put(control.encode_json(grant))

    forge()

    # Transitions: a huge finite return, absurd actions, a negative episode length, a seq jump,
    # 3.9 MiB of nested empty arrays, one unsigned message, one beyond the credit of its epoch.
    evil = keys.transitions("evil")

    def batch(seq: int, **change: Any) -> bytes:
        t = random_transitions(4, spec=spec)
        episodes = change.pop("episodes", [])
        if "act" in change:
            t.act[0][:] = change.pop("act")
        credit = change.pop("credit", ("", 0))
        return wire.encode_transitions(
            wire.TransitionMsg("evil", "i1", seq, 0, t, episodes, 1, credit)
        )

    signed(evil, batch(0))
    signed(evil, batch(1, episodes=[(25, (1.7e308,) * spec.n_agents)]))
    signed(evil, batch(2, act=7.5))
    signed(evil, batch(3, episodes=[(-3, (0.0,) * spec.n_agents)]))
    signed(evil, batch(10**6))
    nested = msgpack.packb([[]] * 60000)  # within the object bound: decoded, then refused
    big = b"\x81\xa6schema\xdd" + (4_000_000).to_bytes(4, "big") + b"\x90" * 4_000_000
    rss_before = rss_mb(learner.popen.pid)
    signed(evil, big)
    signed(evil, nested)
    bus.data_publisher(client, evil).put(batch(4))  # unsigned
    signed(evil, batch(10**6 + 1, credit=(st["learner"], 0)))  # never granted any
    want = {"bad_value": 2, "act_range": 1, "seq_jump": 1, "too_large": 1, "bad_type": 1,
            "bad_signature": 1, "over_credit": 1}  # fmt: skip
    st = until(client, lambda s: s["rejected"] == want, f"refusals {want}", 30)
    assert st["workers"]["evil"]["transitions"] == 4  # the one good message
    assert rss_mb(learner.popen.pid) - rss_before < 60

    # A rogue reply on the status queryable: the monitor shows the real one.
    rogue = client.declare_queryable(keys.status, lambda q: q.reply(keys.status, b'{"state": 1}'))
    out = subprocess.run(
        [sys.executable, "-m", "marl_zenoh.services.cli",
         "monitor", "--connect", endpoint, "--once",
         "--json", "--window", "0.5"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    rogue.undeclare()
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    assert '"bad_type"' in out.stdout or '"missing_field"' in out.stdout

    # The worker refused each forgery, counted by reason, and kept training within its bound.
    def refused() -> bool:
        forge()
        return (metrics.received("w0", "stop").get("bad_signature", 0) >= 2
                and metrics.received("w0", "credit").get("bad_signature", 0) >= 1
                and metrics.received("w0", "weights").get("bad_signature", 0) >= 1)  # fmt: skip

    wait_for(refused, 30, "the worker's refusals in its metrics", every=0.5)
    before = status(client)
    assert before is not None
    st = until(client, lambda s: s["updates"] > before["updates"] + 50, "training goes on")
    assert w0.popen.poll() is None and learner.popen.poll() is None
    w = st["workers"]["w0"]
    assert w["version"] <= st["version"] and w["transitions"] <= w["limit"] + 50
    assert st["transitions"] <= 500 + st["updates"] * 64 / 4.0 + 2000 + 50


def test_learner_checkpoints_on_a_crash_and_reports_nan(tmp_path, small_config) -> None:
    """A learner whose update raises still writes its final checkpoint; NaN metrics are
    reported as null and counted, never a crash (control.encode_json has no NaN)."""
    from marl_zenoh.services.learner import Learner
    from marl_zenoh.services.runtime import StopFlag

    class Pub:
        def __init__(self) -> None:
            self.sent: list[bytes] = []

        def put(self, data: bytes, attachment: Any = None) -> None:
            self.sent.append(data)

    cfg = config_mod.load(small_config, ["learner.learning_starts=1"])
    learner = Learner(cfg, bus.Keys("t"), tmp_path, session=None)
    learner.weights_pub = learner.credit_pub = learner.stop_pub = Pub()
    metrics = learner.metrics_pub = Pub()
    learner.core.add(random_transitions(64, spec=learner.spec))
    learner.progress.loss_sums, learner.progress.loss_counts = (
        {"all/critic_loss": float("nan")},
        {"all/critic_loss": 1},
    )
    with (tmp_path / "m.jsonl").open("w") as f:
        learner.record_metrics(f)
    assert learner.non_finite == 1 and b"null" in metrics.sent[-1]

    def boom() -> dict[str, float]:
        raise FloatingPointError("a NaN in the update")

    learner.core.update = boom  # type: ignore[method-assign]
    learner.core.ready = lambda: True  # type: ignore[method-assign]
    with pytest.raises(FloatingPointError):
        learner.run(StopFlag())
    assert (tmp_path / "checkpoint.pt").exists()
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["format"] == 2


def test_two_learners_on_one_run_are_refused(procs, router, client, endpoint, small_config,
                                             tmp_path) -> None:  # fmt: skip
    procs("learner", fast_learner_args(small_config, endpoint, tmp_path / "a"))
    until(client, lambda s: s["state"], "the first learner")
    second = procs("learner2", fast_learner_args(small_config, endpoint, tmp_path / "b"))
    assert second.wait(60) == 2
    assert "already has a learner" in second.output() and "Traceback" not in second.output()
