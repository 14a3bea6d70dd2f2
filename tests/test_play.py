"""`marl play` headless: SDL's dummy video driver and posted arrow-key events."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from marl_zenoh import config
from marl_zenoh.config import ConfigError
from marl_zenoh.learner import LearnerCore
from marl_zenoh.specs import env_spec
from tests.helpers import ROOT

SIMPLE = {"env": {"name": "simple_v3"}, "algo": {"hidden": 8}, "eval": {"seed": 3}}


@pytest.fixture(autouse=True)
def headless(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("SDL_AUDIODRIVER", "dummy")


def test_held_arrow_keys_drive_the_agent() -> None:
    """Holding right moves the agent right; then holding up (right released) moves it up."""
    import pygame

    from marl_zenoh.services import play

    pos: list[np.ndarray] = []

    def keys(step: int, env: object) -> None:
        pos.append(env.unwrapped.world.agents[0].state.p_pos.copy())  # type: ignore[attr-defined]
        if step == 0:
            pygame.event.post(play.key_event("right", True))
        if step == 12:
            pygame.event.post(play.key_event("right", False))
            pygame.event.post(play.key_event("up", True))

    results = play.run(config.from_dict(SIMPLE), "agent_0", None, 1, keys)
    assert list(results) == ["human"] and len(results["human"]) == 1 and len(pos) == 25
    moved_right, moved_up = pos[12] - pos[1], pos[24] - pos[14]
    assert moved_right[0] > 0.3 and abs(moved_right[1]) < 1e-6
    assert moved_up[1] > 0.3 and moved_up[0] < moved_right[0]


def test_the_others_act_from_their_kinds_or_a_checkpoint(tmp_path: Path) -> None:
    from marl_zenoh.services import play

    # Short episodes: the window plays at the env's frame rate.
    cfg = config.from_dict({**SIMPLE, "env": {"name": "simple_speaker_listener_v4",
                                              "max_cycles": 5}})  # fmt: skip
    path = tmp_path / "c.pt"
    LearnerCore(cfg, env_spec(cfg.env)).save(path)
    results = play.run(cfg, "listener_0", path, 2)
    assert set(results) == {"all", "human"} and all(len(r) == 2 for r in results.values())
    with pytest.raises(ConfigError, match="has agents speaker_0, listener_0"):
        play.run(cfg, "nobody", None, 1)
    other = config.from_dict({**SIMPLE, "env": {"name": "simple_v3"}})
    with pytest.raises(ConfigError, match="checkpoint for another env"):
        play.run(other, "agent_0", path, 1)


@pytest.mark.process
def test_marl_play_prints_each_episodes_team_returns(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text('[env]\nname = "simple_adversary_v3"\nmax_cycles = 5\n[algo]\nhidden = 8\n'
                   '[roster.adversary]\nagents = "adversary_0"\nkind = "ddpg"\n'
                   '[roster.good]\nagents = "agent_*"\nkind = "maddpg"\n')  # fmt: skip
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy"}
    out = subprocess.run(
        [sys.executable, "-m", "marl_zenoh.services.cli", "play", "--config", str(cfg), "--human",
         "agent_1", "--episodes", "2"],
        cwd=ROOT, capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    lines = [x for x in out.stdout.splitlines() if x.startswith("episode")]
    assert len(lines) == 2 and all("adversary" in x and "good" in x and "human" in x for x in lines)
