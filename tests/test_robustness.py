"""Bad input from users and from the bus: a clear line, nothing lost, the run goes on."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from marl_zenoh import config
from marl_zenoh.learner import LearnerCore
from marl_zenoh.specs import env_spec
from tests.conftest import ROOT


def marl_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "marl_zenoh.services.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


@pytest.mark.process
def test_resuming_another_envs_checkpoint_is_refused_before_anything_starts(
    tmp_path: Path, small_config: Path
) -> None:
    other = config.from_dict({"env": {"name": "simple_v3"}, "algo": {"hidden": 8}})
    run_dir = tmp_path / "run"
    LearnerCore(other, env_spec(other.env), device="cpu").save(run_dir / "checkpoint.pt")
    out = marl_cli("up", "--config", str(small_config), "--run-dir", str(run_dir), "--resume")
    assert out.returncode == 2, out
    assert out.stderr.strip().splitlines() == [
        f"marl up: error: {run_dir / 'checkpoint.pt'}: a checkpoint of env simple_v3, and this "
        "run is on simple_speaker_listener_v4"
    ]
    assert "router" not in out.stdout  # nothing was started
