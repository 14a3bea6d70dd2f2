"""MADDPG's equations: gradient isolation, frozen targets, soft updates, Gumbel-softmax."""

import copy
import io

import numpy as np
import pytest
import torch

from marl_zenoh import config
from marl_zenoh.algorithms.base import to_batch
from marl_zenoh.algorithms.maddpg import (
    MADDPG,
    DeterministicActors,
    actor_loss,
    critic_loss,
    critic_target,
    group_actions,
    soft_update,
)
from marl_zenoh.algorithms.maddpg.settings import MADDPGConfig
from marl_zenoh.networks import Actor, as_actors, gumbel_softmax, make_actors, relaxed_bernoulli
from marl_zenoh.specs import AgentSpec, EnvSpec, env_spec
from tests.helpers import SPEC, maddpg, random_transitions, update


def make(name: str = "maddpg") -> MADDPG:
    return maddpg(SPEC, name=name, hidden=16)


def Q(algo: MADDPG, agent: int, twin: int = 0, target: bool = False) -> torch.nn.Module:
    """Agent's critic (twin 1 exists for MATD3 only)."""
    return (algo.target_critics if target else algo.critics)[twin][agent]


def zero_grads(algo: MADDPG) -> None:
    for m in (algo.actors, algo.critics, algo.target_actors, algo.target_critics):
        m.zero_grad(set_to_none=True)


def grads(module: torch.nn.Module) -> list[torch.Tensor | None]:
    return [p.grad for p in module.parameters()]


def test_actor_loss_puts_no_gradient_into_critics() -> None:
    algo = make()
    batch = to_batch(random_transitions(32, SPEC), algo.device)
    zero_grads(algo)
    loss, _ = actor_loss([1], batch, algo.actors[1], Q(algo, 1), algo.seen, 1.0, 1e-3, None)
    loss.backward()
    assert all(g is None for g in grads(algo.critics))
    assert all(g is not None and g.abs().sum() > 0 for g in grads(algo.actors[1]))
    assert all(g is None for g in grads(algo.actors[0]))  # only agent 1's actor is in this loss


def test_critic_loss_puts_no_gradient_into_actors_or_targets() -> None:
    algo = make()
    batch = to_batch(random_transitions(32, SPEC), algo.device)
    zero_grads(algo)
    nxt = group_actions(algo.target_actor_of, algo.groups, batch.next_obs, 1.0, None)
    y = critic_target([0], batch, [Q(algo, 0, target=True)], nxt, algo.seen, 0.95)
    loss, m = critic_loss([0], batch, Q(algo, 0), y, algo.seen)
    loss.backward()
    for module in (algo.actors, algo.target_actors, algo.target_critics, Q(algo, 1)):
        assert all(g is None for g in grads(module))
    assert all(g is not None for g in grads(Q(algo, 0)))
    assert np.isfinite(m["critic_loss"])


def test_critic_target_is_the_bellman_backup() -> None:
    """y = r + gamma^m (1 - terminated) Q'(x', a') for a transition of m steps: truncation alone
    still bootstraps."""
    algo = make()
    t = random_transitions(64, SPEC)
    batch = to_batch(t, algo.device)
    torch.manual_seed(1)
    nxt = group_actions(algo.target_actor_of, algo.groups, batch.next_obs, 1.0, None)
    y = critic_target([0], batch, [Q(algo, 0, target=True)], nxt, algo.seen, 0.9)
    _, m = critic_loss([0], batch, Q(algo, 0), y, algo.seen)
    with torch.no_grad():
        q_next = Q(algo, 0, target=True)(list(batch.next_obs), nxt)
    y = batch.rew[0] + 0.9**batch.steps * (1 - batch.term[0]) * q_next
    assert m["target"] == pytest.approx(y.mean().item(), rel=1e-5)
    assert bool((t.trunc & ~t.term[0]).any())  # the batch holds truncated, unterminated rows


