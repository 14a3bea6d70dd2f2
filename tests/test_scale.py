"""`marl scale` says what became of the request: the launcher's answer, its refusal and why, or
that no launcher of the run answered."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from marl_zenoh import signing
from tests.helpers import ROOT, wait_for


def scale(
    endpoint: str, *args: str, secret: Path | None = None
) -> subprocess.CompletedProcess[str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in (signing.SECRET_ENV, signing.SECRET_FILE_ENV)
    }
    if secret is not None:
        env[signing.SECRET_FILE_ENV] = str(secret)
    cmd = [sys.executable, "-m", "marl_zenoh.services.cli", "scale", *args, "--connect", endpoint,
           "--wait", "10"]  # fmt: skip
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60, env=env)


def test_scale_of_a_run_no_launcher_serves_fails(router, endpoint) -> None:
    out = scale(endpoint, "2", "--run", "nosuch", "--timeout", "1")
    assert out.returncode == 1, out
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "no launcher of run 'nosuch' answered" in lines[0], out.stderr
    assert "Traceback" not in out.stderr


def test_scale_reports_the_launchers_answer(
    procs, small_config: Path, tmp_path: Path, endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(signing.SECRET_ENV, raising=False)  # `marl up` makes the run's secret
    monkeypatch.delenv(signing.SECRET_FILE_ENV, raising=False)
    run_dir = tmp_path / "run"
    up = procs("up", ["up", "--config", str(small_config), "--workers", "1", "--run", "sc",
                      "--run-dir", str(run_dir), "--listen", endpoint])  # fmt: skip
    wait_for(lambda: "started worker w0" in up.output(), 60, "marl up to start its worker")

    # Without the run secret the launcher refuses the request, and `marl scale` says so.
    out = scale(endpoint, "2", "--run", "sc")
    assert out.returncode == 1, out
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert "refused" in lines[0] and "bad_signature" in lines[0], lines[0]
    assert signing.SECRET_FILE_ENV in lines[0], lines[0]
    assert "started worker w1" not in up.output()

    out = scale(endpoint, "2", "--run", "sc", secret=run_dir / "run.secret")
    assert out.returncode == 0, out
    assert out.stdout.strip() == "run 'sc' now has 2 workers (was 1)", out
    assert "started worker w1" in up.output()

    up.signal(signal.SIGINT)
    assert up.wait(60) == 130, up.output()[-2000:]
