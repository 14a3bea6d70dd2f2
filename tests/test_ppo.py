"""The on-policy kinds (ippo, mappo): their losses by hand, the rollout queue's staleness
bound and chains, their settings, and a short learning check on a toy env."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from marl_zenoh import MAPPO, MARL, Frozen, config
from marl_zenoh.algorithms.ppo import StochasticActor, clipped_surrogate, gae, value_error
from marl_zenoh.config import ConfigError
from marl_zenoh.learner import LearnerCore, learn
from marl_zenoh.replay import Transitions
from marl_zenoh.sources import RolloutSource, chains
from marl_zenoh.specs import AgentSpec, EnvSpec, env_spec
from tests.helpers import random_transitions

SPEAKER, LISTENER = AgentSpec("speaker_0", 3, 3, True), AgentSpec("listener_0", 11, 5, False)
TWO = EnvSpec("simple_speaker_listener_v4", 25, (SPEAKER, LISTENER))


def test_gae_follows_chains_and_bootstraps_only_where_the_episode_goes_on() -> None:
    # rows 0 -> 2 -> 3 (3 terminates); row 1 alone (cut by truncation: bootstraps from V(o'))
    rew = np.array([1.0, 2.0, 0.5, -1.0])
    v = np.array([0.2, 0.4, 0.1, 0.3])
    v_next = np.array([0.7, 0.9, 0.6, 5.0])
    term = np.array([False, False, False, True])
    links = np.array([2, -1, 3, -1])
    g, lam = 0.9, 0.8
    d3 = -1.0 - 0.3  # terminated: nothing bootstrapped
    d2 = 0.5 + g * 0.6 - 0.1
    d1 = 2.0 + g * 0.9 - 0.4
    d0 = 1.0 + g * 0.7 - 0.2
    a3 = d3
    a2 = d2 + g * lam * a3
    a0 = d0 + g * lam * a2
    got = gae(rew, v, v_next, term, links, g, lam)
    np.testing.assert_allclose(got, [a0, d1, a2, a3], rtol=1e-12)
    # lambda 0: one-step TD errors; lambda 1 with V = 0: discounted returns
    np.testing.assert_allclose(gae(rew, v, v_next, term, links, g, 0.0), [d0, d1, d2, d3])
    z = np.zeros(4)
    np.testing.assert_allclose(gae(rew, z, z, term, links, g, 1.0)[0], 1.0 + g * 0.5 + g * g * -1.0)


def test_the_clipped_surrogate_by_hand() -> None:
    logp_old = torch.zeros(4)
    ratio = torch.tensor([0.5, 0.9, 1.1, 1.5])
    adv = torch.tensor([1.0, -1.0, 1.0, 1.0])
    loss, stats = clipped_surrogate(torch.log(ratio), logp_old, adv, clip=0.2)
    # min(r A, clip(r) A): 0.5 (unclipped is smaller), -0.9, 1.1, 1.2 (clipped)
    assert loss.item() == pytest.approx(-(0.5 - 0.9 + 1.1 + 1.2) / 4)
    assert stats["clip_fraction"] == pytest.approx(0.5)
    expected_kl = float(((ratio - 1) - torch.log(ratio)).mean())
    assert stats["approx_kl"] == pytest.approx(expected_kl)
    plain, _ = clipped_surrogate(torch.log(ratio), logp_old, adv, clip=0.0)
    assert plain.item() == pytest.approx(-(0.5 - 0.9 + 1.1 + 1.5) / 4)
    # a recorded log-probability far off (a rogue row): the ratio is bounded, the loss finite
    logp = torch.zeros(2, requires_grad=True)
    far, stats = clipped_surrogate(logp, torch.tensor([-900.0, 900.0]), -torch.ones(2), 0.2)
    far.backward()
    assert torch.isfinite(far) and math.isfinite(stats["approx_kl"])
    assert torch.isfinite(logp.grad).all()


def test_value_clipping_takes_the_larger_error() -> None:
    v_old, target = torch.tensor([0.0, 0.0]), torch.tensor([1.0, -1.0])
    v = torch.tensor([0.5, 0.1])
    # unclipped errors 0.25, 1.21; clipped at 0.2: v -> 0.2, 0.1: 0.64, 1.21; larger: .64, 1.21
    got = value_error(v, v_old, target, clip=0.2, delta=0.0)
    assert got.item() == pytest.approx((0.64 + 1.21) / 2)
    assert value_error(v, v_old, target, clip=0.0, delta=0.0).item() == pytest.approx(0.73)


@pytest.mark.parametrize("discrete", [True, False])
def test_the_recorded_log_probability_is_the_learners(discrete: bool) -> None:
    agent = AgentSpec("a", 4, 5, discrete)
    actor = StochasticActor(agent, 16, False)
    obs = torch.randn(64, 4)
    out = actor(obs).detach()
    act = actor.sample(out, torch.Generator().manual_seed(0)).detach()
    logp, entropy = actor.log_prob(out, act), actor.entropy(out, torch.Generator().manual_seed(1))
    if discrete:
        expected = torch.log_softmax(out, -1)[torch.arange(64), act.argmax(-1)]
        np.testing.assert_allclose(logp.detach(), expected, rtol=1e-5)
    else:  # the density of a = sigmoid(u), u ~ N(mean, std), by change of variables
        u = torch.logit(act.double())
        std = actor.log_std.detach().exp().double()
        normal = torch.distributions.Normal(out.double(), std).log_prob(u)
        expected = (normal - torch.log(act.double() * (1 - act.double()))).sum(-1)
        np.testing.assert_allclose(logp.detach().double(), expected, rtol=1e-3, atol=1e-3)
    if discrete:
        assert bool((entropy > 0).all())
    else:  # a density on (0, 1)^5 has entropy at most 0 (the uniform's); a draw's -log p
        assert float(entropy.detach().mean()) < 0


def version_rows(n: int, version: int, seed: int = 0):
    t = random_transitions(n, TWO, seed=seed)
    t.version[:] = version
    return t


def test_the_queue_drops_and_counts_what_is_too_old() -> None:
    q = RolloutSource(rows=10, max_lag=1)
    q.published(1, 0)
    q.add(version_rows(6, 1))
    q.add(version_rows(3, 99))  # a version this learner never handed out
    assert q.dropped == {"unknown_version": 3} and q.queued == 6
    q.published(2, 1)
    q.published(3, 2)  # two iterations on: version 1's rows are now 2 iterations old
    q.add(version_rows(4, 1))
    assert q.dropped == {"unknown_version": 3, "stale": 4}
    q.add(version_rows(10, 3))
    drawn = q.draw()  # the 6 rows queued under version 1 aged out while they waited
    assert drawn is not None and q.dropped["stale"] == 10
    t, _ = drawn
    assert len(t) == 10 and set(t.version.tolist()) == {3} and q.queued == 0


def test_the_queue_grants_room_only_and_refuses_more() -> None:
    q = RolloutSource(rows=8, max_lag=0)
    q.published(1, 0)
    assert q.room() == 16
    q.add(version_rows(12, 1))
    assert q.room() == 4 and q.ready()
    q.add(version_rows(7, 1))
    assert q.dropped == {"full": 3} and q.room() == 0
    t, _ = q.draw() or (None, None)
    assert t is not None and len(t) == 16 and q.room() == 16


def test_chains_link_each_sender_and_env_and_break_where_data_is_lost() -> None:
    spec = EnvSpec("x", 25, (AgentSpec("a", 1, 2, True),))
    t = random_transitions(6, spec)
    obs = np.array([0, 1, 0, 5, 2, 6], np.float32)[:, None]
    next_obs = np.array([1, 2, 1, 6, 3, 10], np.float32)[:, None]
    t = Transitions(**{**t._asdict(), "obs": (obs,), "next_obs": (next_obs,),
                       "term": (np.zeros(6, bool),), "trunc": np.zeros(6, bool),
                       "env": np.array([0, 0, 1, 1, 0, 1], np.uint16)})  # fmt: skip
    senders = ["w1", "w1", "w2", "w2", "w1", "w2"]
    # w1/env0: 0 -> 1 -> 4 (obs 1 = next 1, obs 2 = next 2); w2/env1: 2 -> 3 breaks (obs 5,
    # not 1), 3 -> 5 holds
    np.testing.assert_array_equal(chains(t, senders), [1, 4, -1, 5, -1, -1])
    t.trunc[1] = True  # an episode that ended there does not go on
    np.testing.assert_array_equal(chains(t, senders), [1, -1, -1, 5, -1, -1])


def test_on_policy_settings_are_checked_per_team() -> None:
    with pytest.raises(
        ConfigError, match=r"roster.p.hysteresis is a key of dqn, not of kind mappo"
    ):
        config.from_dict({"roster": {"p": {"agents": "*", "kind": "mappo", "hysteresis": 0.5}}})
    with pytest.raises(ConfigError, match=r"algo.epochs is a key of ippo, mappo, and no team"):
        config.from_dict({"algo": {"epochs": 3}})
    with pytest.raises(ConfigError, match=r"algo.clip must be >= 0"):
        config.from_dict({"algo": {"name": "ippo", "clip": -1.0}})
    cfg = config.from_dict({"algo": {"name": "mappo", "n_step": 3}})
    with pytest.raises(ConfigError, match=r"on-policy kinds take 1-step transitions"):
        LearnerCore(cfg, env_spec(cfg.env), device="cpu")


def test_a_mixed_run_trains_both_families_from_their_own_sources() -> None:
    cfg = config.from_dict({
        "env": {"name": "simple_speaker_listener_v4"},
        "algo": {"hidden": 16, "batch_size": 64},
        "roster": {"speaker": {"agents": "speaker_0", "kind": "mappo", "rollout_rows": 200,
                               "epochs": 2},
                   "listener": {"agents": "listener_0", "kind": "maddpg"}},
        "learner": {"learning_starts": 200, "samples_per_insert": 4.0},
    })  # fmt: skip
    seen: list[dict[str, float]] = []
    trained = learn(cfg, 1600, envs=4, on_update=lambda _core, m: seen.append(m))
    core = trained.core
    assert core.replay_updates > 0 and core.learners[0].updates > 0
    assert any("speaker_0/clip_fraction" in m for m in seen)
    assert any("listener_0/critic_loss" in m for m in seen)
    stats = core.rollout_stats()["speaker"]
    assert stats["used"] >= 200 * core.learners[0].updates and stats["dropped"] == {}
    # each iteration's policy was handed out at once: the queue heard of the latest one
    assert core.rollouts[0].iterations == core.learners[0].updates


def test_a_saved_mappo_system_loads_evaluates_and_plays_frozen(tmp_path: Path) -> None:
    import mpe2.simple_speaker_listener_v4 as sl

    small = {"hidden": 16, "rollout_rows": 200, "epochs": 1}
    system = MARL(sl.parallel_env(), agents={"all": MAPPO("*", **small)})
    system.learn(total_timesteps=800)
    path = tmp_path / "sl.pt"
    system.save(path)
    again = MARL.load(path)
    assert again.test(episodes=3)["episodes"] == 3
    # the saved speaker plays, never trained, beside a new listener that learns
    mixed = {"speaker_0": Frozen(path), "listener_0": MAPPO(**small)}
    frozen = MARL(sl.parallel_env(), agents=mixed)
    frozen.learn(total_timesteps=400)
    assert frozen.test(episodes=2)["episodes"] == 2


def test_a_resumed_core_refuses_rows_of_the_old_incarnation(tmp_path: Path) -> None:
    algo = {"name": "ippo", "hidden": 16, "rollout_rows": 100}
    cfg = config.from_dict({"env": {"name": "simple_speaker_listener_v4"}, "algo": algo})
    spec = env_spec(cfg.env)
    core = LearnerCore(cfg, spec, device="cpu")
    core.next_weights()
    old = version_rows(100, core.version, seed=1)
    core.save(tmp_path / "c.pt")
    again = LearnerCore(cfg, spec, device="cpu")
    again.load(tmp_path / "c.pt")
    again.add(old)  # acted before the restart: no iteration of this learner made it
    assert again.rollout_stats()["all"]["dropped"] == {"unknown_version": 100}
    again.next_weights()
    old.version[:] = again.version
    again.add(old)
    assert again.ready()
    # no team trains from replay: the rows are counted, never stored there
    assert again.inserted == 200 and len(again.replay) == 0


@pytest.mark.learning
@pytest.mark.parametrize("kind", ["ippo", "mappo"])
def test_ppo_learns_the_matching_env(kind: str) -> None:
    """MultiDiscrete and Box (bounds [-1, 1]) actions: a contextual bandit per step. Random
    play earns about 0.83 (matcher) and -1.2 (pointer) per step; the best, 2 and 0."""
    cfg = config.from_dict({
        "env": {"name": "tests.envs:matching", "max_cycles": 10},
        "algo": {"name": kind, "hidden": 32, "actor_lr": 3e-3, "critic_lr": 3e-3,
                 "rollout_rows": 400, "epochs": 4, "minibatches": 2, "entropy_coef": 0.0},
    })  # fmt: skip
    trained = learn(cfg, 24_000, envs=8)
    last = trained.episodes[-40:]
    matcher = np.mean([e.agent_returns[0] for e in last]) / 10
    pointer = np.mean([e.agent_returns[1] for e in last]) / 10
    assert matcher > 1.8 and pointer > -0.35, (matcher, pointer)


@pytest.mark.parametrize("discrete", [True, False])
def test_members_with_shared_weights_act_as_one_batch_with_the_same_draws(discrete: bool) -> None:
    """A shared-parameter team's members act through one forward pass; the actions and
    log-probabilities are those of acting member by member on the same noise."""
    from marl_zenoh.algorithms.ppo import SampledActors
    from tests.helpers import teams

    spec = EnvSpec("t", 25, tuple(AgentSpec(f"a{i}", 4, 5, discrete) for i in range(3)))
    (team,) = teams(spec, name="mappo", share_params=True)
    batched, alone = SampledActors(spec, team, 7), SampledActors(spec, team, 7)
    shared = [{k: v.numpy() for k, v in batched.actors[0].state_dict().items()}] * 3
    batched.load(shared)
    alone.load(shared)
    alone.one_batch = False
    assert batched.one_batch
    obs = [np.random.default_rng(i).standard_normal((6, 4)).astype(np.float32) for i in range(3)]
    a, b = batched.act(obs, explore=True), alone.act(obs, explore=True)
    for x, y, lx, ly in zip(a, b, batched.logp, alone.logp, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(lx, ly, rtol=1e-4, atol=1e-4)
    unequal = [{k: v + i for k, v in shared[0].items()} for i in range(3)]
    batched.load(unequal)
    assert not batched.one_batch  # members of different weights act one by one