def test_targets_stay_frozen_until_the_soft_update() -> None:
    algo = make()
    before = copy.deepcopy(algo.target_critics.state_dict())
    online_before = copy.deepcopy(algo.critics.state_dict())
    algo.cfg = MADDPGConfig(hidden=16, tau=0.0)  # tau 0: the soft update changes nothing
    update(algo, random_transitions(64, SPEC))
    after = algo.target_critics.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert any(not torch.equal(online_before[k], algo.critics.state_dict()[k]) for k in before)


def test_soft_update_moves_tau_of_the_way() -> None:
    a, b = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    wa, wb = a.weight.detach().clone(), b.weight.detach().clone()
    soft_update(a, b, 0.25)
    assert torch.allclose(a.weight, 0.75 * wa + 0.25 * wb)


def test_update_changes_every_network_and_reports_finite_metrics() -> None:
    algo = make()
    nets = {n: copy.deepcopy(getattr(algo, n).state_dict()) for n in
            ("actors", "critics", "target_actors", "target_critics")}  # fmt: skip
    metrics = update(algo, random_transitions(128, SPEC))
    for name, before in nets.items():
        now = getattr(algo, name).state_dict()
        assert any(not torch.equal(before[k], now[k]) for k in before), name
    assert all(np.isfinite(v) for v in metrics.values())
    assert {"speaker/critic_loss", "listener/actor_loss"} <= set(metrics)


def test_ddpg_critics_see_only_their_own_agent() -> None:
    algo = make("ddpg")
    assert algo.seen == {0: [0], 1: [1]}
    assert Q(algo, 0).net[0].in_features == 3 + 3  # speaker obs + speaker action
    assert Q(make(), 0).net[0].in_features == 3 + 3 + 11 + 5


def test_gumbel_softmax_is_a_soft_sample_with_gradients() -> None:
    leaf = torch.tensor([2.0, 0.0, -1.0], requires_grad=True)
    logits = leaf.repeat(20000, 1)
    g = torch.Generator().manual_seed(0)
    y = gumbel_softmax(logits, 1.0, g)
    assert torch.allclose(y.sum(dim=1), torch.ones(20000))
    assert (y >= 0).all() and (y < 1).all()  # soft: not one-hot
    # argmax of a Gumbel-perturbed softmax is distributed as softmax(logits)
    freq = torch.bincount(y.argmax(dim=1), minlength=3).float() / 20000
    assert torch.allclose(freq, torch.softmax(logits[0], 0), atol=0.015)
    y[:, 0].sum().backward()
    assert leaf.grad is not None and leaf.grad.abs().sum() > 0


def test_relaxed_bernoulli_is_a_soft_sample_with_gradients() -> None:
    """The sigmoid head: each component on its own in (0, 1), and P(x > 1/2) = sigmoid(logit)
    exactly, since x > 1/2 iff logit + logistic noise > 0."""
    leaf = torch.tensor([2.0, 0.0, -1.0], requires_grad=True)
    logits = leaf.repeat(20000, 1)
    g = torch.Generator().manual_seed(0)
    y = relaxed_bernoulli(logits, 0.7, g)
    assert (y >= 0).all() and (y <= 1).all() and ((y > 0.01) & (y < 0.99)).float().mean() > 0.5
    assert (y.sum(dim=1) - 1).abs().max() > 0.5  # not confined to the simplex
    assert torch.allclose((y > 0.5).float().mean(0), torch.sigmoid(leaf.detach()), atol=0.015)
    y[:, 0].sum().backward()
    assert leaf.grad is not None and leaf.grad.abs().sum() > 0
    assert torch.equal(relaxed_bernoulli(logits, None), torch.sigmoid(logits))


