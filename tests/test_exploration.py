"""Exploration processes and schedules: OU, Gaussian, epsilon-greedy, relaxed samples."""

from __future__ import annotations

import numpy as np
import pytest

from marl_zenoh import config, exploration
from marl_zenoh.algorithms.maddpg import DeterministicActors
from marl_zenoh.rollout import JointPolicy, Rollout, VectorEnv
from marl_zenoh.specs import env_spec
from tests.helpers import teams

SIMPLE = config.from_dict({"env": {"name": "simple_v3"}})


def test_schedules_are_functions_of_the_global_step() -> None:
    assert [exploration.linear(1.0, 0.1, 100, t) for t in (0, 50, 100, 500)] == pytest.approx(
        [1.0, 0.55, 0.1, 0.1]
    )
    assert exploration.linear(0.3, 0.0, 0, 10**9) == 0.3  # no decay
    assert exploration.exponential(1.0, 0.01, 100, 50) == pytest.approx(0.1)
    cfg = config.AlgoConfig(epsilon_start=1.0, epsilon_final=0.01, epsilon_decay_steps=100,
                            epsilon_decay="exponential")  # fmt: skip
    assert exploration.epsilon(cfg, 100) == pytest.approx(0.01)
    cfg = config.AlgoConfig(noise_sigma=0.4, noise_sigma_final=0.1, noise_decay_steps=10)
    assert exploration.sigma(cfg, 5) == pytest.approx(0.25)


def test_ornstein_uhlenbeck_reverts_to_mu_is_correlated_and_resets_per_episode() -> None:
    ou = exploration.OrnsteinUhlenbeck(2000, 1, theta=0.15, mu=0.0, rng=np.random.default_rng(0))
    xs = np.stack([ou.sample(0.2)[:, 0] for _ in range(300)])
    # stationary std sigma / sqrt(1 - (1 - theta)^2) and lag-1 correlation 1 - theta
    assert xs[200:].std() == pytest.approx(0.2 / np.sqrt(1 - 0.85**2), rel=0.05)
    corr = np.corrcoef(xs[200:-1].ravel(), xs[201:].ravel())[0, 1]
    assert corr == pytest.approx(0.85, abs=0.02)
    ended = np.zeros(2000, bool)
    ended[:10] = True
    ou.reset(ended)
    assert (ou.x[:10] == 0).all() and (ou.x[10:] != 0).any()


@pytest.mark.parametrize("process", ["ou", "gaussian"])
def test_noise_on_the_deterministic_action_stays_in_the_box(process: str) -> None:
    spec = env_spec(SIMPLE.env)
    (team,) = teams(spec, hidden=8, exploration=process, noise_sigma=0.3)
    policy = DeterministicActors(spec, team, 0)
    obs = [np.zeros((64, spec.agents[0].obs_dim), np.float32)]
    clean = policy.act(obs, explore=False)[0]
    noisy = policy.act(obs, explore=True)[0]
    assert np.allclose(clean, clean[0]) and not np.allclose(noisy, clean)
    assert ((noisy >= 0) & (noisy <= 1)).all()
    assert policy.exploration() == {"sigma": pytest.approx(0.3)}
    spread = np.abs(noisy - clean).mean()
    assert 0.05 < spread < 0.5


def test_ou_state_restarts_when_an_episode_ends_in_a_rollout() -> None:
    spec = env_spec(SIMPLE.env)
    policy = JointPolicy(spec, teams(spec, hidden=8, exploration="ou"), 0)
    rollout = Rollout(VectorEnv(SIMPLE.env, spec, [1, 2]), policy)
    try:
        for _ in range(24):
            rollout.step()
        ou = policy.policies[0].ou[0]  # type: ignore[attr-defined]
        assert (ou.x != 0).all()
        rollout.step()  # the 25th step ends both episodes
        assert (ou.x == 0).all()
    finally:
        rollout.venv.close()


def test_relaxed_is_the_default_and_epsilon_is_refused_for_actor_kinds() -> None:
    spec = env_spec(SIMPLE.env)
    (team,) = teams(spec, hidden=8)
    assert DeterministicActors(spec, team, 0).exploration() == {"temperature": 1.0}
    for process in ("epsilon", "boltzmann", "parameter"):
        (team,) = teams(spec, hidden=8, exploration=process)
        with pytest.raises(config.ConfigError, match=f"{process} exploration is dqn's"):
            DeterministicActors(spec, team, 0)


def test_schedules_follow_the_learners_clock_sent_with_the_weights() -> None:
    spec = env_spec(SIMPLE.env)
    policy = JointPolicy(spec, teams(spec, hidden=8, exploration="gaussian", noise_sigma=0.5,
                                     noise_sigma_final=0.1, noise_decay_steps=1000), 0)  # fmt: skip
    assert policy.exploration() == {"all": {"sigma": pytest.approx(0.5)}}
    policy.set_progress(500)
    assert policy.exploration() == {"all": {"sigma": pytest.approx(0.3)}}
