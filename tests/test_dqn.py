"""Independent double DQN: gradient isolation, targets, the TD target, MultiDiscrete heads,
epsilon-greedy acting, checkpoints, refusals, and a short real learning check on simple_v3.

Levels on the 100 evaluation seeds of simple_v3 (summed return, 25 steps): uniform random
-36.5, a hand-written PD controller to the landmark -6.2.
"""

from __future__ import annotations

import copy
import io
import itertools
import time
from typing import Any

import numpy as np
import pytest
import torch

from marl_zenoh import config
from marl_zenoh.algorithms.base import Batch, to_batch, uniform_actions
from marl_zenoh.algorithms.dqn import DQN, GreedyQ, q_loss, td_target
from marl_zenoh.algorithms.kinds import learner_for, policy_for
from marl_zenoh.config import ConfigError
from marl_zenoh.evaluation import evaluate
from marl_zenoh.learner import joint_update, learn
from marl_zenoh.replay import Field, Transitions, build
from marl_zenoh.roster import Team, resolve
from marl_zenoh.specs import AgentSpec, EnvSpec

RANDOM, ORACLE = -36.5, -6.2

# Two Discrete agents of one kind (they may share a network), a MultiDiscrete one, and a Box
# agent outside the dqn team.
SPEC = EnvSpec(
    "test",
    25,
    (
        AgentSpec("agent_0", 4, 5, True),
        AgentSpec("agent_1", 4, 5, True),
        AgentSpec("a", 4, 5, True, nvec=(2, 3)),
        AgentSpec("box", 3, 2, False),
    ),
)
ROSTER = {
    "q": {"agents": ["agent_*", "a"], "kind": "dqn"},
    "rest": {"agents": "box", "kind": "random"},
}


def teams(**algo: Any) -> list[Team]:
    cfg = config.from_dict({"algo": {"hidden": 16, "batch_size": 64, **algo}, "roster": ROSTER})
    return resolve(cfg, SPEC)


def dqn_team(**algo: Any) -> Team:
    return next(t for t in teams(**algo) if t.kind == "dqn")


def make(seed: int = 0, **algo: Any) -> DQN:
    return DQN(SPEC, dqn_team(**algo), seed)


def transitions(n: int, seed: int = 0) -> Transitions:
    """n random joint transitions: one-hot actions per segment for the categorical agents,
    1-3 step spans, some terminated and some truncated rows."""
    rng = np.random.default_rng(seed)

    def fill(f: Field, agent: AgentSpec | None) -> np.ndarray:
        shape = f.shape(n, agent)
        if f.name == "act":
            assert agent is not None
            return uniform_actions(agent, n, rng)
        if f.name == "steps":
            return rng.integers(1, 4, n).astype(np.uint8)
        if f.name == "version":
            return np.zeros(n, np.int64)
        if f.boolean:
            return rng.random(shape) < 0.3
        return rng.normal(size=shape).astype(np.float32)

    return build(SPEC, fill)


def batch_of(n: int = 64, seed: int = 0) -> Batch:
    return to_batch(transitions(n, seed), torch.device("cpu"))


def grads(module: torch.nn.Module) -> list[torch.Tensor | None]:
    return [p.grad for p in module.parameters()]


