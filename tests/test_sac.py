"""SAC's equations: gradient isolation, frozen and soft-updated targets, the squashed Gaussian's
log-probability, the temperature's direction, the exact discrete expectations, checkpoints, and
a short real learning check on simple_v3."""

from __future__ import annotations

import copy
import io
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
import torch
from torch.distributions import AffineTransform, Normal, TanhTransform, TransformedDistribution

from marl_zenoh import config
from marl_zenoh.algorithms.base import Batch, to_batch
from marl_zenoh.algorithms.sac import (
    SAC,
    SACConfig,
    StochasticActors,
    actor_loss,
    alpha_loss,
    critic_loss,
    critic_target,
    group_samples,
    squashed_gaussian,
    squashed_log_prob,
)
from marl_zenoh.config import ConfigError
from marl_zenoh.evaluation import evaluate
from marl_zenoh.learner import joint_update, learn
from marl_zenoh.roster import Team
from marl_zenoh.specs import AgentSpec, EnvSpec
from tests.helpers import random_transitions

BOX = EnvSpec("test", 25, (AgentSpec("speaker", 3, 3, False), AgentSpec("listener", 11, 5, False)))
DISCRETE = EnvSpec(
    "test", 25, (AgentSpec("speaker", 3, 3, True), AgentSpec("listener", 11, 5, True))
)
RANDOM, ORACLE = -36.5, -6.2  # simple_v3 on the 100 evaluation seeds: uniform random, PD control


def team_of(spec: EnvSpec, members: Sequence[int] | None = None, **algo: Any) -> Team:
    cfg = SACConfig(**{"name": "sac", "hidden": 16, **algo})
    chosen = tuple(range(spec.n_agents)) if members is None else tuple(members)
    return Team("t", "sac", chosen, cfg, config.TeamConfig(("*",), "sac"))


def make(spec: EnvSpec = BOX, seed: int = 0, **algo: Any) -> SAC:
    return SAC(spec, team_of(spec, **algo), seed)


def batch_of(algo: SAC, n: int = 32) -> Batch:
    return to_batch(random_transitions(n, algo.spec, one_hot=True), algo.device)


def first_layer(critic: torch.nn.Module) -> int:
    return int(critic.get_submodule("net.0").in_features)  # type: ignore[arg-type]


def twins(algo: SAC, agent: int, target: bool = False) -> list[torch.nn.Module]:
    critics = algo.target_critics if target else algo.critics
    return [group[algo.pos[agent]] for group in critics]  # type: ignore[index]


def grads(module: torch.nn.Module) -> list[torch.Tensor | None]:
    return [p.grad for p in module.parameters()]


def zero_grads(algo: SAC) -> None:
    for m in (algo.actors, algo.critics, algo.target_critics):
        m.zero_grad(set_to_none=True)
    for la in algo.log_alphas:
        la.grad = None


def alpha(algo: SAC, group: int = 0) -> torch.Tensor:
    return algo.log_alphas[group].detach().exp()


@pytest.mark.parametrize("spec", [BOX, DISCRETE], ids=["box", "discrete"])
def test_actor_loss_puts_no_gradient_into_critics_or_alpha(spec: EnvSpec) -> None:
    algo = make(spec)
    batch = batch_of(algo)
    zero_grads(algo)
    loss, _, m = actor_loss(
        [1], batch, algo.actor_of[1], twins(algo, 1), algo.seen, alpha(algo, 1), None, batch.act
    )
    loss.backward()
    assert all(g is None for g in grads(algo.critics))
    assert all(la.grad is None for la in algo.log_alphas)
    assert all(g is not None and g.abs().sum() > 0 for g in grads(algo.actor_of[1]))
    assert all(g is None for g in grads(algo.actor_of[0]))  # only agent 1's actor is in this loss
    assert np.isfinite(m["actor_loss"]) and np.isfinite(m["entropy"])


