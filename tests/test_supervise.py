"""`marl up` keeps its worker count: a worker that dies is restarted with backoff, a bounded
number of times per window, and said so on the progress line; one that stops because it was
asked to is not. The progress line's rates follow its counters."""

from __future__ import annotations

import os
import re
import signal
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from marl_zenoh.services import launcher
from marl_zenoh.services.launcher import Launcher
from tests.conftest import SMALL_RUN, Proc
from tests.helpers import assert_clean_error, marl, wait_for


def up(procs: Callable[[str, list[str]], Proc], config: Path, run_dir: Path, *extra: str) -> Proc:
    return procs("up", ["up", "--config", str(config), "--run-dir", str(run_dir), "--every", "1",
                        *extra])  # fmt: skip


def after(text: str, marker: str) -> str:
    return text[text.index(marker) + len(marker) :] if marker in text else ""


@pytest.mark.process
def test_a_killed_worker_is_restarted_and_the_count_restored_within_10_s(
    procs, small_config: Path, tmp_path: Path
) -> None:
    run = up(procs, small_config, tmp_path / "run", "--workers", "2")
    started = wait_for(
        lambda: re.search(r"started worker w1 \(pid (\d+)\)", run.output()), 90, "worker w1"
    )
    wait_for(lambda: "workers 2/2" in run.output(), 90, "both workers to join")
    os.kill(int(started.group(1)), signal.SIGKILL)
    killed = time.monotonic()
    wait_for(lambda: "worker w1 exited with -9, restarting it in 1 s" in run.output(), 5,
             "the launcher to see w1 die")  # fmt: skip

    def restored() -> bool:
        later = after(run.output(), "restarting it in 1 s")
        return "started worker w1" in later and bool(
            re.search(r"workers 2/2  restarts 1 ", after(later, "started worker w1"))
        )

    wait_for(restored, 10, "the progress line to show workers 2/2 and restarts 1")
    assert time.monotonic() - killed < 10
    # The new w1 trains: it took weights from the learner under the same id.
    log = tmp_path / "run" / "logs" / "w1.log"
    wait_for(lambda: log.read_text().count("got weights version") >= 2, 30, "w1's second start")
    run.signal(signal.SIGINT)
    assert run.wait(60) == 130, run.output()[-2000:]


@pytest.mark.process
def test_a_worker_that_crashes_at_start_is_retried_with_backoff_then_given_up_on(
    procs, tmp_path: Path
) -> None:
    # An env whose observations outgrow their space from the 4th step on: the checks before
    # anything starts (one reset) pass, every worker fails in its first episode.
    config = tmp_path / "misshapen.toml"
    config.write_text(SMALL_RUN.replace('"simple_speaker_listener_v4"', '"tests.envs:misshapen"'))
    run = up(procs, config, tmp_path / "run", "--workers", "1", "--restarts", "2")
    wait_for(lambda: "given up on" in run.output(), 150, "the launcher to give w0 up")
    out = run.output()
    crashes = re.findall(r"worker w0 exited with (\d+), restarting it in (\d+) s", out)
    assert crashes == [("2", "1"), ("2", "2")], out[-3000:]
    (gave_up,) = [line for line in out.splitlines() if "given up on" in line]
    assert gave_up.startswith("worker w0 exited with 2 after 2 restarts in 300 s: given up on")
    assert "observation has shape (6,)" in gave_up, gave_up
    assert out.count("started worker w0") == 3
    # The run goes on without it, and says so.
    wait_for(lambda: "workers 0/1  restarts 2  given up 1" in after(run.output(), gave_up), 10,
             "the progress line after giving up")  # fmt: skip
    run.signal(signal.SIGINT)
    assert run.wait(60) == 130, run.output()[-2000:]


class FakeChild:
    def __init__(self, name: str):
        self.name, self.code = name, None
        self.log_path = Path(f"{name}.log")

    def alive(self) -> bool:
        return self.code is None

    def wait(self, timeout: float) -> int:
        assert self.code is not None
        return self.code

    def tail(self, lines: int = 5) -> str:
        return "the last line"

    def signal(self, sig: int) -> None:
        self.code = -sig


def fake_launcher(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, restarts: int) -> Launcher:
    started: list[str] = []
    lc = Launcher([], "r", tmp_path, "tcp/127.0.0.1:1", None, False, False, restarts=restarts)

    def start(name: str) -> None:
        started.append(name)
        lc.workers.append(FakeChild(name))  # type: ignore[arg-type]

    monkeypatch.setattr(lc, "start_worker", start)
    return lc


