"""The VMAS backend: a batch of envs stepped as one, behind the interface every kind acts
through (env.name = "vmas:<scenario>")."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from marl_zenoh import config
from marl_zenoh.config import ConfigError
from marl_zenoh.evaluation import evaluate, task_measure
from marl_zenoh.learner import learn
from marl_zenoh.rollout import VmasEnvs, open_envs
from marl_zenoh.specs import env_spec, make_env
from tests.helpers import ROOT

SPREAD = {"name": "vmas:simple_spread", "max_cycles": 10}


def test_the_spec_is_read_from_the_scenario() -> None:
    spec = env_spec(config.from_dict({"env": SPREAD}).env)
    assert spec.names == ("agent_0", "agent_1", "agent_2")
    assert all(a.obs_dim == 14 and a.act_dim == 2 and not a.discrete for a in spec.agents)
    assert all(a.low == (-1.0, -1.0) and a.high == (1.0, 1.0) for a in spec.agents)
    discrete = config.from_dict({"env": {**SPREAD, "options": {"continuous_actions": False}}})
    dspec = env_spec(discrete.env)
    assert all(a.discrete and a.act_dim == 9 for a in dspec.agents)  # VMAS's 3x3 moves
    venv = open_envs(discrete.env, dspec, [0, 1])
    venv.reset()
    t, _ = venv.step([np.eye(9, dtype=np.float32)[[0, 4]] for _ in dspec.agents])
    assert t.act[0].tolist() == np.eye(9)[[0, 4]].tolist() and np.isfinite(t.rew[0]).all()


def test_a_batch_steps_as_one_truncates_at_max_cycles_and_keeps_the_final_obs() -> None:
    cfg = config.from_dict({"env": SPREAD}).env
    spec = env_spec(cfg)
    venv = open_envs(cfg, spec, [3] * 8)
    assert isinstance(venv, VmasEnvs) and venv.n == 8
    obs = venv.reset()
    assert [x.shape for x in obs] == [(8, 14)] * 3 and obs[0].dtype == np.float32
    rng = np.random.default_rng(0)
    ended = []
    for step in range(25):
        acts = [rng.random((8, 2)).astype(np.float32) for _ in spec.agents]
        before = [x.copy() for x in venv.obs]
        t, done = venv.step(acts)
        assert len(t) == 8 and np.array_equal(t.obs[0], before[0])
        assert t.trunc.tolist() == [step % 10 == 9] * 8 and not t.term[0].any()
        assert np.isfinite(t.rew[0]).all() and (t.rew[0] <= 0).all()  # spread pays distances
        ended += [(step, e.length) for e in done]
        if done:  # the next step starts from fresh episodes, not from the final observation
            assert not np.array_equal(venv.obs[0], t.next_obs[0])
            assert all(abs(e.ret - sum(e.agent_returns)) < 1e-6 for e in done)
    assert ended == [(s, 10) for s in (9, 19) for _ in range(8)]


def test_task_measures_are_read_from_each_env_of_the_batch() -> None:
    """Spread's measures from the world state agree with the ones its final observations give
    (landmark offsets at columns 4-9 of each agent's), env by env; other scenarios measure."""
    cfg = config.from_dict({"env": SPREAD}).env
    spec = env_spec(cfg)
    venv = open_envs(cfg, spec, [5] * 6, task_measure(cfg.name))
    venv.reset()
    rng = np.random.default_rng(1)
    for _ in range(10):
        t, done = venv.step([rng.random((6, 2)).astype(np.float32) for _ in spec.agents])
    assert len(done) == 6
    # [agent, env, landmark]: each agent's distance to each landmark at the episode's end
    far = np.stack([np.linalg.norm(x[:, 4:10].reshape(6, 3, 2), axis=-1) for x in t.next_obs])
    nearest = far.min(axis=0)
    for e in done:
        assert e.measures["distance"] == pytest.approx(nearest[e.env].sum(), abs=1e-5)
        assert e.measures["reach"] == pytest.approx(np.mean(nearest[e.env] < 0.1))
    tag = config.from_dict({"env": {**SPREAD, "name": "vmas:simple_tag"}}).env
    venv = open_envs(tag, env_spec(tag), [0] * 4, task_measure(tag.name))
    venv.reset()
    for _ in range(10):
        _, done = venv.step([np.zeros((4, a.act_dim), np.float32) for a in env_spec(tag).agents])
    assert [sorted(e.measures) for e in done] == [["touches"]] * 4
    assert task_measure("vmas:simple_crypto") is None


def test_every_kind_path_trains_and_evaluates_on_it() -> None:
    cfg = config.from_dict({
        "env": SPREAD, "seed": 1,
        "algo": {"name": "maddpg", "hidden": 16, "batch_size": 32},
        "learner": {"learning_starts": 64, "samples_per_insert": 2.0},
        "worker": {"envs": 16},
    })  # fmt: skip
    trained = learn(cfg, 800)
    assert trained.core.updates > 0 and len(trained.episodes) >= 16
    result = evaluate(trained.policy, cfg.env, trained.core.spec, 4, 0)
    assert result["episodes"] == 4 and np.isfinite(result["return"])


def test_without_the_extra_or_with_a_wrong_name_it_is_one_line(monkeypatch) -> None:
    cfg = config.from_dict({"env": {**SPREAD, "name": "vmas:no_such_scenario"}}).env
    with pytest.raises(ConfigError, match=r"env 'vmas:no_such_scenario': vmas could not make it"):
        env_spec(cfg)
    human = {**SPREAD, "options": {"render_mode": "human"}}
    with pytest.raises(ConfigError, match=r"draws rgb_array frames only \(marl eval --render\)"):
        make_env(config.from_dict({"env": human}).env)
    monkeypatch.setitem(sys.modules, "vmas", None)  # as if it were not installed
    with pytest.raises(ConfigError, match=r"needs the vmas extra: pip install -e '\.\[vmas\]'"):
        env_spec(config.from_dict({"env": SPREAD}).env)


@pytest.mark.process
def test_a_vmas_config_trains_through_marl_up(procs, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    up = procs("up", ["up", "--config", str(ROOT / "configs/vmas_simple_spread_mappo.toml"),
                      "--run-dir", str(run_dir), "--workers", "2", "--set", "worker.envs=64",
                      "--set", "learner.max_env_steps=40000"])  # fmt: skip
    assert up.wait(240) == 0, up.output()[-3000:]
    last = json.loads((run_dir / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["transitions"] >= 40000 and last["updates"] > 0
    assert last["rejected"] == {} and last["gaps"] == 0