@pytest.mark.parametrize("spec", [BOX, DISCRETE], ids=["box", "discrete"])
def test_critic_loss_puts_no_gradient_into_actor_alpha_or_targets(spec: EnvSpec) -> None:
    algo = make(spec)
    batch = batch_of(algo)
    zero_grads(algo)
    own = group_samples(algo.actor_of, algo.groups, batch.next_obs, algo.generator)
    nxt = [own[0].action, own[1].action]
    y = critic_target([0], batch, twins(algo, 0, target=True), nxt, own[0], algo.seen, 0.95,
                      alpha(algo), spec.agents[0].discrete)  # fmt: skip
    loss, m = critic_loss([0], batch, twins(algo, 0)[0], y, algo.seen)
    loss.backward()
    for module in (algo.actors, algo.target_critics, twins(algo, 0)[1], *twins(algo, 1)):
        assert all(g is None for g in grads(module))
    assert all(la.grad is None for la in algo.log_alphas)
    assert all(g is not None for g in grads(twins(algo, 0)[0]))
    assert np.isfinite(m["critic_loss"])


def test_box_critic_target_is_the_soft_bellman_backup() -> None:
    """y = r + gamma^m (1 - terminated) (min_j Q'_j(x', a') - alpha log pi(a'|o')): truncation
    alone still bootstraps."""
    algo = make(init_alpha=0.3)
    t = random_transitions(64, BOX)
    batch = to_batch(t, algo.device)
    own = group_samples(algo.actor_of, algo.groups, batch.next_obs, algo.generator)
    nxt = [own[0].action, own[1].action]
    y = critic_target([0], batch, twins(algo, 0, target=True), nxt, own[0], algo.seen, 0.9,
                      alpha(algo), False)  # fmt: skip
    with torch.no_grad():
        q1, q2 = (tc(list(batch.next_obs), nxt) for tc in twins(algo, 0, target=True))
        v = torch.minimum(q1, q2) - 0.3 * own[0].log_prob
    expected = batch.rew[0] + 0.9**batch.steps * (1 - batch.term[0]) * v
    assert torch.allclose(y, expected, atol=1e-5)
    assert bool((t.trunc & ~t.term[0]).any())  # the batch holds truncated, unterminated rows


def test_discrete_critic_target_is_the_exact_soft_value() -> None:
    """V(x') = sum_b pi(b|o') [min_j Q'_j(x', b, a'_-i) - alpha log pi(b|o')], by hand."""
    algo = make(DISCRETE, init_alpha=0.2)
    batch = batch_of(algo, 16)
    own = group_samples(algo.actor_of, algo.groups, batch.next_obs, algo.generator)
    nxt = [own[0].action, own[1].action]
    y = critic_target([1], batch, twins(algo, 1, target=True), nxt, own[1], algo.seen, 0.95,
                      alpha(algo, 1), True)  # fmt: skip
    v = torch.zeros(16)
    with torch.no_grad():
        for b in range(5):
            a = [nxt[0], torch.eye(5)[b].expand(16, 5)]
            q = torch.minimum(*(tc(list(batch.next_obs), a) for tc in twins(algo, 1, target=True)))
            p = own[1].log_prob[:, b]
            v += p.exp() * (q - 0.2 * p)
    expected = batch.rew[1] + 0.95**batch.steps * (1 - batch.term[1]) * v
    assert torch.allclose(y, expected, atol=1e-5)


def test_discrete_actor_loss_is_the_exact_expectation() -> None:
    """sum_b pi(b|o) [alpha log pi(b|o) - min_j Q_j(x, b, a_-i)], averaged: a hand loop."""
    algo = make(DISCRETE, init_alpha=0.5)
    batch = batch_of(algo, 8)
    loss, entropy, _ = actor_loss(
        [1], batch, algo.actor_of[1], twins(algo, 1), algo.seen, alpha(algo), None, batch.act
    )
    with torch.no_grad():
        log_p = torch.log_softmax(algo.actor_of[1](batch.obs[1]), dim=-1)
    total, h = 0.0, 0.0
    for row in range(8):
        for b in range(5):
            a = [batch.act[0][row : row + 1], torch.eye(5)[b : b + 1]]
            x = [o[row : row + 1] for o in batch.obs]
            with torch.no_grad():
                q = min(float(c(x, a)) for c in twins(algo, 1))
            p = float(log_p[row, b])
            total += math.exp(p) * (0.5 * p - q)
            h -= math.exp(p) * p
    assert loss.item() == pytest.approx(total / 8, abs=1e-5)
    assert entropy.item() == pytest.approx(h / 8, abs=1e-5)