def params(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return copy.deepcopy(module.state_dict())


@pytest.mark.parametrize("share", [False, True])
def test_loss_moves_only_its_own_online_network(share: bool) -> None:
    algo = make(share_params=share)
    assert algo.members == [0, 1, 2]
    assert algo.groups == ([[0, 1], [2]] if share else [[0], [1], [2]])
    batch = batch_of()
    for g, members in enumerate(algo.groups):
        algo.q.zero_grad(set_to_none=True)
        loss, m = algo.loss(g, batch)
        loss.backward()
        assert np.isfinite(m["q_loss"])
        assert all(p.grad is None for p in algo.target_q.parameters())
        for i in algo.members:
            if i in members:
                assert all(d is not None and d.abs().sum() > 0 for d in grads(algo.online(i)))
            else:
                assert all(d is None for d in grads(algo.online(i)))


def test_joint_update_beside_another_team() -> None:
    """Through the learner's joint update beside a random team: every member's network moves,
    the metrics are labelled per agent and finite, and the next actions handed to the other
    teams are the target network's greedy ones."""
    q_team, random_team = sorted(teams(), key=lambda t: t.kind)  # "dqn" < "random"
    learners = [learner_for(SPEC, t, 0, torch.device("cpu")) for t in (q_team, random_team)]
    algo = learners[0]
    assert isinstance(algo, DQN)
    before = params(algo.q)
    metrics = joint_update(learners, transitions(64))
    now = algo.q.state_dict()
    for p in range(len(algo.members)):
        keys = [k for k in before if k.startswith(f"{p}.")]
        assert any(not torch.equal(before[k], now[k]) for k in keys)
    for name in ("agent_0", "agent_1", "a"):
        for key in ("q_loss", "q", "target", "q_grad"):
            assert np.isfinite(metrics[f"{name}/{key}"])
    assert metrics["q/lr_scale"] == 1.0
    batch = batch_of()
    for i, a in zip(algo.members, algo.next_actions(batch), strict=True):
        with torch.no_grad():
            q = algo.target(i)(batch.next_obs[i]).numpy()
        assert np.array_equal(argmaxes(a.numpy(), i), argmaxes(q, i))


def argmaxes(x: np.ndarray, agent: int) -> np.ndarray:
    """[B, components]: the argmax of each of the agent's segments."""
    cuts = np.cumsum(SPEC.agents[agent].segments)[:-1]
    return np.stack([part.argmax(axis=1) for part in np.split(x, cuts, axis=1)], axis=1)


def test_targets_stay_frozen_with_tau_zero() -> None:
    algo = make(tau=0.0)
    target, online = params(algo.target_q), params(algo.q)
    algo.update(batch_of(), [], lambda: [])
    assert all(torch.equal(target[k], v) for k, v in algo.target_q.state_dict().items())
    assert any(not torch.equal(online[k], v) for k, v in algo.q.state_dict().items())


def test_targets_move_by_tau() -> None:
    algo = make(tau=0.3)
    target = params(algo.target_q)
    algo.update(batch_of(), [], lambda: [])
    online = algo.q.state_dict()
    for k, v in algo.target_q.state_dict().items():
        assert not torch.equal(v, target[k])
        assert torch.allclose(v, 0.7 * target[k] + 0.3 * online[k], atol=1e-6)


def test_td_target_by_hand() -> None:
    """Components (2, 3); row 0 bootstraps over 1 step, row 1 is terminated after 3."""
    q_next_target = torch.tensor([[1.0, 4.0, 2.0, 0.0, 7.0], [3.0, 0.0, 5.0, 6.0, 1.0]])
    q_next_online = torch.tensor([[5.0, 0.0, 0.0, 9.0, 1.0], [0.0, 1.0, 5.0, 0.0, 0.0]])
    rew, term = torch.tensor([1.0, -2.0]), torch.tensor([0.0, 1.0])
    discount = 0.9 ** torch.tensor([1.0, 3.0])
    double = td_target(rew, term, discount, q_next_target, q_next_online, (2, 3))
    # online picks component 0 -> 0 (target 1.0), component 1 -> 1 (target 0.0)
    assert torch.allclose(double, torch.tensor([[1.9, 1.0], [-2.0, -2.0]]))
    plain = td_target(rew, term, discount, q_next_target, None, (2, 3))
    # the target network's own max: 4.0 and 7.0
    assert torch.allclose(plain, torch.tensor([[1 + 0.9 * 4.0, 1 + 0.9 * 7.0], [-2.0, -2.0]]))


@pytest.mark.parametrize("double_q", [True, False])
def test_update_uses_the_double_q_target(double_q: bool) -> None:
    """The learner's target and loss against the formula computed here in numpy, on a batch
    with n-step spans, terminations and truncated but unterminated rows."""
    gamma = 0.9
    algo = make(double_q=double_q, gamma=gamma)
    with torch.no_grad():  # the online network apart from its target, so their argmaxes differ
        for p in algo.q.parameters():
            p.add_(0.3 * torch.randn_like(p))
    t = transitions(128, seed=3)
    assert bool((t.trunc & ~t.term[2]).any())
    batch = to_batch(t, torch.device("cpu"))
    expected: dict[str, tuple[float, float, float]] = {}
    for i in algo.members:
        segments = SPEC.agents[i].segments
        with torch.no_grad():
            qt = algo.target(i)(batch.next_obs[i]).numpy()
            qo = algo.online(i)(batch.next_obs[i]).numpy()
            q = algo.online(i)(batch.obs[i]).numpy()
        bounds = np.cumsum((0, *segments))
        ys, qs = [], []
        for lo, hi in itertools.pairwise(bounds):
            chooser = qo if double_q else qt
            pick = lo + chooser[:, lo:hi].argmax(axis=1)
            assert (qo[:, lo:hi].argmax(axis=1) != qt[:, lo:hi].argmax(axis=1)).any()
            bootstrap = qt[np.arange(len(qt)), pick]
            y = t.rew[i] + gamma**t.steps * (1 - t.term[i]) * bootstrap
            a = lo + t.act[i][:, lo:hi].argmax(axis=1)
            ys.append(y)
            qs.append(q[np.arange(len(q)), a])
        err = np.abs(np.stack(qs) - np.stack(ys))
        huber = np.where(err < 1, 0.5 * err**2, err - 0.5).mean()
        expected[SPEC.agents[i].name] = (float(np.mean(ys)), float(np.mean(qs)), float(huber))
    metrics = algo.update(batch, [], lambda: [])
    for name, (y, q, loss) in expected.items():
        assert metrics[f"{name}/target"] == pytest.approx(y, rel=1e-4, abs=1e-5)
        assert metrics[f"{name}/q"] == pytest.approx(q, rel=1e-4, abs=1e-5)
        assert metrics[f"{name}/q_loss"] == pytest.approx(loss, rel=1e-4, abs=1e-5)


def test_multidiscrete_agent_gets_one_head_per_component() -> None:
    algo = make()
    net = algo.online(2)
    assert net(torch.zeros(1, 4)).shape == (1, 5)  # heads of 2 and 3
    batch = batch_of(200)
    policy = GreedyQ(SPEC, dqn_team(), 0)
    policy.load(algo.policy_arrays())
    obs = [o.numpy() for o in batch.obs[:3]]
    for explore in (False, True):
        a = policy.act(obs, explore)[2]
        assert a.shape == (200, 5) and a.dtype == np.float32
        assert set(np.unique(a)) <= {0.0, 1.0}
        assert (a[:, :2].sum(1) == 1).all() and (a[:, 2:].sum(1) == 1).all()
    with torch.no_grad():
        q = net(batch.obs[2]).numpy()
    greedy = policy.act(obs, explore=False)[2]
    # per component, not one argmax over all five values
    assert (greedy[:, :2].argmax(1) == q[:, :2].argmax(1)).all()
    assert (greedy[:, 2:].argmax(1) == q[:, 2:].argmax(1)).all()
    both = algo.current_actions(batch)[2]
    assert torch.equal(both, torch.from_numpy(greedy))


@pytest.mark.parametrize("decay", ["linear", "exponential"])
def test_epsilon_follows_the_schedule(decay: str) -> None:
    policy = GreedyQ(
        SPEC,
        dqn_team(epsilon_start=1.0, epsilon_final=0.1, epsilon_decay_steps=1000,
                 epsilon_decay=decay),
        seed=0,
    )  # fmt: skip
    obs = [np.random.default_rng(1).normal(size=(20_000, 4)).astype(np.float32)] * 3
    greedy = policy.act(obs, explore=False)
    for t in (0, 250, 500, 1000, 5000):
        policy.set_progress(t)
        frac = min(t / 1000, 1.0)
        want = 1.0 - 0.9 * frac if decay == "linear" else 0.1**frac
        assert policy.exploration()["epsilon"] == pytest.approx(want)
        acted = policy.act(obs, explore=True)
        # a random action equals the greedy one with chance 1/5 (Discrete(5)), 1/6 (2 x 3)
        for p, same in ((0, 1 / 5), (2, 1 / 6)):
            changed = np.mean((acted[p] != greedy[p]).any(axis=1))
            assert changed == pytest.approx(want * (1 - same), abs=0.015)
        # without exploration: greedy and deterministic, whatever epsilon is now
        again = policy.act(obs, explore=False)
        assert all(np.array_equal(a, b) for a, b in zip(again, greedy, strict=True))


@pytest.mark.parametrize("temperature", [0.5, 2.0])
def test_boltzmann_samples_softmax_of_q_over_t(temperature: float) -> None:
    policy = GreedyQ(SPEC, dqn_team(exploration="boltzmann", temperature=temperature), seed=0)
    assert policy.exploration() == {"temperature": temperature}
    obs = np.random.default_rng(1).normal(size=(1, 4)).astype(np.float32)
    many = [np.repeat(obs, 40_000, axis=0)] * 3
    with torch.no_grad():
        q = policy.q[2](torch.from_numpy(obs)).numpy()[0]
    acted = policy.act(many, explore=True)[2]
    # per component (2 and 3 values): frequencies match softmax(Q / T) of that component
    for start, n in ((0, 2), (2, 3)):
        z = q[start : start + n] / temperature
        want = np.exp(z - z.max()) / np.exp(z - z.max()).sum()
        got = acted[:, start : start + n].mean(axis=0)
        assert np.allclose(got, want, atol=0.01), (got, want)
    greedy = policy.act(many, explore=False)[2]
    assert (greedy == greedy[0]).all()  # without exploration: the argmax, every row


def test_hysteresis_slows_only_the_falls() -> None:
    """algo.hysteresis = b: a Q value above its target moves b times as far; one below it, as in
    plain DQN; and the team's update passes the setting on."""
    q = torch.tensor([[1.0, 3.0], [2.0, -1.0]], requires_grad=True)  # one component of 2
    act = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    y = torch.tensor([[0.5], [0.0]])  # row 0: Q 1.0 above 0.5; row 1: Q -1.0 below 0.0
    grads = []
    for b in (1.0, 0.25):
        (g,) = torch.autograd.grad(q_loss(q, act, y, (2,), hysteresis=b)[0], q)
        grads.append(g)
    assert grads[1][0, 0] == pytest.approx(0.25 * grads[0][0, 0].item()) and grads[0][0, 0] > 0
    assert grads[1][1, 1] == pytest.approx(grads[0][1, 1].item()) and grads[0][1, 1] < 0
    plain, hysteretic = make(seed=0), make(seed=0, hysteresis=0.25)
    batch = batch_of(32, seed=3)
    assert hysteretic.loss(0, batch)[0] < plain.loss(0, batch)[0]  # some terms weigh less


@pytest.mark.parametrize("process", ["epsilon", "boltzmann"])
def test_held_exploration_lasts_an_episode(process: str) -> None:
    """exploration_hold = "episode": on a constant observation each row keeps the action its
    episode's draws gave it; rows whose episode ended draw again, the others keep theirs."""
    team = dqn_team(exploration=process, exploration_hold="episode", epsilon_final=1.0,
                    epsilon_start=1.0, temperature=100.0)  # fmt: skip
    policy = GreedyQ(SPEC, team, seed=0)
    obs = [np.zeros((64, a.obs_dim), np.float32) for a in policy.agents]
    first = policy.act(obs, explore=True)
    for _ in range(3):
        assert all(np.array_equal(a, b) for a, b in zip(policy.act(obs, True), first, strict=True))
    ended = np.zeros(64, np.bool_)
    ended[:32] = True
    policy.episodes_ended(ended)
    after = policy.act(obs, explore=True)
    for a, b in zip(after, first, strict=True):
        assert np.array_equal(a[32:], b[32:])  # still in their episode
        assert not np.array_equal(a[:32], b[:32])  # new episodes, new draws
    stepwise = GreedyQ(SPEC, dqn_team(exploration=process, epsilon_final=1.0, epsilon_start=1.0,
                                      temperature=100.0), seed=0)  # fmt: skip
    a, b = stepwise.act(obs, True), stepwise.act(obs, True)
    assert not all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_parameter_noise_is_one_perturbation_per_period_shared_by_the_workers() -> None:
    """exploration = "parameter": the greedy action of a perturbed Q network, the noise a
    function of the run's shared seed and the period only: two workers' policies (seeds of
    their own) act alike, keep the noise while new weights load, and draw new noise in the
    next period; sigma 0 acts greedily."""
    team = dqn_team(exploration="parameter", exploration_period=100, noise_sigma=1.0)
    a, b = GreedyQ(SPEC, team, seed=0), GreedyQ(SPEC, team, seed=1)
    b.q.load_state_dict(a.q.state_dict())
    a.shared_seed = b.shared_seed = 7
    obs = [np.random.default_rng(1).normal(size=(2_000, agent.obs_dim)).astype(np.float32)
           for agent in a.agents]  # fmt: skip
    greedy = a.act(obs, explore=False)
    first = a.act(obs, explore=True)
    assert all(np.array_equal(x, y) for x, y in zip(first, b.act(obs, True), strict=True))
    changed = np.mean((first[0] != greedy[0]).any(axis=1))
    assert 0.05 < changed < 0.95, changed  # a deviation that depends on the observation
    assert a.exploration() == {"sigma": 1.0}

    def directions(policy: GreedyQ) -> list[torch.Tensor]:
        pairs = zip(policy.q.parameters(), policy.perturbed.parameters(), strict=True)
        return [(p - w) / torch.std(w, correction=0) for w, p in pairs]

    before = directions(a)
    with torch.no_grad():
        for w in a.q.parameters():
            w.mul_(1.5)  # new weights, in place, as a weights message loads them
    a.set_progress(99)  # the same period
    assert not all(np.array_equal(x, y) for x, y in zip(a.act(obs, True), first, strict=True))
    assert all(torch.allclose(x, y, atol=1e-4) for x, y in zip(directions(a), before, strict=True))
    a.set_progress(100)  # the next period: new noise
    a.act(obs, True)
    assert not torch.allclose(directions(a)[0], before[0])
    quiet = GreedyQ(SPEC, dqn_team(exploration="parameter", noise_sigma=0.0), seed=0)
    quiet.q.load_state_dict(b.q.state_dict())
    assert all(np.array_equal(x, y) for x, y in zip(quiet.act(obs, True), b.act(obs, False),
                                                    strict=True))  # fmt: skip


def test_workers_share_the_runs_seed_for_noise_that_must_agree() -> None:
    from marl_zenoh.rollout import JointPolicy, team_seed

    spec = EnvSpec("test", 25, SPEC.agents[:3])
    teams = resolve(config.from_dict({"roster": {"q": {"agents": "*", "kind": "dqn"}}}), spec)
    one, two = (JointPolicy(spec, teams, seed, run_seed=5) for seed in (1, 2))
    assert one.policies[0].shared_seed == two.policies[0].shared_seed == team_seed(5, 0)
    assert JointPolicy(spec, teams, 3).policies[0].shared_seed == team_seed(3, 0)


def test_state_dict_round_trip_restores_outputs_and_optimisers() -> None:
    a = make(seed=0, lr_decay_updates=10, lr_final_fraction=0.5)
    sample = transitions(64, seed=1)
    for _ in range(3):
        joint_update([a], sample)
    buffer = io.BytesIO()
    torch.save(a.state_dict(), buffer)
    buffer.seek(0)
    b = make(seed=1, lr_decay_updates=10, lr_final_fraction=0.5)
    b.load_state_dict(torch.load(buffer, weights_only=True))
    batch = batch_of(32, seed=2)
    for i in a.members:
        for net in ("online", "target"):
            with torch.no_grad():
                assert torch.equal(
                    getattr(a, net)(i)(batch.obs[i]), getattr(b, net)(i)(batch.obs[i])
                )
    assert b.updates == a.updates == 3
    # the optimisers' moments and the lr schedule came back too: the next step is the same
    ma, mb = joint_update([a], sample), joint_update([b], sample)
    assert ma == mb and ma["q/lr_scale"] == pytest.approx(1 - 0.5 * 3 / 10)
    assert all(torch.equal(v, b.q.state_dict()[k]) for k, v in a.q.state_dict().items())


def test_policy_arrays_load_into_the_workers_policy() -> None:
    """What the learner hands out fits what GreedyQ takes, also from a shared network, and
    the worker then acts as the learner's online network."""
    algo = make(share_params=True)
    policy = policy_for(SPEC, dqn_team(share_params=True), 0)
    assert isinstance(policy, GreedyQ)
    arrays = algo.policy_arrays()
    shapes = [{k: v.shape for k, v in member.items()} for member in arrays]
    assert shapes == policy.shapes()
    policy.load(arrays)
    batch = batch_of(50)
    acted = policy.act([o.numpy() for o in batch.obs[:3]], explore=False)
    for mine, theirs in zip(algo.current_actions(batch), acted, strict=True):
        assert torch.equal(mine, torch.from_numpy(theirs))


@pytest.mark.parametrize(
    "roster",
    [
        {"q": {"agents": "*", "kind": "dqn", "exploration": "ou"}},
        {"q": {"agents": "*", "kind": "dqn", "obs_norm": True}},
    ],
)
def test_refuses_what_it_cannot_do(roster: dict[str, Any]) -> None:
    spec = EnvSpec("test", 25, SPEC.agents[:3])
    team = resolve(config.from_dict({"roster": roster}), spec)[0]
    for build_one in (lambda: DQN(spec, team, 0), lambda: GreedyQ(spec, team, 0)):
        with pytest.raises(ConfigError, match="team q") as e:
            build_one()
        assert "\n" not in str(e.value)


def test_refuses_box_actions() -> None:
    cfg = config.from_dict({"algo": {"name": "dqn"}})
    team = Team("all", "dqn", (0, 3), cfg.algo, config.TeamConfig(agents=("*",), kind="dqn"))
    with pytest.raises(ConfigError, match=r"team all: .*box acts in Box"):
        DQN(SPEC, team, 0)


@pytest.mark.learning
def test_dqn_learns_simple() -> None:
    """Discrete simple_v3 from random to near the oracle in about ten seconds of one core."""
    cfg = config.from_dict({
        "env": {"name": "simple_v3", "options": {"continuous_actions": False}},
        "algo": {"name": "dqn", "hidden": 64, "batch_size": 128, "critic_lr": 1e-3,
                 "tau": 0.01, "epsilon_decay_steps": 8000},
        "learner": {"learning_starts": 1000, "samples_per_insert": 8.0},
    })  # fmt: skip
    start = time.perf_counter()
    trained = learn(cfg, 15_000, envs=4)
    first = sum(e.ret for e in trained.episodes[:40]) / 40
    assert first < -25, "the start should look random"
    result = evaluate(trained.policy, cfg.env, trained.core.spec, 100, cfg.eval.seed)
    score = (result["return"] - RANDOM) / (ORACLE - RANDOM)
    took = time.perf_counter() - start
    print(f"dqn simple_v3: return {result['return']:.2f}, score {score:.2f}, "
          f"reach {result['reach']:.2f}, {took:.1f} s")  # fmt: skip
    assert score >= 0.8, f"eval return {result['return']:.2f} (normalised {score:.2f})"
