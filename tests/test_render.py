"""Pictures and figures of a trained policy: `marl eval --checkpoint` with --render and --json,
and marl_zenoh.render on every shipped scenario."""

from __future__ import annotations

import json
from pathlib import Path

import mpe2.simple_speaker_listener_v4 as sl
import numpy as np
import pytest
from PIL import Image

from marl_zenoh import config
from marl_zenoh.config import ConfigError
from marl_zenoh.learner import learn
from marl_zenoh.render import render_episode
from marl_zenoh.rollout import JointPolicy
from marl_zenoh.roster import resolve
from marl_zenoh.specs import env_spec
from tests.helpers import ROOT, assert_clean_error, marl

CONFIGS = sorted((ROOT / "configs").glob("*.toml"))


@pytest.fixture(scope="module")
def trained_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real checkpoint of a speaker-listener run trained for a few hundred steps in-process."""
    cfg = config.from_dict({"env": {"name": "simple_speaker_listener_v4"},
                            "algo": {"hidden": 16, "batch_size": 32},
                            "learner": {"learning_starts": 100}})  # fmt: skip
    path = tmp_path_factory.mktemp("run") / "checkpoint.pt"
    learn(cfg, 600, envs=2).core.save(path)
    return path


@pytest.mark.process
def test_eval_renders_the_first_episode_as_a_gif(trained_checkpoint: Path, tmp_path: Path) -> None:
    gif = tmp_path / "out.gif"
    out = marl("eval", "--checkpoint", str(trained_checkpoint), "--episodes", "10",
               "--render", str(gif), timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    # The table: per agent and per team, mean and std, then the task's measures.
    lines = out.stdout.splitlines()
    assert "(weights v" in lines[0]
    assert "10 episodes without noise on seeds 1000000-1000009" in lines[0]
    assert lines[1].split() == ["return", "mean", "std"]
    rows = {}
    for row in ("agent speaker_0", "agent listener_0", "team all", "sum of all agents"):
        line = next(line for line in lines if line.startswith(row))
        rows[row] = [float(x) for x in line[len(row) :].split()]  # mean, std
    # The speaker and the listener share one reward, so each agent's row is the same and the
    # sum of both is twice it (to the table's two decimals); the one team holds every agent.
    assert rows["agent speaker_0"] == rows["agent listener_0"]
    agent, team = np.array(rows["agent speaker_0"]), np.array(rows["team all"])
    total = np.array(rows["sum of all agents"])
    assert np.allclose(team, total, atol=0.011) and np.allclose(total, 2 * agent, atol=0.011), rows
    assert any(line.startswith("task: ") and "reach" in line for line in lines)
    assert f"wrote {gif} (26 frames" in out.stdout
    with Image.open(gif) as image:
        assert image.format == "GIF" and image.is_animated
        assert image.n_frames == 26  # the reset and 25 steps
        assert image.size == (700, 700)  # mpe2's own frame
        assert image.info["duration"] == 100  # mpe2's 10 frames per second
        image.seek(13)
        pixels = np.asarray(image.convert("RGB"))
    drawn = (pixels < 200).any(axis=2)  # agents and landmarks, not a blank frame
    assert drawn.mean() > 0.001 and len(np.unique(pixels[drawn], axis=0)) >= 3


@pytest.mark.process
def test_eval_json_has_per_agent_and_per_team_figures(trained_checkpoint: Path) -> None:
    out = marl("eval", "--checkpoint", str(trained_checkpoint), "--episodes", "4", "--json")
    assert out.returncode == 0, out.stderr
    assert len(out.stdout.splitlines()) == 1
    result = json.loads(out.stdout)
    assert result["episodes"] == 4 and result["env"] == "simple_speaker_listener_v4"
    assert "render" not in result
    agents = {"speaker_0", "listener_0"}
    assert set(result["agents"]) == set(result["agents_std"]) == agents
    assert set(result["teams"]) == set(result["teams_std"]) == {"all"}
    # one team of every agent: its return is the sum, agent by agent and episode by episode
    assert result["teams"]["all"] == pytest.approx(result["return"], abs=1e-4)
    assert result["teams_std"]["all"] == pytest.approx(result["return_std"], abs=1e-4)
    assert sum(result["agents"].values()) == pytest.approx(result["return"], abs=1e-4)
    # The speaker and the listener share one reward: the same figures for each, and twice
    # them summed (a spread computed on the wrong axis, or a variance, would not double).
    assert result["agents"]["speaker_0"] == pytest.approx(result["agents"]["listener_0"])
    assert result["agents_std"]["speaker_0"] == pytest.approx(result["agents_std"]["listener_0"])
    assert result["return_std"] == pytest.approx(2 * result["agents_std"]["speaker_0"], abs=1e-4)
    assert result["return_std"] > 0  # four seeds, four different episodes
    # reach is the share of the 4 episodes whose listener ends on its goal; the others end at
    # least the two radii away, which bounds the mean final distance from below.
    assert result["reach"] * 4 == pytest.approx(round(result["reach"] * 4))
    world = sl.parallel_env().unwrapped.world
    touching = world.agents[1].size + world.landmarks[0].size
    assert result["distance"] >= (1 - result["reach"]) * touching


@pytest.mark.process
def test_eval_render_errors_are_one_line(trained_checkpoint: Path, tmp_path: Path) -> None:
    ckpt = str(trained_checkpoint)
    missing = tmp_path / "no" / "such" / "out.gif"
    out = marl("eval", "--checkpoint", ckpt, "--render", str(missing))
    assert_clean_error(out, f"cannot write {missing}: folder {missing.parent} does not exist")
    assert_clean_error(marl("eval", "--checkpoint", ckpt, "--render", str(tmp_path)),
                       "a rendering is written as a GIF, name the file *.gif")  # fmt: skip
    assert_clean_error(marl("eval", "--checkpoint", str(tmp_path / "x.pt"), "--render",
                            str(tmp_path / "x.gif")), "checkpoint")  # fmt: skip
    assert_clean_error(marl("eval", "--render", str(tmp_path / "x.gif")), "go with --checkpoint")
    assert not list(tmp_path.glob("**/*.gif"))


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_every_shipped_scenario_renders(path: Path, tmp_path: Path) -> None:
    cfg = config.load(str(path), [])
    spec = env_spec(cfg.env)
    policy = JointPolicy(spec, resolve(cfg, spec), 0)  # untrained actors of every kind
    gif = tmp_path / "episode.gif"
    frames = render_episode(cfg, spec, policy, gif, seed=3, fps=20)
    # mpe2 episodes run to max_cycles; a game of marl_zenoh.envs (soccer) may end before.
    assert frames == spec.max_cycles + 1 if ":" not in cfg.env.name else frames > 1
    with Image.open(gif) as image:
        assert image.n_frames == frames and image.info["duration"] == 50


def test_an_env_that_cannot_render_is_a_clear_error(tmp_path: Path) -> None:
    cfg = config.from_dict({"env": {"name": "tests.envs:matching"}})
    spec = env_spec(cfg.env)
    policy = JointPolicy(spec, resolve(cfg, spec), 0)
    with pytest.raises(ConfigError, match=r"env 'tests\.envs:matching' cannot render rgb_array"):
        render_episode(cfg, spec, policy, tmp_path / "x.gif")
    assert not (tmp_path / "x.gif").exists()
