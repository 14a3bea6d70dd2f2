"""docs/writing-a-kind.md's worked example, examples/awr_kind.py, as a reader uses it: beside
MADDPG through `marl up` (its processes import the module by the roster's
"examples.awr_kind:awr") and through MARL(...) in this process, and its checkpoints loaded by
others only with their consent to import it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import mpe2.simple_speaker_listener_v4 as sl
import numpy as np
import pytest
import torch

from examples.awr_kind import AWR, AWRLearner
from marl_zenoh import MADDPG, MARL
from marl_zenoh.algorithms import registry
from marl_zenoh.algorithms.base import TeamLearner
from marl_zenoh.config import ConfigError
from tests.helpers import ROOT

ROSTER = """
[roster.speaker]
agents = "speaker_0"
kind = "examples.awr_kind:awr"
beta = 0.5
[roster.listener]
agents = "listener_0"
kind = "maddpg"
"""


def small_system(**awr: object) -> MARL:
    return MARL(
        sl.parallel_env(continuous_actions=True),
        agents={"speaker_0": AWR(hidden=32, **awr), "listener_0": MADDPG(hidden=32)},
        seed=0,
        algo={"batch_size": 64},
        learner={"learning_starts": 200, "samples_per_insert": 4.0},
        worker={"envs": 2},
    )


def team(system: MARL, name: str) -> TeamLearner:
    (learner,) = [x for t, x in zip(system.teams, system.run.core.learners, strict=True)
                  if t.name == name]  # fmt: skip
    return learner


def speaker(system: MARL) -> AWRLearner:
    learner = team(system, "speaker_0")
    assert isinstance(learner, AWRLearner)
    return learner


def test_the_example_kind_trains_beside_maddpg_in_process(tmp_path: Path) -> None:
    system = small_system(beta=0.5)
    before = [p.detach().clone() for p in speaker(system).actors.parameters()]
    system.learn(total_timesteps=800, progress=False)
    learner = speaker(system)
    assert learner.updates > 0 and learner.cfg.beta == 0.5
    assert team(system, "listener_0").updates == learner.updates
    after = list(learner.actors.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
    result = system.test(episodes=2)
    assert set(result["teams"]) == {"speaker_0", "listener_0"}

    path = tmp_path / "awr.pt"
    system.save(path)
    loaded = MARL.load(path, allow_code=True)
    assert speaker(loaded).updates == learner.updates
    env = sl.parallel_env(continuous_actions=True)
    obs = {a: np.zeros(env.observation_space(a).shape, np.float32) for a in env.possible_agents}
    assert all((loaded.act(obs)[a] == system.act(obs)[a]).all() for a in obs)


def test_the_example_kinds_settings_are_checked_where_given() -> None:
    with pytest.raises(ConfigError, match=r"AWR\(beta=\.\.\.\) must be > 0, got 0"):
        AWR(beta=0)
    with pytest.raises(ConfigError, match=r"team speaker_0 \(kind awr\): awr explores with "):
        small_system(exploration="ou")


def test_a_kind_module_off_the_path_is_named_with_the_fix(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(registry.UnknownKind, match=r"No module named 'nosuch'; put the folder "
                       r"that holds it on PYTHONPATH"):  # fmt: skip
        registry.get("nosuch.kinds:awr")
    # A kind's module that is found but imports a missing package: that package is the fix.
    (tmp_path / "needs_more.py").write_text("import nosuch_dependency\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(registry.UnknownKind, match=r"No module named 'nosuch_dependency'\)$"):
        registry.get("needs_more:awr")


@pytest.mark.process
def test_the_example_kind_trains_beside_maddpg_through_marl_up(
    procs, small_config: Path, tmp_path: Path
) -> None:
    config = tmp_path / "awr.toml"
    config.write_text(small_config.read_text() + ROSTER)
    run_dir = tmp_path / "run"
    up = procs("up", ["up", "--config", str(config), "--run-dir", str(run_dir), "--workers", "1",
                      "--set", "learner.max_env_steps=3000"])  # fmt: skip
    assert up.wait(180) == 0, up.output()[-3000:]
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert any("speaker/actor_loss" in r["losses"] for r in records)
    assert any("listener_0/critic_loss" in r["losses"] for r in records)
    assert records[-1]["gaps"] == 0 and records[-1]["rejected"] == {}
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["teams"]["speaker"]["updates"] > 0

    # Another process loads the checkpoint only with consent to import the kind's module, and
    # (as every process) finds the module on its path.
    def evaluate(*flags: str, path: str = str(ROOT)) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "marl_zenoh.services.cli", "eval", "--checkpoint",
             str(run_dir / "checkpoint.pt"), "--episodes", "2", *flags],
            cwd=tmp_path, capture_output=True, text=True, timeout=120,
            env={**os.environ, "PYTHONPATH": path},
        )  # fmt: skip

    refused = evaluate()
    assert refused.returncode != 0 and "pass --allow-code" in refused.stderr
    assert "kind = 'examples.awr_kind:awr'" in refused.stderr
    lost = evaluate("--allow-code", path="")
    assert lost.returncode != 0 and "No module named 'examples'" in lost.stderr
    assert "put the folder that holds it on PYTHONPATH" in lost.stderr
    scored = evaluate("--allow-code")
    assert scored.returncode == 0, scored.stderr[-2000:]
    assert "team speaker" in scored.stdout


@pytest.mark.process
def test_the_example_runs_as_a_module(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "examples.awr_kind", "--timesteps", "1500", "--episodes", "2"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert "listener on its goal in" in out.stdout.splitlines()[-1]
