"""The README's Python example as a reader finds it: it runs as written (on a smaller budget),
and says how long its budget takes and on what machine."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from tests.helpers import ROOT

README = (ROOT / "README.md").read_text()


def python_example() -> str:
    section = README[README.index("## In Python") :]
    return section[section.index("```python\n") + len("```python\n") : section.index("```\n")]


def test_the_python_example_says_how_long_it_takes_and_where() -> None:
    code = python_example()
    learn = next(line for line in code.splitlines() if ".learn(" in line)
    assert re.search(r"# about \d+ minutes", learn), learn
    after = README[README.index(code) + len(code) :].split("\n\n")[1]
    assert re.search(r"2-core AMD EPYC .* `learn` took \d+ min \d+ s", after, re.S), after


def test_the_python_example_runs_as_written(tmp_path: Path) -> None:
    code = python_example().replace("total_timesteps=600_000", "total_timesteps=1_000")
    code = code.replace("test(episodes=100)", "test(episodes=2)")
    assert "1_000" in code and "episodes=2" in code
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert "'reach'" in out.stdout and (tmp_path / "sl.pt").exists()