def test_action_heads_follow_the_action_space() -> None:
    """Box agents get the configured head, discrete ones stay categorical; only the sigmoid
    head reaches a Box corner such as full force along +x and +y at once."""
    spec = env_spec(config.EnvConfig(name="simple_speaker_listener_v4"))
    assert [a.head for a in as_actors(make_actors(spec, 8, "sigmoid"))] == ["sigmoid"] * 2
    discrete = env_spec(config.EnvConfig(name="simple_speaker_listener_v4",
                                         options={"continuous_actions": False}))  # fmt: skip
    assert [a.head for a in as_actors(make_actors(discrete, 8, "sigmoid"))] == ["softmax"] * 2
    corner = torch.tensor([[-9.0, -9.0, 9.0, -9.0, 9.0]])
    sig = Actor(11, 5, 8, "sigmoid").action(corner, None)
    soft = Actor(11, 5, 8, "softmax").action(corner, None)
    assert sig[0, 2] > 0.99 and sig[0, 4] > 0.99
    assert soft[0, 2] + soft[0, 4] <= 1.0 + 1e-6
    with pytest.raises(ValueError, match="unknown action head"):
        Actor(11, 5, 8, "tanh")


def test_low_temperature_sharpens() -> None:
    logits = torch.zeros(1000, 4)
    g = torch.Generator().manual_seed(0)
    hot = gumbel_softmax(logits, 5.0, g).max(dim=1).values.mean()
    cold = gumbel_softmax(logits, 0.1, g).max(dim=1).values.mean()
    assert cold > 0.9 > 0.5 > hot


def test_state_dict_round_trip_restores_the_learner() -> None:
    """Through bytes, as a checkpoint goes, and loadable with weights_only=True (no pickle code)."""
    a, b = make(), make()
    update(a, random_transitions(64, SPEC))
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b.load_state_dict(torch.load(buf, weights_only=True))
    t = random_transitions(64, SPEC, seed=3)
    assert update(a, t) == update(b, t)


def test_learning_rate_schedule_is_a_function_of_the_update_count() -> None:
    from marl_zenoh.algorithms.maddpg import lr_scale

    cfg = config.AlgoConfig(lr_final_fraction=0.1, lr_decay_updates=100)
    assert [lr_scale(cfg, u) for u in (0, 50, 100, 1000)] == pytest.approx([1.0, 0.55, 0.1, 0.1])
    assert lr_scale(config.AlgoConfig(), 10**6) == 1.0
    algo = maddpg(SPEC, hidden=8, actor_lr=1e-2, lr_final_fraction=0.5, lr_decay_updates=2)
    for _ in range(3):
        update(algo, random_transitions(16, SPEC))
    assert algo.actor_opts[0].param_groups[0]["lr"] == pytest.approx(0.5e-2)


def test_deterministic_losses_without_gumbel() -> None:
    """gumbel_in_loss = false: the actor loss sees the deterministic action (here the sigmoid
    head's sigmoid(logits)), so it needs no noise."""
    algo = maddpg(SPEC, hidden=16, gumbel_in_loss=False)
    batch = to_batch(random_transitions(32, SPEC), algo.device)
    losses = [
        actor_loss([0], batch, algo.actors[0], Q(algo, 0), algo.seen,
                   algo.loss_temperature, 1e-3, algo.generator)[0].item()
        for _ in range(2)
    ]  # fmt: skip
    assert losses[0] == losses[1]
    t = algo.loss_temperature
    nxt = group_actions(algo.target_actor_of, algo.groups, batch.next_obs, t, None)
    expected = torch.sigmoid(algo.target_actors[1](batch.next_obs[1]))
    assert torch.allclose(nxt[1], expected)


def test_matd3_twin_critics_clipped_target_and_delayed_actors() -> None:
    algo = make("matd3")
    assert len(algo.critics) == 2 and algo.policy_delay == 2
    batch = to_batch(random_transitions(64, SPEC), algo.device)
    nxt = group_actions(algo.target_actor_of, algo.groups, batch.next_obs, 1.0, None)
    twins = [Q(algo, 1, j, target=True) for j in range(2)]
    y = critic_target([1], batch, twins, nxt, algo.seen, 0.9)
    with torch.no_grad():
        qs = [t(list(batch.next_obs), nxt) for t in twins]
    expected = batch.rew[1] + 0.9**batch.steps * (1 - batch.term[1]) * torch.minimum(*qs)
    assert torch.allclose(y, expected)
    actor_before = copy.deepcopy(algo.actors.state_dict())
    m1 = update(algo, random_transitions(64, SPEC))  # update 0: critics and actors
    actor_mid = copy.deepcopy(algo.actors.state_dict())
    m2 = update(algo, random_transitions(64, SPEC, seed=1))  # update 1: critics only
    assert any(not torch.equal(actor_before[k], actor_mid[k]) for k in actor_mid)
    assert all(torch.equal(actor_mid[k], v) for k, v in algo.actors.state_dict().items())
    assert "speaker/actor_loss" in m1 and "speaker/actor_loss" not in m2
    assert {"speaker/critic_loss", "speaker/critic_loss2"} <= set(m2)