def test_squashed_gaussian_log_prob_is_the_change_of_variables() -> None:
    mean = torch.tensor([[0.3, -1.2, 0.0]])
    log_std = torch.tensor([[-0.5, 0.4, 1.5]])
    x = torch.tensor([[0.7, -0.4, 2.0]])
    squash = [TanhTransform(), AffineTransform(0.5, 0.5)]
    reference = TransformedDistribution(Normal(mean, log_std.exp()), squash)
    a = (torch.tanh(x) + 1) / 2
    assert squashed_log_prob(x, mean, log_std).item() == pytest.approx(
        reference.log_prob(a).sum().item(), abs=1e-4
    )
    # 1-D: the density over a in (0, 1) integrates to 1 (a numerical change of variables).
    grid = torch.linspace(1e-6, 1 - 1e-6, 200_001, dtype=torch.float64)
    xs = torch.atanh(2 * grid - 1).unsqueeze(-1)
    m, s = torch.tensor([[0.4]], dtype=torch.float64), torch.tensor([[-0.3]], dtype=torch.float64)
    density = squashed_log_prob(xs, m, s).exp()
    assert torch.trapezoid(density, grid).item() == pytest.approx(1.0, abs=1e-3)
    # Finite where tanh saturates to the box's edge in float32.
    far = squashed_log_prob(torch.tensor([[30.0]]), torch.tensor([[29.0]]), torch.zeros(1, 1))
    assert torch.isfinite(far).all()


def test_squashed_gaussian_samples_lie_in_the_box_with_their_log_prob() -> None:
    out = torch.tensor([[0.5, -0.8, -0.4, -0.6]]).expand(5000, 4)  # mean (0.5, -0.8), log-std
    gen = torch.Generator().manual_seed(0)
    s = squashed_gaussian(out, gen)
    assert s.action.shape == (5000, 2)
    assert bool(((s.action >= 0) & (s.action <= 1)).all())
    # Undo the squash where float32 keeps enough digits of the action to do so.
    u = 2 * s.action.double() - 1
    inner = (u.abs() < 0.99).all(dim=-1)
    x = torch.atanh(u[inner])
    expected = squashed_log_prob(x, out[inner, :2].double(), out[inner, 2:].double())
    assert inner.float().mean() > 0.9
    assert torch.allclose(s.log_prob[inner].double(), expected, atol=1e-3)


@pytest.mark.parametrize("spec", [BOX, DISCRETE], ids=["box", "discrete"])
def test_alpha_rises_below_the_target_entropy_and_falls_above(spec: EnvSpec) -> None:
    """A Box policy's entropy on [0, 1]^d is at most 0 (uniform), so a target near 0 is above
    it and -10 d is below it; a categorical one is at most log n, 0.6 log n * 2 above it."""
    t = random_transitions(64, spec, one_hot=True)
    low, high = (1e-3, 10.0) if not spec.agents[0].discrete else (2.0, 1e-2)
    for scale, rises in ((low, True), (high, False)):
        algo = make(spec, target_entropy=scale, init_alpha=0.1, alpha_lr=1e-2)
        for _ in range(3):
            m = joint_update([algo], t)
        for name in ("speaker", "listener"):
            assert (m[f"{name}/alpha"] > 0.1) == rises, (scale, name, m[f"{name}/entropy"])


def test_alpha_loss_gradient_has_the_sign_of_the_entropy_gap() -> None:
    log_alpha = torch.tensor(0.0, requires_grad=True)
    alpha_loss(log_alpha, torch.tensor(-3.0), -1.0).backward()
    assert log_alpha.grad is not None and log_alpha.grad.item() == pytest.approx(-2.0)


def test_targets_stay_frozen_with_tau_zero() -> None:
    algo = make(tau=0.0)
    before = copy.deepcopy(algo.target_critics.state_dict())
    online = copy.deepcopy(algo.critics.state_dict())
    joint_update([algo], random_transitions(64, BOX))
    after = algo.target_critics.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert any(not torch.equal(online[k], algo.critics.state_dict()[k]) for k in online)