def test_backoff_doubles_within_the_window_and_a_stopped_worker_gives_its_place_up(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    now = [1000.0]
    monkeypatch.setattr(launcher.time, "monotonic", lambda: now[0])
    lc = fake_launcher(tmp_path, monkeypatch, restarts=4)
    lc.scale(2)
    said: list[str] = []
    delays = []
    for _ in range(4):
        lc.workers[0].code = 1  # type: ignore[attr-defined]
        lc.supervise(said.append)
        delays.append(lc.due["w0"] - now[0])
        now[0] += delays[-1]
        lc.supervise(said.append)
        assert [w.name for w in lc.workers] == ["w1", "w0"]
        lc.workers.reverse()
    assert delays == [1, 2, 4, 8] and lc.restarts == 4
    lc.workers[0].code = 1  # type: ignore[attr-defined]
    lc.supervise(said.append)
    assert lc.given_up == ["w0"] and "given up on" in said[-1] and not lc.due
    # Out of the window, its restarts are forgotten: the first delay again.
    lc.scale(2)
    now[0] += launcher.RESTART_WINDOW_S
    lc.workers[-1].code = -9  # type: ignore[attr-defined]
    lc.supervise(said.append)
    assert lc.due == {"w2": now[0] + 1}
    # Scaling down drops a pending restart before stopping a running worker.
    lc.scale(1)
    assert not lc.due and [w.name for w in lc.workers] == ["w1"]
    # A worker that was asked to stop (by the learner, or a signal) is not restarted.
    lc.workers[0].code = 130  # type: ignore[attr-defined]
    lc.supervise(said.append)
    assert not lc.workers and not lc.due and lc.target == 0
    assert said[-1] == "worker w1 exited with 130: the last line"


def test_the_progress_line_shows_workers_out_of_asked_and_restarts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    st = {"elapsed_s": 1.0, "state": "training", "transitions": 10, "transitions_per_s": 5.0,
          "updates": 1, "updates_per_s": 1.0, "version": 1, "samples_per_insert": 1.0,
          "workers": {"w0": {"alive": True, "gaps": 0}}, "rejected": {}}  # fmt: skip
    lc = fake_launcher(tmp_path, monkeypatch, restarts=5)
    lc.scale(3)
    assert "workers 1/3  gaps 0" in launcher.progress_line(st, None, lc)
    lc.restarts, lc.given_up = 2, ["w2"]
    assert "workers 1/3  restarts 2  given up 1  gaps 0" in launcher.progress_line(st, None, lc)
    assert "workers 1  gaps 0" in launcher.progress_line(st, None)
    st["refusing"] = "obs_bound: observations beyond 0.001 in row 0 (50 of 50 rows are bad)"
    assert launcher.progress_line(st, None).endswith(
        "| refusing every batch: obs_bound: observations beyond 0.001 in row 0 (50 of 50 rows "
        "are bad)"
    )


def test_envs_or_restarts_out_of_range_are_refused_before_anything_starts(
    small_config: Path,
) -> None:
    for flag, value in (("--envs", "0"), ("--restarts", "-1")):
        out = marl("up", "--config", str(small_config), flag, value)
        assert_clean_error(out, f"{flag} must be >= {int(flag == '--envs')}, got {value}")


def test_status_rates_never_read_0_while_bursty_counters_rise(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # An on-policy run: a rollout's 3200 transitions arrive within a second, then an iteration
    # trains for 4 s with none; records every 2 s, a progress line (a status query) every 5 s.
    from marl_zenoh.services import reporting

    clock = [0.0]
    monkeypatch.setattr(reporting.time, "monotonic", lambda: clock[0])
    progress = reporting.Progress({"all": (0, 1)})
    updates = inserted = 0
    lines = []
    for tenth in range(1, 601):
        clock[0] = tenth / 10
        if tenth % 50 == 0:  # the rollout arrives, then trains
            inserted += 3200
        if tenth % 50 == 45:
            updates += 1
        if tenth % 20 == 0:  # a record
            rates = progress.window_rates(updates, inserted, window_end=True)
            progress.last_rates = rates
            progress.rates = {"t": clock[0], "inserted": inserted, "updates": updates}
        if tenth % 50 == 12:
            lines.append((inserted, *progress.window_rates(updates, inserted, False)))
    rose = [(ups, steps) for (n, ups, steps), (was, *_) in zip(lines[1:], lines, strict=False)
            if n > was]  # fmt: skip
    assert rose and all(steps > 0 and ups > 0 for ups, steps in rose), lines
    # Over the last 10 s: two rollouts and two iterations.
    assert lines[-1][1:] == pytest.approx((0.2, 640.0), rel=0.1)


def test_a_resumed_learners_rates_count_from_its_restored_totals(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from marl_zenoh.services import reporting

    clock = [100.0]
    monkeypatch.setattr(reporting.time, "monotonic", lambda: clock[0])
    progress = reporting.Progress({"all": (0, 1)})
    progress.counted_from(5_000, 400_000)  # the checkpoint's totals
    clock[0] += 10.0
    updates, per_s = progress.window_rates(5_100, 402_000, window_end=True)
    assert (updates, per_s) == (10.0, 200.0)