TEAM = EnvSpec(
    "team",
    25,
    (AgentSpec("adversary_0", 6, 5, False), AgentSpec("agent_0", 8, 5, False),
     AgentSpec("agent_1", 8, 5, False), AgentSpec("agent_2", 8, 5, False)),
)  # fmt: skip


def shared(name: str = "maddpg", **kw: object) -> MADDPG:
    return maddpg(TEAM, name=name, hidden=16, share_params=True, **kw)


def test_teams_share_one_actor_and_one_critic() -> None:
    from marl_zenoh.networks import agent_groups

    assert agent_groups(TEAM, False) == [[0], [1], [2], [3]]
    assert agent_groups(TEAM, True) == [[0], [1, 2, 3]]
    assert agent_groups(SPEC, True) == [[0], [1]]  # speaker and listener: different spaces
    algo = shared()
    assert algo.actors[1] is algo.actors[2] is algo.actors[3] is not algo.actors[0]
    assert algo.critics[0][1] is algo.critics[0][3]
    assert algo.target_actors[1] is algo.target_actors[2]
    assert len(algo.actor_opts) == 2 and len(algo.critic_opts[0]) == 2
    # each member's critic sees itself first, then its team mates, then the others
    assert algo.seen == {0: [0, 1, 2, 3], 1: [1, 2, 3, 0], 2: [2, 1, 3, 0], 3: [3, 1, 2, 0]}
    metrics = update(algo, random_transitions(64, TEAM))
    assert {"adversary_0/critic_loss", "agent_0+agent_1+agent_2/actor_loss"} <= set(metrics)
    arrays = algo.policy_arrays()
    assert all(np.array_equal(arrays[1][k], arrays[3][k]) for k in arrays[1])


def test_a_shared_critic_scores_each_member_from_its_own_seat() -> None:
    """Swapping two team mates' data swaps their values, and the stacked loss is the mean of
    the members' own losses: one network, each member's view."""
    algo = shared()
    t = random_transitions(32, TEAM)
    batch = to_batch(t, algo.device)
    swap = [0, 2, 1, 3]
    swapped = batch._replace(obs=tuple(batch.obs[k] for k in swap),
                             act=tuple(batch.act[k] for k in swap))  # fmt: skip
    critic, zero = Q(algo, 1), torch.zeros(32 * 3)
    members = [1, 2, 3]
    with torch.no_grad():
        q = critic_loss(members, batch, critic, zero, algo.seen)[1]
        each = [critic_loss([i], batch, critic, torch.zeros(32), algo.seen)[0] for i in members]
        stacked_loss = critic_loss(members, batch, critic, zero, algo.seen)[0]
        v = [critic(*_seat(batch, algo.seen[i])) for i in (1, 2)]
        w = [critic(*_seat(swapped, algo.seen[i])) for i in (1, 2)]
    assert torch.allclose(v[0], w[1]) and torch.allclose(v[1], w[0])
    assert not torch.allclose(v[0], v[1])
    assert stacked_loss.item() == pytest.approx(torch.stack(each).mean().item(), rel=1e-5)
    assert np.isfinite(q["q"])