def test_targets_move_tau_of_the_way_to_the_updated_critics() -> None:
    algo = make(tau=0.25)
    before = copy.deepcopy(algo.target_critics.state_dict())
    joint_update([algo], random_transitions(64, BOX))
    online, after = algo.critics.state_dict(), algo.target_critics.state_dict()
    for k in before:
        assert torch.allclose(after[k], 0.75 * before[k] + 0.25 * online[k], atol=1e-6), k
    assert any(not torch.equal(before[k], after[k]) for k in before)


def test_update_trains_every_network_with_finite_labelled_metrics() -> None:
    algo = make()
    nets = {n: copy.deepcopy(getattr(algo, n).state_dict())
            for n in ("actors", "critics", "target_critics")}  # fmt: skip
    metrics = joint_update([algo], random_transitions(128, BOX))
    for name, before in nets.items():
        now = getattr(algo, name).state_dict()
        assert any(not torch.equal(before[k], now[k]) for k in before), name
    assert all(np.isfinite(v) for v in metrics.values())
    for agent in ("speaker", "listener"):
        keys = {"critic_loss", "critic_loss2", "actor_loss", "alpha", "entropy", "q"}
        assert {f"{agent}/{k}" for k in keys} <= set(metrics)


def test_centralised_and_local_critic_input_widths() -> None:
    everyone = make(critic_input="all")
    assert everyone.seen == {0: [0, 1], 1: [0, 1]}
    for agent in (0, 1):
        assert all(first_layer(c) == 3 + 3 + 11 + 5 for c in twins(everyone, agent))
    own = make(critic_input="own")
    assert own.seen == {0: [0], 1: [1]}
    assert all(first_layer(c) == 3 + 3 for c in twins(own, 0))
    assert all(first_layer(c) == 11 + 5 for c in twins(own, 1))
    assert all(np.isfinite(v) for v in joint_update([own], random_transitions(32, BOX)).values())


def test_shared_parameters_serve_every_member() -> None:
    spec = EnvSpec("test", 25, tuple(AgentSpec(f"agent_{i}", 6, 5, False) for i in range(3)))
    algo = make(spec, share_params=True)
    assert algo.groups == [[0, 1, 2]]
    assert algo.actor_of[0] is algo.actor_of[2]
    assert algo.seen[1] == [1, 0, 2]  # own observation and action first
    metrics = joint_update([algo], random_transitions(32, spec))
    assert all(np.isfinite(v) for v in metrics.values())
    arrays = algo.policy_arrays()
    assert len(arrays) == 3 and all(np.array_equal(arrays[0][k], arrays[2][k]) for k in arrays[0])


def test_two_teams_see_each_others_next_actions() -> None:
    """Each team's centralised critics take the other team's a' from its next_actions."""
    a = SAC(BOX, team_of(BOX, [0]), 0)
    b = SAC(BOX, team_of(BOX, [1]), 1)
    assert a.seen == {0: [0, 1]}
    metrics = joint_update([a, b], random_transitions(64, BOX))
    assert {"speaker/critic_loss", "listener/critic_loss"} <= set(metrics)
    assert all(np.isfinite(v) for v in metrics.values())


def test_current_others_actions_come_from_their_policies() -> None:
    algo = make(others_actions="current")
    batch = batch_of(algo)
    asked: list[int] = []

    def current() -> list[torch.Tensor]:
        asked.append(1)
        return algo.current_actions(batch)

    algo.update(batch, algo.next_actions(batch), current)
    assert asked


def test_state_dict_round_trip_continues_identically() -> None:
    t = random_transitions(64, DISCRETE, one_hot=True)
    first = make(DISCRETE)
    for _ in range(2):
        joint_update([first], t)
    buffer = io.BytesIO()
    torch.save(first.state_dict(), buffer)
    buffer.seek(0)
    second = make(DISCRETE, seed=5)
    second.load_state_dict(torch.load(buffer, weights_only=True))
    assert second.updates == 2
    assert joint_update([first], t) == joint_update([second], t)
    for p, q in zip(first.policy_arrays(), second.policy_arrays(), strict=True):
        assert all(np.array_equal(p[k], q[k]) for k in p)


