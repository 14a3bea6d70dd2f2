"""The examples run as scripts, with tiny budgets."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from tests.helpers import ROOT

pytestmark = pytest.mark.process  # every test here runs an example script


@pytest.mark.parametrize("script", ["speaker_listener.py", "competitive.py"])
def test_example_runs_and_prints_a_result(script: str, tmp_path: Path) -> None:
    args = ["--timesteps", "1500", "--episodes", "3", "--save", str(tmp_path / "s.pt")]
    if script == "speaker_listener.py":
        args += ["--gif", str(tmp_path / "s.gif")]
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *args],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    result = [line for line in out.stdout.splitlines() if line.startswith("RESULT ")]
    assert len(result) == 1 and "return=" in result[0] and "steps=" in result[0]
    assert (tmp_path / "s.pt").exists()
    if script == "speaker_listener.py":
        assert "word per goal colour" in out.stdout
        with Image.open(tmp_path / "s.gif") as gif:
            assert gif.n_frames >= 25
