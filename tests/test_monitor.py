"""`marl monitor`'s dashboard: rendered from a real run's snapshot, in a pseudo-terminal (refreshed
in place), to a pipe (plain tables, once per window), and on bad input."""

from __future__ import annotations

import fcntl
import os
import pty
import select
import signal
import struct
import subprocess
import sys
import termios
import time
from typing import Any

import pytest

from marl_zenoh import bus
from marl_zenoh.services.monitor import Watch, render
from tests.helpers import ROOT, learner_args, wait_for, worker_args


def monitor_cmd(endpoint: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "marl_zenoh.services.cli", "monitor", "--connect", endpoint,
            *extra]  # fmt: skip


def row(text: str, first: str) -> list[str]:
    """The cells of the table row whose first cell is `first`."""
    return next(line.split() for line in text.splitlines() if line.split()[:1] == [first])


def read_pty(fd: int, until: Any, timeout: float) -> bytes:
    """What a process writes to its terminal, until `until(output)` holds or `timeout`."""
    out = b""
    deadline = time.monotonic() + timeout
    while not until(out) and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], deadline - time.monotonic())
        if ready:
            try:
                out += os.read(fd, 65536)
            except OSError:  # the process closed the terminal
                break
    return out


def test_dashboard_of_a_real_run(procs, router, client, endpoint, small_config, tmp_path):
    run_dir = tmp_path / "run"
    procs("learner", learner_args(small_config, endpoint, run_dir))
    procs("w0", [*worker_args(small_config, endpoint, "w0"), "--set", "worker.metrics_every_s=0.5"])
    procs("eval", ["eval", "--config", str(small_config), "--connect", endpoint])
    watch = Watch(client, bus.Keys("default"))

    def ready() -> dict[str, Any] | None:
        snap = watch.snapshot()
        st, metrics = snap["status"], snap["metrics"]
        w0 = (st or {}).get("workers", {}).get("w0", {})
        full = st and st["updates"] > 0 and w0.get("transitions") and st["episodes"] > 0
        # A window may pass without a weights broadcast (they go out every few updates).
        rates = snap["topics"]
        moving = all(rates.get(t, {}).get("msgs_per_s") for t in ("weights", "transitions"))
        return snap if full and moving and "worker/w0" in metrics and "eval" in metrics else None

    snap = wait_for(
        ready, 60, "a snapshot with training, weights and transitions moving, w0's metrics and "
        "an evaluation", 0.5
    )  # fmt: skip
    text = render(snap)
    assert text.startswith("marl monitor  run default")
    assert "learner training" in text and "env simple_speaker_listener_v4" in text
    assert f"  on {snap['status']['device']}" in text and snap["status"]["device"][:4] in (
        "cpu,", "cuda"
    )  # fmt: skip
    team = row(text, "all")
    assert team[1:4] == ["maddpg", "speaker_0,", "listener_0"]
    assert float(team[4]) == round(snap["status"]["return_recent"]["all"], 2)
    w0 = row(text, "w0")  # worker, state, steps/s, transitions, version, lag, gaps, outage gaps
    assert w0[1] == "alive" and float(w0[2]) > 0 and int(w0[3]) > 0 and w0[6] == "0"
    assert f"last eval v{snap['metrics']['eval']['version']} at " in text and "reach" in text
    assert float(row(text, "weights")[1]) > 0 and float(row(text, "transitions")[1]) > 0
    assert "evaluator: " in text and "worker: w0" in text

    # To a pipe: the same tables, once per window, without terminal escape codes.
    piped = procs("piped", ["monitor", "--connect", endpoint, "--window", "0.5"])
    # Two views, one with the learner's answer (a busy learner may miss a window).
    wait_for(lambda: piped.output().count("marl monitor  run default") >= 2
             and any(line.split()[:2] == ["w0", "alive"] for line in piped.output().splitlines()),
             60, "two views, one with w0")  # fmt: skip
    piped.signal(signal.SIGINT)
    assert piped.wait(30) == 0
    out = piped.output()
    assert "\x1b[" not in out and "Traceback" not in out and row(out, "w0")[1] == "alive"

    # In a terminal: one view refreshed in place (the cursor moves back over it).
    master, slave = pty.openpty()
    # The terminal's own size, as rich reads it when COLUMNS and LINES do not say otherwise.
    terminal_env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 120, 0, 0))
    live = subprocess.Popen(monitor_cmd(endpoint, "--window", "0.5"), cwd=ROOT, stdin=slave,
                            stdout=slave, stderr=slave, start_new_session=True,
                            env={**terminal_env, "TERM": "xterm-256color"})  # fmt: skip
    os.close(slave)
    try:
        shown = read_pty(master, lambda o: o.count(b"outage gaps") >= 2, 60)
        live.send_signal(signal.SIGINT)
        assert live.wait(30) == 0
    finally:
        if live.poll() is None:
            os.killpg(live.pid, signal.SIGKILL)
            live.wait()
        os.close(master)
    assert shown.count(b"outage gaps") >= 2, shown[-2000:]
    assert b"\x1b[2K" in shown or b"\x1b[1A" in shown  # erased and redrawn, not scrolled
    assert b"Traceback" not in shown