@pytest.mark.parametrize("spec", [BOX, DISCRETE], ids=["box", "discrete"])
def test_stochastic_actors_load_the_learners_weights_and_act(spec: EnvSpec) -> None:
    algo = make(spec)
    policy = StochasticActors(spec, algo.team, seed=3)
    assert policy.shapes() == [{k: v.shape for k, v in p.items()} for p in algo.policy_arrays()]
    policy.load(algo.policy_arrays())
    obs = [np.random.default_rng(0).normal(size=(64, a.obs_dim)).astype(np.float32)
           for a in spec.agents]  # fmt: skip
    greedy, explored = policy.act(obs, explore=False), policy.act(obs, explore=True)
    assert [a.shape for a in greedy] == [(64, 3), (64, 5)]
    again = policy.act(obs, explore=False)
    assert all(np.array_equal(a, b) for a, b in zip(again, greedy, strict=True))
    for agent, mode, drawn in zip(spec.agents, greedy, explored, strict=True):
        assert mode.dtype == drawn.dtype == np.float32
        assert not np.array_equal(mode, drawn)  # a sample, not the mode
        if agent.discrete:
            assert np.all(drawn.sum(axis=1) == 1) and np.all(mode.sum(axis=1) == 1)
        else:
            assert np.all((drawn >= 0) & (drawn <= 1)) and np.all((mode >= 0) & (mode <= 1))
    with torch.no_grad():  # the mode is the learner's actor's
        out = algo.actor_of[0](torch.from_numpy(obs[0]))
    want = np.eye(3)[out.argmax(-1).numpy()] if spec.agents[0].discrete else (
        (torch.tanh(out[:, :3]) + 1) / 2).numpy()  # fmt: skip
    assert np.allclose(greedy[0], want, atol=1e-6)


@pytest.mark.parametrize(
    ("algo", "words"),
    [({"exploration": "ou"}, "exploration"), ({"obs_norm": True}, "obs_norm"),
     ({"others_actions": "joint"}, "joint")],
)  # fmt: skip
def test_refuses_what_it_cannot_do_in_one_line(algo: dict[str, Any], words: str) -> None:
    for build in (lambda: make(**algo), lambda: StochasticActors(BOX, team_of(BOX, **algo), 0)):
        with pytest.raises(ConfigError, match=words) as e:
            build()
        assert "team t" in str(e.value) and "\n" not in str(e.value)


def test_refuses_multidiscrete_actions() -> None:
    spec = EnvSpec("test", 25, (AgentSpec("a", 3, 5, True, nvec=(2, 3)),))
    with pytest.raises(ConfigError, match="MultiDiscrete"):
        make(spec)


def score(env: dict[str, object], steps: int, seed: int = 0) -> tuple[float, dict[str, float]]:
    cfg = config.from_dict({
        "seed": seed,
        "env": {"name": "simple_v3", **env},
        "algo": {"name": "sac", "batch_size": 256, "hidden": 64},
        "learner": {"learning_starts": 2000, "samples_per_insert": 20.0},
    })  # fmt: skip
    last: dict[str, float] = {}
    trained = learn(cfg, steps, envs=4, on_update=lambda _core, m: last.update(m))
    result = evaluate(trained.policy, cfg.env, trained.core.spec, 100, cfg.eval.seed)
    assert all(np.isfinite(v) for v in last.values()), last
    return (result["return"] - RANDOM) / (ORACLE - RANDOM), last


@pytest.mark.learning
def test_sac_learns_simple_with_box_actions() -> None:
    """From random to near the oracle in 12k steps (about 800 updates): seeds 0, 1, 2 scored
    0.94, 0.93, 0.95 (0.98, 0.97, 0.98 at 25k)."""
    normalised, _ = score({}, 12_000)
    assert normalised >= 0.8, f"normalised eval score {normalised:.2f}"


@pytest.mark.learning
def test_sac_trains_with_discrete_actions() -> None:
    """A shorter discrete run (8k steps, about 470 updates): finite metrics and well above
    random. Seeds 0, 1, 2 scored 0.82, 0.83, 0.89 (25k steps: 0.93)."""
    normalised, last = score({"options": {"continuous_actions": False}}, 8_000)
    assert "agent_0/alpha" in last
    assert normalised > 0.5, f"normalised eval score {normalised:.2f}"
