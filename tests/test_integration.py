"""Real processes over a real router on a free loopback port: learner, workers, monitor, up."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest

from marl_zenoh import bus, wire
from marl_zenoh import config as config_mod
from marl_zenoh.specs import env_spec
from tests.helpers import ROOT, learner_args, random_transitions, status, wait_for, worker_args

pytestmark = pytest.mark.process  # every test here runs a router and `marl` processes


def workers_where(session, pred, what: str, timeout: float = 60):
    def check():
        st = status(session)
        return st if st and pred(st) else None

    return wait_for(check, timeout, what)


def test_learner_and_workers(procs, router, client, endpoint, small_config, tmp_path) -> None:
    run_dir = tmp_path / "run"
    learner = procs("learner", learner_args(small_config, endpoint, run_dir))
    w0 = procs("w0", worker_args(small_config, endpoint, "w0"))
    w1 = procs("w1", worker_args(small_config, endpoint, "w1"))

    st = workers_where(
        client,
        lambda s: (
            s["updates"] > 0
            and len(s["workers"]) == 2
            and all(w["transitions"] > 0 for w in s["workers"].values())
        ),
        "both workers' data and updates",
    )
    start_versions = {k: w["version"] for k, w in st["workers"].items()}
    # The weight version each worker acts with advances as the learner publishes.
    st = workers_where(client, lambda s: all(
        s["workers"][k]["version"] >= v + 3 for k, v in start_versions.items()),
        "both workers to act with newer weights")  # fmt: skip
    assert st["version"] >= max(start_versions.values()) + 3

    # A third worker joins a running run and gets the latest weights at once.
    w2 = procs("w2", worker_args(small_config, endpoint, "w2"))
    st = workers_where(client, lambda s: s["workers"].get("w2", {}).get("transitions", 0) > 0,
                       "the third worker's transitions")  # fmt: skip
    assert st["workers"]["w2"]["version"] >= 1

    # A worker killed without warning is noticed within 2 s; training goes on.
    w1.kill()
    killed = time.monotonic()
    st = workers_where(client, lambda s: not s["workers"]["w1"]["alive"], "w1 marked gone", 10)
    assert time.monotonic() - killed < 2.0
    updates_at_kill = st["updates"]
    st = workers_where(client, lambda s: s["updates"] > updates_at_kill + 20, "more updates")
    assert st["workers"]["w0"]["alive"] and st["workers"]["w2"]["alive"]

    # Nothing lost, nothing refused, the ratio held.
    assert all(w["gaps"] == 0 for w in st["workers"].values()), st["workers"]
    assert st["rejected"] == {}
    assert sum(w["transitions"] for w in st["workers"].values()) == st["transitions"]
    assert st["replay_size"] == st["transitions"]
    target = 4.0
    after = st["transitions"] - st["learning_starts"]
    assert st["updates"] * 64 <= target * after + 64  # never ahead of the ratio
    # Workers run at most insert_slack ahead of it.
    assert st["transitions"] <= 500 + st["updates"] * 64 / target + 2000 + 50

    # Ctrl-C: the learner checkpoints and tells the workers to stop.
    learner.signal(signal.SIGINT)
    assert learner.wait(30) == 130
    assert w0.wait(30) == 0 and w2.wait(30) == 0
    assert (run_dir / "checkpoint.pt").exists()
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    assert lines and json.loads(lines[-1])["state"] == "done"
    last = json.loads(lines[-1])

    # --resume continues the counters and the weight version.
    resumed = procs("learner2", learner_args(small_config, endpoint, run_dir, "--resume"))
    st = workers_where(client, lambda s: s["state"] == "filling" or s["updates"] > 0, "resume")
    assert st["updates"] >= last["updates"] and st["version"] > last["version"]
    assert st["transitions"] == last["transitions"]
    resumed.signal(signal.SIGTERM)
    assert resumed.wait(30) == 130


def test_bad_messages_are_refused_and_counted(procs, router, client, endpoint, small_config,
                                              tmp_path) -> None:  # fmt: skip
    procs("learner", learner_args(small_config, endpoint, tmp_path / "run"))
    procs("w0", worker_args(small_config, endpoint, "w0"))
    workers_where(client, lambda s: s["updates"] > 0, "training to start")
    spec = env_spec(config_mod.load(small_config).env)
    keys = bus.Keys("default")
    pub = bus.data_publisher(client, keys.transitions("evil"))
    good = random_transitions(4, spec=spec)
    nan = random_transitions(4, spec=spec)
    nan.obs[0][0, 0] = np.nan
    wrong = random_transitions(4, spec=spec)
    msgs = [
        b"\x00\x01garbage",
        msgpack.packb([1, 2, 3]),
        wire.encode_transitions(wire.TransitionMsg("evil", "i1", 0, 0, nan)),
        wire.encode_transitions(wire.TransitionMsg("w0", "i1", 0, 0, good)),  # w0's name
        wire.encode_transitions(wire.TransitionMsg("evil", "i1", 1, 0, good)),  # accepted
    ]
    wrong_data = wire.encode_transitions(wire.TransitionMsg("evil", "i1", 2, 0, wrong))
    msgs.append(wrong_data.replace(b"obs", b"obx", 1))  # a field missing
    for m in msgs:
        pub.put(m)
    st = workers_where(client, lambda s: sum(s["rejected"].values()) >= 5, "5 refusals", 20)
    assert st["rejected"] == {"not_msgpack": 1, "bad_type": 1, "non_finite": 1,
                              "worker_mismatch": 1, "missing_field": 1}  # fmt: skip
    assert st["workers"]["evil"]["transitions"] == 4  # the one good message went in
    updates = st["updates"]
    st = workers_where(client, lambda s: s["updates"] > updates + 10, "training to go on")
    assert st["workers"]["w0"]["gaps"] == 0


def test_monitor_once_json(procs, router, client, endpoint, small_config, tmp_path) -> None:
    procs("learner", learner_args(small_config, endpoint, tmp_path / "run"))
    procs("w0", worker_args(small_config, endpoint, "w0"))
    workers_where(client, lambda s: s["updates"] > 0, "training to start")
    out = subprocess.run(
        [sys.executable, "-m", "marl_zenoh.services.cli",
         "monitor", "--connect", endpoint, "--once",
         "--json", "--window", "1.5"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    snap = json.loads(out.stdout)
    assert snap["topics"]["transitions"]["msgs_per_s"] > 0
    assert snap["topics"]["transitions"]["bytes_per_s"] > 0
    assert snap["topics"]["weights"]["msgs_per_s"] > 0
    assert snap["alive"]["worker"] == ["w0"] and len(snap["alive"]["learner"]) == 1
    assert snap["status"]["workers"]["w0"]["alive"]
    assert snap["weights_version"] >= 1
    assert "learner" in snap["metrics"]


def test_up_runs_scales_and_finishes(small_config, tmp_path, endpoint) -> None:
    """`marl up`, `marl scale 2` with the run's secret, then Ctrl-C: the final checkpoint scores
    under `marl eval`. (A step budget's clean end is in test_mixed's shipped configs.)"""
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "marl_zenoh.services.cli", "up", "--config", str(small_config),
           "--workers", "1", "--run-dir", str(run_dir), "--listen", endpoint,
           "--every", "1"]  # fmt: skip
    up = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, start_new_session=True)  # fmt: skip
    session = None
    try:
        session = bus.open_client(bus.Link((endpoint,), wait_s=30))
        workers_where(session, lambda s: len(s["workers"]) == 1, "the first worker")
        # `marl up` made the run's secret; an operator signs with it (run.secret, mode 0600).
        secret = run_dir / "run.secret"
        assert secret.stat().st_mode & 0o077 == 0
        scale = subprocess.run(
            [sys.executable, "-m", "marl_zenoh.services.cli", "scale", "2", "--connect", endpoint],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
            env={**os.environ, "MARL_RUN_SECRET_FILE": str(secret)},
        )  # fmt: skip
        assert scale.returncode == 0, scale.stderr
        st = workers_where(session, lambda s: sum(w["alive"] for w in s["workers"].values()) == 2,
                           "a second worker after `marl scale 2`")  # fmt: skip
        assert "w1" in st["workers"]
        up.send_signal(signal.SIGINT)  # a terminal's Ctrl-C reaches the launcher alone
        out, _ = up.communicate(timeout=120)
    finally:
        if session is not None:
            session.close()
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
            up.wait()
    assert up.returncode == 130, out
    assert "stopped: signal SIGINT" in (run_dir / "logs/learner.log").read_text()
    assert "steps" in out and "updates" in out and "stopped by signal; final checkpoint" in out
    ev = subprocess.run(
        [sys.executable, "-m", "marl_zenoh.services.cli", "eval", "--episodes", "5", "--json",
         "--checkpoint", str(run_dir / "checkpoint.pt")],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert ev.returncode == 0, ev.stderr
    result = json.loads(ev.stdout)
    assert result["episodes"] == 5 and np.isfinite(result["return"]) and "reach" in result
