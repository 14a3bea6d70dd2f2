"""Inferred policies of other agents (algo.infer_policies, Lowe et al. 2017 section 4.2): the
likelihoods, learning a fixed opponent, a' in the critic target only, a human's a', resuming,
and the config errors."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from marl_zenoh import config
from marl_zenoh.algorithms.base import to_batch
from marl_zenoh.algorithms.maddpg import MADDPG, InferredPolicy
from marl_zenoh.config import ConfigError
from marl_zenoh.learner import LearnerCore, joint_update
from marl_zenoh.replay import Transitions, select
from marl_zenoh.rollout import JointPolicy
from marl_zenoh.roster import resolve
from marl_zenoh.specs import AgentSpec, EnvSpec, env_spec
from tests import scripts
from tests.helpers import random_transitions

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def scripted_match(discrete: bool, infer: bool = True, **algo: Any) -> dict[str, Any]:
    function = "tests.scripts:toward_first" if discrete else "tests.scripts:chase_first"
    return {
        "env": {"name": "simple_adversary_v3", "options": {"continuous_actions": not discrete}},
        "algo": {"hidden": 32, "batch_size": 64, **algo},
        "learner": {"prefetch": False, "learning_starts": 1, "threads": 1},
        "roster": {
            "adversary": {"agents": "adversary_0", "kind": "scripted", "function": function},
            "good": {"agents": "agent_*", "kind": "maddpg", "infer_policies": infer},
        },
    }


def played(core: LearnerCore, n: int, seed: int = 0) -> Transitions:
    """n transitions on random observations where the scripted adversary acted (its policy
    asked on each row) and the good agents did anything."""
    t = random_transitions(n, core.spec, seed)
    fixed = core.learners[0]
    obs = torch.as_tensor(t.obs[0])
    batch = to_batch(t, core.device)._replace(next_obs=(obs, *to_batch(t, core.device).obs[1:]))
    t.act[0][:] = fixed.next_actions(batch)[0].numpy()
    return t


@pytest.mark.learning
@pytest.mark.parametrize("discrete", [False, True])
def test_the_approximation_learns_a_fixed_opponent(discrete: bool) -> None:
    """Trained on a scripted adversary's actions, each good agent's mu_hat of it gains
    log-likelihood, and nears the script where the learner knows it (the scripted a'): the
    true KL for Discrete moves, the squared action distance for Box ones."""
    cfg = config.from_dict(scripted_match(discrete))
    core = LearnerCore(cfg, env_spec(cfg.env), device="cpu")
    data = played(core, 4096)
    rng = np.random.default_rng(0)
    log_lik, distance = [], []
    near = "kl" if discrete else "action_mse"
    for _ in range(300):
        idx = rng.integers(0, len(data), 64)
        m = joint_update(core.learners, select(data, idx))
        log_lik.append(m["agent_0/infer_adversary_0/log_lik"])
        distance.append(m[f"agent_1/infer_adversary_0/{near}"])
    first, last = np.mean(log_lik[:10]), np.mean(log_lik[-20:])
    assert last > first + (0.8 if discrete else 2.0), (first, last)
    assert np.mean(distance[-20:]) < 0.5 * np.mean(distance[:10]), distance[::50]
    # the mate's approximation is there too, and has a metric from the mate's target actor
    assert "agent_0/infer_agent_1/log_lik" in m and f"agent_0/infer_agent_1/{near}" in m


@pytest.mark.learning
def test_the_approximation_follows_the_latest_transitions() -> None:
    """The approximations learn from the last algo.infer_window transitions (the paper's
    latest samples): after the scripted adversary's long past of standing still, they follow
    what it does now. From the whole replay (window 0) they learn the mixture, mostly the past."""
    kl = {}
    for window in (512, 0):
        cfg = config.from_dict(scripted_match(True, infer_window=window))
        core = LearnerCore(cfg, env_spec(cfg.env), device="cpu")
        past = played(core, 4096, seed=1)
        past.act[0][:] = np.eye(5, dtype=np.float32)[0]  # no-op, every step
        core.add(past)
        core.add(played(core, 512, seed=2))  # the script: toward the first good agent
        runs = [core.update()["agent_0/infer_adversary_0/kl"] for _ in range(250)]
        kl[window] = float(np.mean(runs[-20:]))
    assert kl[512] < 0.5 * kl[0], kl


def test_likelihoods_are_the_categorical_and_the_gaussian() -> None:
    torch.manual_seed(0)
    multi = InferredPolicy(AgentSpec("m", 4, 5, True, nvec=(3, 2)), 8)
    out = torch.randn(6, 5)
    act = torch.cat([torch.eye(3)[torch.tensor([0, 1, 2, 0, 1, 2])],
                     torch.eye(2)[torch.tensor([1, 0, 1, 0, 1, 0])]], dim=1)  # fmt: skip
    lp3, lp2 = torch.log_softmax(out[:, :3], -1), torch.log_softmax(out[:, 3:], -1)
    want = (act[:, :3] * lp3).sum(-1) + (act[:, 3:] * lp2).sum(-1)
    assert torch.allclose(multi.log_prob(out, act), want)
    probs = torch.cat([lp3.exp(), lp2.exp()], dim=1)
    assert torch.allclose(multi.kl(out, probs), torch.zeros(6), atol=1e-6)
    assert torch.allclose(multi.kl(out, act), -want, atol=1e-6)  # a deterministic policy
    assert torch.allclose(multi.entropy(out), -(probs * probs.log()).sum(-1))
    box = InferredPolicy(AgentSpec("b", 4, 3, False), 8)
    out = torch.randn(6, 6)
    act = torch.rand(6, 3)
    act[0] = torch.tensor([0.0, 1.0, 1.0])  # the box's edges have a finite density
    mean, log_std = torch.sigmoid(out[:, :3]), out[:, 3:].clamp(-5.0, 0.0)
    normal = torch.distributions.Normal(mean, log_std.exp())
    assert torch.allclose(box.log_prob(out, act), normal.log_prob(act).sum(-1), atol=1e-5)
    assert torch.allclose(box.entropy(out), normal.entropy().sum(-1), atol=1e-5)
    assert torch.equal(box.action(out, 1.0, None), mean)  # a' is the mean


def test_inferred_a_prime_replaces_the_others_in_this_teams_critic_target_only() -> None:
    """A human adversary (no policy to ask: a' is the batch's action) and a mate: with
    inference on, member i's target critic sees mu_hat'_ij(o'_j) for both, its own target
    actor's a' for itself; the mates' a' that the team hands out for other teams stays its
    own target actors'."""
    data = scripted_match(False, gumbel_in_loss=False)
    data["roster"]["adversary"] = {"agents": "adversary_0", "kind": "human"}
    # The spy below watches one critic's forward: one critic at a time (stacked critics
    # compute the same: tests/test_losses.py).
    data["roster"]["good"]["batch_critics"] = False
    for infer in (True, False):
        data["roster"]["good"]["infer_policies"] = infer
        cfg = config.from_dict(data)
        core = LearnerCore(cfg, env_spec(cfg.env), device="cpu")
        human, good = core.learners
        assert isinstance(good, MADDPG)
        t = random_transitions(16, core.spec)
        batch = to_batch(t, core.device)
        seen: dict[str, list[torch.Tensor]] = {}
        original = good.target_critics[0][1].forward  # agent_1's target critic

        def spy(obs: list, acts: list, seen: dict = seen, original: Any = original) -> Any:
            seen["a"] = acts
            return original(obs, acts)

        good.target_critics[0][1].forward = spy  # type: ignore[method-assign]
        nets = copy.deepcopy(good.target_infer_of)  # as they are before the update
        own = torch.sigmoid(good.target_actor_of[2](batch.next_obs[2]))
        handed_out = good.next_actions(batch)
        joint_update(core.learners, t)
        a = seen["a"]  # agent_1's critic sees adversary_0, agent_0, agent_1 (spec order)
        assert torch.allclose(a[2], own, atol=1e-6)
        assert torch.allclose(handed_out[1], own, atol=1e-6)
        if infer:
            for j in (0, 1):
                net = nets[(2, j)]
                assert torch.allclose(a[j], net.gaussian(net(batch.next_obs[j]))[0], atol=1e-6)
            assert not torch.allclose(a[0], batch.act[0])
        else:
            assert torch.equal(a[0], batch.act[0])  # the human's, as before inference
            assert torch.allclose(a[1], handed_out[0], atol=1e-6)
        assert human.next_actions(batch)[0] is batch.act[0]


def test_approximations_resume_and_may_be_turned_on_for_a_resumed_run(tmp_path: Path) -> None:
    on = config.from_dict(scripted_match(True))
    spec = env_spec(on.env)
    core = LearnerCore(on, spec, device="cpu")
    joint_update(core.learners, played(core, 128))
    path = tmp_path / "on.pt"
    core.save(path)
    again = LearnerCore(on, spec, device="cpu")
    again.load(path)
    before, after = core.learners[1], again.learners[1]
    assert isinstance(before, MADDPG) and isinstance(after, MADDPG)
    assert list(before.infer_of) == list(after.infer_of) == [(1, 0), (1, 2), (2, 0), (2, 1)]
    for pair, net in before.infer_of.items():
        for x, y in zip(net.state_dict().values(), after.infer_of[pair].state_dict().values(),
                        strict=True):  # fmt: skip
            assert torch.equal(x, y), pair
    off = config.from_dict(scripted_match(True, infer=False))
    plain = LearnerCore(off, spec, device="cpu")
    plain.save(tmp_path / "off.pt")
    LearnerCore(on, spec, device="cpu").load(tmp_path / "off.pt")  # fresh approximations
    plain.load(path)  # and dropped again


@pytest.mark.parametrize(
    ("algo", "roster", "message"),
    [
        ({"name": "ddpg", "infer_policies": True}, None,
         "team all (kind ddpg): algo.infer_policies is for maddpg, matd3 (its critic sees only "
         "its own agent)"),
        ({"name": "dqn", "infer_policies": True}, None,
         "team all (kind dqn): algo.infer_policies is for maddpg, matd3"),
        ({"name": "sac", "infer_policies": True}, None, "team all (kind sac): algo.infer_polic"),
        ({"infer_policies": True}, {"r": {"agents": "*", "kind": "ddpg"}},
         "team r (kind ddpg): algo.infer_policies"),
        ({}, {"r": {"agents": "speaker_0", "kind": "scripted", "function": "tests.scripts:still",
                    "infer_policies": True},
              "l": {"agents": "listener_0", "kind": "maddpg"}},
         "team r (kind scripted): algo.infer_policies is for"),
    ],
)  # fmt: skip
def test_inference_on_kinds_without_it_is_one_line(
    algo: dict, roster: dict | None, message: str
) -> None:
    env = {"name": "simple_speaker_listener_v4", "options": {"continuous_actions": False}}
    cfg = config.from_dict({"env": env, "algo": {"hidden": 8, **algo}, "roster": roster or {}})
    spec = env_spec(cfg.env)
    for build in (lambda: JointPolicy(spec, resolve(cfg, spec), 0),
                  lambda: LearnerCore(cfg, spec, device="cpu")):  # fmt: skip
        with pytest.raises(ConfigError) as e:
            build()
        assert message in str(e.value) and "\n" not in str(e.value)


def test_bad_inference_values_are_one_line() -> None:
    for data, message in (
        ({"algo": {"infer_entropy": -1.0}}, "algo.infer_entropy must be >= 0, got -1.0"),
        ({"algo": {"infer_policies": "yes"}}, "algo.infer_policies must be bool, got 'yes'"),
    ):
        with pytest.raises(ConfigError) as e:
            config.from_dict(data)
        assert message in str(e.value) and "\n" not in str(e.value)


def test_scripts_module_stays_importable() -> None:
    assert scripts.chase_first(np.zeros(8, np.float32)).shape == (5,)
    spec = EnvSpec("x", 25, (AgentSpec("a", 8, 5, False),))
    assert spec.n_agents == 1