def test_once_shows_workers_steps_per_s_between_their_reports(
    procs, router, endpoint, small_config, tmp_path
) -> None:
    # Workers report every worker.metrics_every_s (10 s), far more rarely than the default
    # --window (2 s): the monitor asks each for its latest report.
    procs("learner", learner_args(small_config, endpoint, tmp_path / "run"))
    w0 = procs("w0", worker_args(small_config, endpoint, "w0"))
    wait_for(lambda: " steps (" in w0.output(), 60, "w0's first report")
    out = subprocess.run(monitor_cmd(endpoint, "--once"), cwd=ROOT, capture_output=True,
                         text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert w0.output().count(" steps (") == 1, "w0 reported again while the monitor looked"
    cells = row(out.stdout, "w0")
    assert cells[1] == "alive" and float(cells[2]) > 0, out.stdout


def test_odd_snapshots_render() -> None:
    """Metrics any client may publish, and no learner: shown as dashes, never an exception."""
    snap = {"run": "r", "time": time.time(), "status": None, "topics": {}, "alive": {},
            "metrics": {"worker/x": {"steps_per_s": "fast"}, "worker/y": [1],
                        "eval": {"version": 3, "return": "high", "time": 1e300},
                        "worker/[bold]z": {"steps_per_s": 1e308 * 10}}}  # fmt: skip
    text = render(snap)
    assert "learner: not answering" in text and "an unreadable record" in text
    assert row(text, "x")[1:3] == ["-", "-"] and row(text, "[bold]z")[2] == "-"


@pytest.mark.process
def test_bad_window_is_a_clear_error() -> None:
    for window in ("0", "-1", "nan"):
        out = subprocess.run(monitor_cmd("tcp/127.0.0.1:9", "--window", window), cwd=ROOT,
                             capture_output=True, text=True, timeout=60)  # fmt: skip
        assert out.returncode == 2, out.stderr
        assert "--window must be a positive number of seconds" in out.stderr
        assert "Traceback" not in out.stderr


def test_a_rollout_queue_shows_on_the_dashboard_and_the_progress_line() -> None:
    from marl_zenoh.services.launcher import progress_line

    st = {"run": "r", "state": "training", "version": 3, "updates": 2, "transitions": 6400,
          "replay_size": 6400, "samples_per_insert": 0.0, "target_samples_per_insert": 20.0,
          "updates_per_s": 1.0, "transitions_per_s": 3000.0, "episodes": 10, "workers": {},
          "rejected": {}, "elapsed_s": 5.0, "env": "simple_spread_v3", "learner": "l",
          "rollouts": {"all": {"queued": 12, "used": 6400, "dropped": {"stale": 3}}}}  # fmt: skip
    snap = {"run": "r", "time": time.time(), "status": st, "topics": {}, "alive": {},
            "metrics": {}}  # fmt: skip
    assert "rollout all: queued 12  trained on 6400  stale 3" in render(snap)
    assert progress_line(st, None).endswith("dropped 3") and " spi 0.0 " in progress_line(st, None)
    assert "replay 6400  spi 0.00" in render(snap)
    # with no team training from replay, neither shows the replay or its ratio
    st["replay_trains"] = False
    assert " spi " not in progress_line(st, None)
    assert " spi " not in render(snap) and "replay 6400" not in render(snap)