def _seat(batch: object, seen: list[int]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    return [batch.obs[k] for k in seen], [batch.act[k] for k in seen]  # type: ignore[attr-defined]


def test_shared_networks_survive_a_checkpoint() -> None:
    a, b = shared("matd3"), shared("matd3")
    update(a, random_transitions(64, TEAM))
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert b.actors[1] is b.actors[2]
    t = random_transitions(64, TEAM, seed=3)
    assert update(a, t) == update(b, t)


def test_current_others_replace_the_batch_actions_in_the_actor_loss() -> None:
    """others_actions = current: the actor loss no longer depends on what the others did in
    the batch, only on their current actors."""
    algo = maddpg(SPEC, hidden=16, gumbel_in_loss=False, others_actions="current")
    batch = to_batch(random_transitions(32, SPEC), algo.device)
    other = batch._replace(act=(torch.rand_like(batch.act[0]), batch.act[1]))
    losses = []
    for b in (batch, other):
        current = group_actions(algo.actor_of, algo.groups, b.obs, None, None)
        losses.append(actor_loss([1], b, algo.actors[1], Q(algo, 1), algo.seen, None, 1e-3, None,
                                 current)[0].item())  # fmt: skip
    replay = actor_loss([1], other, algo.actors[1], Q(algo, 1), algo.seen, None, 1e-3, None)
    assert losses[0] == losses[1] != replay[0].item()
    assert np.isfinite(update(algo, random_transitions(64, SPEC))["listener/actor_loss"])


def test_running_moments_match_the_whole_data() -> None:
    from marl_zenoh.networks import RunningMoments

    x = np.random.default_rng(0).normal(3.0, 2.0, size=(1000, 4))
    x[:, 3] = 7.0  # a constant input: std at the floor, so it maps to 0
    m = RunningMoments(4)
    for part in np.array_split(x, 7):
        m.update(part)
    assert np.allclose(m.mean, x.mean(axis=0)) and np.allclose(m.std[:3], x.std(axis=0)[:3])
    assert m.std[3] == pytest.approx(1e-2)


def test_obs_norm_standardises_actor_and_critic_inputs_and_travels_with_the_weights() -> None:
    cfg = {"hidden": 16, "obs_norm": True, "layer_norm": True, "gumbel_in_loss": False}
    algo = maddpg(SPEC, **cfg)
    t = random_transitions(64, SPEC)
    for i in range(2):
        t.obs[i][:] = t.obs[i] * 5.0 + 2.0
    update(algo, t)
    mean = [t.obs[i].mean(axis=0) for i in range(2)]
    assert np.allclose(algo.actor_of[1].in_mean.numpy(), mean[1], atol=1e-5)
    assert np.allclose(algo.target_actor_of[1].in_std.numpy(), t.obs[1].std(axis=0), atol=1e-4)
    critic_mean = Q(algo, 0, target=True).in_mean.numpy()  # type: ignore[union-attr]
    assert np.allclose(critic_mean, np.concatenate([*mean, np.zeros(3 + 5)]), atol=1e-5)
    assert any(isinstance(m, torch.nn.LayerNorm) for m in algo.actors.modules())
    policy = DeterministicActors(SPEC, algo.team, 0)  # a worker: statistics come with weights
    policy.load(algo.policy_arrays())
    obs = [t.obs[i][:5] for i in range(2)]
    with torch.no_grad():
        want = torch.sigmoid(algo.actors[1](torch.from_numpy(obs[1]))).numpy()
    assert np.allclose(policy.act(obs, explore=False)[1], want, atol=1e-6)
    other, buf = maddpg(SPEC, seed=5, **cfg), io.BytesIO()
    torch.save(algo.state_dict(), buf)  # as a checkpoint goes (in memory, Adam shares state)
    buf.seek(0)
    other.load_state_dict(torch.load(buf, weights_only=True))
    assert other.obs_stats[0].count == 64
    t2 = random_transitions(64, SPEC, seed=4)
    assert update(other, t2) == update(algo, t2)


def test_joint_others_carry_the_gradient_to_every_actor() -> None:
    """others_actions = joint: the listener's loss moves the speaker's actor too (a centralised
    policy gradient); with current others it does not."""
    for mode, speaker_moved in (("current", False), ("joint", True)):
        algo = maddpg(SPEC, hidden=16, others_actions=mode)
        batch = to_batch(random_transitions(32, SPEC), algo.device)
        zero_grads(algo)
        others = group_actions(algo.actor_of, algo.groups, batch.obs, 1.0, None, mode == "joint")
        loss, _ = actor_loss([1], batch, algo.actors[1], Q(algo, 1), algo.seen, 1.0, 1e-3, None,
                             others)  # fmt: skip
        loss.backward()
        assert all(g is not None for g in grads(algo.actors[1]))
        assert all((g is not None) == speaker_moved for g in grads(algo.actors[0]))
        assert all(g is None for g in grads(algo.critics))
        assert np.isfinite(update(algo, random_transitions(64, SPEC))["listener/actor_loss"])


def test_straight_through_is_one_hot_forward_and_soft_backward() -> None:
    from marl_zenoh.networks import straight_through

    leaf = torch.tensor([[2.0, 0.0, -1.0, 0.5, 0.1]], requires_grad=True)
    soft = torch.cat([torch.softmax(leaf[:, :3], -1), torch.softmax(leaf[:, 3:], -1)], -1)
    hard = straight_through(soft, (3, 2))
    assert hard.tolist() == [[1.0, 0.0, 0.0, 1.0, 0.0]]
    weights = torch.arange(5.0)
    (g_hard,) = torch.autograd.grad((hard * weights).sum(), leaf, retain_graph=True)
    (g_soft,) = torch.autograd.grad((soft * weights).sum(), leaf)
    assert torch.allclose(g_hard, g_soft) and g_hard.abs().sum() > 0
    spec = env_spec(config.EnvConfig(name="simple_v3", options={"continuous_actions": False}))
    algo = maddpg(spec, hidden=8, discrete_relaxation="straight_through")
    actions = algo.current_actions(to_batch(random_transitions(16, spec), algo.device))[0]
    assert torch.allclose(actions, actions.round(), atol=1e-6)  # one-hot, up to rounding
    assert torch.allclose(actions.sum(-1), torch.ones(16))


def test_acting_in_numpy_follows_the_torch_actor() -> None:
    """Workers act through ArrayForward and actor_action_np: the same logits as the torch
    actor (also after new weights load in place), the same deterministic actions, and relaxed
    samples from the same distributions (the argmax of a Gumbel-softmax sample is a sample of
    softmax(logits); a binary Concrete sample lies above 1/2 with probability
    sigmoid(logit))."""
    from marl_zenoh.networks import ArrayForward, actor_action_np

    rng = np.random.default_rng(0)
    x = rng.standard_normal((6, 7)).astype(np.float32)
    for head, segments in (("sigmoid", ()), ("softmax", ()), ("softmax", (2, 3))):
        actor = Actor(7, 5, 16, head, segments=segments, layer_norm=True, obs_norm=True)
        actor.set_stats(torch.full((7,), 0.5), torch.full((7,), 2.0))
        fast = ArrayForward(actor)
        for _ in range(2):
            with torch.no_grad():
                logits = actor(torch.from_numpy(x))
                want = actor.action(logits, None).numpy()
            assert np.allclose(fast(x), logits.numpy(), atol=1e-5)
            assert np.allclose(actor_action_np(actor, fast(x), None, rng), want, atol=1e-5)
            other = Actor(7, 5, 16, head, segments=segments, layer_norm=True, obs_norm=True)
            actor.load_state_dict(other.state_dict())  # new weights, in place

    logits = np.tile(np.array([[1.0, 0.0, -1.0, 2.0, 0.5]], np.float32), (40_000, 1))
    actor = Actor(1, 5, 4, "softmax", segments=(3, 2))
    sample = actor_action_np(actor, logits, 0.7, rng)
    assert np.allclose(sample[:, :3].sum(-1), 1.0, atol=1e-5)
    for part, probs in ((sample[:, :3], [0.665, 0.245, 0.090]), (sample[:, 3:], [0.818, 0.182])):
        freq = np.bincount(part.argmax(-1), minlength=len(probs)) / len(part)
        assert np.allclose(freq, probs, atol=0.01)
    bern = actor_action_np(Actor(1, 5, 4, "sigmoid"), logits, 0.7, rng)
    assert ((bern >= 0) & (bern <= 1)).all() and bern.dtype == np.float32
    assert np.allclose((bern > 0.5).mean(0), 1 / (1 + np.exp(-logits[0])), atol=0.01)


SPREAD = EnvSpec("spread", 25, tuple(AgentSpec(f"agent_{i}", 18, 5, False) for i in range(3)))


@pytest.mark.parametrize(
    ("spec", "algo"),
    [
        (SPEC, {}),
        (SPEC, {"name": "matd3"}),
        (SPEC, {"layer_norm": True, "obs_norm": True, "n_step": 3}),
        (SPEC, {"infer_policies": True}),
        (SPEC, {"ensemble": 2}),
        (SPREAD, {"name": "ddpg"}),
        (SPREAD, {"others_actions": "joint"}),
        (SPREAD, {"others_actions": "current"}),
    ],
)
def test_stacked_critics_train_as_the_loop_does(spec: EnvSpec, algo: dict[str, object]) -> None:
    """algo.batch_critics runs a team's critics as one stack: the same networks, losses and
    metrics as one critic at a time, to float rounding."""
    loop = maddpg(spec, hidden=16, batch_critics=False, **algo)
    fast = maddpg(spec, hidden=16, **algo)
    assert loop.stack is None and fast.stack is not None
    for seed in range(3):
        t = random_transitions(64, spec, seed, ensemble=fast.ensemble)
        m_loop, m_fast = update(loop, t), update(fast, t)
        assert m_loop.keys() == m_fast.keys()
        assert all(m_fast[k] == pytest.approx(v, rel=1e-4, abs=1e-5) for k, v in m_loop.items())
    for a, b in ((loop.critics, fast.critics), (loop.target_critics, fast.target_critics),
                 (loop.actors, fast.actors)):  # fmt: skip
        for (name, p), q in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
            assert torch.allclose(p, q, atol=1e-5), name


def test_stacked_critics_stay_the_critics_through_a_checkpoint() -> None:
    """Each critic's parameters are views of the stack: a checkpoint of either path loads into
    the other, and the stack computes what each critic computes after it."""
    loop, fast = maddpg(SPEC, hidden=16, batch_critics=False), maddpg(SPEC, hidden=16)
    update(loop, random_transitions(64, SPEC))
    for source, dest in ((loop, fast), (fast, loop)):
        buf = io.BytesIO()
        torch.save(source.state_dict(), buf)
        buf.seek(0)
        dest.load_state_dict(torch.load(buf, weights_only=True))
    assert fast.stack is not None
    batch = to_batch(random_transitions(8, SPEC, seed=5), fast.device)
    x = torch.cat([*batch.obs, *batch.act], dim=-1)
    with torch.no_grad():
        stacked_q = fast.stack(torch.stack([x, x]))
        for n, i in enumerate((0, 1)):
            assert torch.allclose(stacked_q[n], Q(loop, i)(list(batch.obs), list(batch.act)))
    t = random_transitions(64, SPEC, seed=3)
    m_loop, m_fast = update(loop, t), update(fast, t)
    assert all(m_fast[k] == pytest.approx(v, rel=1e-4, abs=1e-5) for k, v in m_loop.items())


def test_critics_stack_only_where_they_are_alike() -> None:
    """Critics of different input sizes (ddpg on speaker-listener), one shared critic, or
    shared groups of different sizes run one at a time."""
    assert maddpg(SPEC, hidden=16, name="ddpg").stack is None
    assert maddpg(SPREAD, hidden=16, share_params=True).stack is None
    assert maddpg(TEAM, hidden=16, share_params=True).stack is None
    assert maddpg(TEAM, hidden=16).stack is not None
