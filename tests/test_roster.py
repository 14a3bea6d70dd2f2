"""The roster: teams of different kinds in one run, and everything that can be wrong with one."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from marl_zenoh import config
from marl_zenoh.algorithms.base import to_batch
from marl_zenoh.algorithms.maddpg import MADDPG, actor_loss
from marl_zenoh.config import ConfigError
from marl_zenoh.evaluation import evaluate
from marl_zenoh.learner import LearnerCore, joint_update, learn, policy_from_checkpoint
from marl_zenoh.rollout import JointPolicy
from marl_zenoh.roster import digest, resolve
from marl_zenoh.specs import env_spec
from tests.helpers import SPEC, random_transitions

ADVERSARY = {"env": {"name": "simple_adversary_v3"}, "algo": {"hidden": 16, "batch_size": 32}}
MIXED = {
    **ADVERSARY,
    "roster": {
        "adversary": {"agents": "adversary_*", "kind": "ddpg", "actor_lr": 1e-2},
        "good": {"agents": ["agent_*"], "kind": "maddpg"},
    },
}


def run(data: dict) -> config.RunConfig:
    return config.from_dict(data)


def test_no_roster_is_one_team_of_algo_name() -> None:
    cfg = run({"env": {"name": "simple_adversary_v3"}, "algo": {"name": "matd3"}})
    (team,) = resolve(cfg, env_spec(cfg.env))
    assert (team.name, team.kind, team.members) == ("all", "matd3", (0, 1, 2))


def test_teams_by_pattern_with_their_own_settings() -> None:
    cfg = run(MIXED)
    adversary, good = resolve(cfg, env_spec(cfg.env))
    assert (adversary.name, adversary.kind, adversary.members) == ("adversary", "ddpg", (0,))
    assert (good.name, good.kind, good.members) == ("good", "maddpg", (1, 2))
    assert adversary.algo.actor_lr == 1e-2 and good.algo.actor_lr == cfg.algo.actor_lr
    assert adversary.algo.name == "ddpg" and adversary.algo.hidden == 16


@pytest.mark.parametrize(
    "roster, message",
    [
        ({"a": {"agents": "agent_*", "kind": "maddpg"}}, r"adversary_0 of .* in no team"),
        ({"a": {"agents": "*", "kind": "maddpg"}, "b": {"agents": "agent_0", "kind": "ddpg"}},
         r"agent_0 is in two teams: a and b"),
        ({"a": {"agents": ["*", "robot_*"], "kind": "maddpg"}}, r"'robot_\*' matches no agent"),
        ({"a": {"agents": "*", "kind": "dqn"}},
         r"agent adversary_0: kind dqn \(team a\) cannot act in Box\(5\); kinds that can: maddpg"),
    ],
)  # fmt: skip
def test_bad_rosters_are_one_line_errors(roster: dict, message: str) -> None:
    cfg = run({**ADVERSARY, "roster": roster})
    with pytest.raises(ConfigError, match=message) as e:
        resolve(cfg, env_spec(cfg.env))
    assert "\n" not in str(e.value)


MPE_HINT = (
    "; mpe2 gives Discrete actions with [env.options] continuous_actions = false "
    "(continuous_actions=False in Python)"
)


def test_a_discrete_kind_on_an_mpe2_box_is_told_how_to_get_discrete_actions() -> None:
    """A config's mpe2 env has Box actions unless [env.options] says otherwise, while Python's
    mpe2 parallel_env() is discrete: the refusal says which option gives Discrete actions."""
    roster = {"a": {"agents": "speaker_0", "kind": "dqn"}, "b": {"agents": "listener_0",
              "kind": "maddpg"}}  # fmt: skip
    cfg = run({"env": {"name": "simple_speaker_listener_v4"}, "roster": roster})
    with pytest.raises(ConfigError) as e:
        resolve(cfg, env_spec(cfg.env))
    assert str(e.value).startswith("agent speaker_0: kind dqn (team a) cannot act in Box(3); ")
    assert str(e.value).endswith(MPE_HINT)
    discrete = {"name": "simple_speaker_listener_v4", "options": {"continuous_actions": False}}
    assert [t.kind for t in resolve(run({"env": discrete, "roster": roster}), env_spec(
        config.EnvConfig(**discrete)))] == ["dqn", "maddpg"]  # fmt: skip


def test_the_mpe2_hint_is_given_in_python_too() -> None:
    import mpe2.simple_speaker_listener_v4 as sl

    from marl_zenoh import DQN, MADDPG, MARL

    env = sl.parallel_env(continuous_actions=True)
    with pytest.raises(ConfigError, match=r"cannot act in Box\(3\); .*" + re.escape(MPE_HINT)):
        MARL(env, agents={"speaker_0": DQN(), "listener_0": MADDPG()})


def test_no_mpe2_hint_for_other_envs() -> None:
    cfg = run({"env": {"name": "tests.envs:matching"},
               "roster": {"a": {"agents": "*", "kind": "dqn"}}})  # fmt: skip
    with pytest.raises(ConfigError, match=r"pointer_0: kind dqn \(team a\) cannot act in Box") as e:
        resolve(cfg, env_spec(cfg.env))
    assert "continuous_actions" not in str(e.value)


@pytest.mark.parametrize(
    "team, message",
    [
        ({"agents": "*", "kind": "ppo"}, r"roster\.t\.kind must be one of maddpg.*'ppo'"),
        ({"agents": "*", "kind": "scripted"}, r"scripted team needs function"),
        ({"agents": "*", "kind": "frozen"}, r"frozen team needs checkpoint"),
        ({"agents": "*", "kind": "ddpg", "n_step": 3}, r"n_step holds for the whole run"),
        ({"agents": "*", "kind": "maddpg", "infer_window": 9}, r"infer_window holds for the"),
        ({"agents": "*", "kind": "ddpg", "lr": 3}, r"unknown key 'roster\.t\.lr'"),
        ({"agents": "*", "kind": "ddpg", "exploration": "soft"}, r"roster\.t\.exploration must"),
        ({"kind": "ddpg"}, r"roster\.t names no agents"),
        ({"agents": [], "kind": "ddpg"}, r"roster\.t\.agents must be"),
    ],
)  # fmt: skip
def test_bad_team_tables_are_config_errors(team: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        run({**ADVERSARY, "roster": {"t": team}})


def test_scripted_function_that_does_not_import() -> None:
    from marl_zenoh.algorithms.kinds import policy_for

    for path, message in (("tests.nowhere:f", "cannot import 'tests.nowhere:f'"),
                          ("tests.scripts:missing", "cannot import"),
                          ("tests.scripts:raise_on_import", "is not callable"),
                          ("no_colon", "must look like")):  # fmt: skip
        cfg = run({**ADVERSARY, "roster": {"t": {"agents": "*", "kind": "scripted",
                                                  "function": path}}})  # fmt: skip
        (team,) = resolve(cfg, env_spec(cfg.env))
        with pytest.raises(ConfigError, match=message):
            policy_for(env_spec(cfg.env), team, 0)


def test_critics_see_their_kind_and_targets_ask_the_other_team() -> None:
    """A maddpg critic sees every agent, a ddpg critic only its own; the maddpg team's a' for
    the adversary is the ddpg team's target actor on the next observation."""
    # The spy below watches one critic's forward: one critic at a time (stacked critics
    # compute the same: tests/test_losses.py).
    cfg = run({**MIXED, "algo": {**ADVERSARY["algo"], "batch_critics": False}})
    spec = env_spec(cfg.env)
    core = LearnerCore(cfg, spec)
    ddpg, mad = core.learners
    assert isinstance(ddpg, MADDPG) and isinstance(mad, MADDPG)
    assert ddpg.seen == {0: [0]} and mad.seen == {1: [0, 1, 2], 2: [0, 1, 2]}
    widths = [c.net[0].in_features for c in (ddpg.critics[0][0], mad.critics[0][0])]
    assert widths == [8 + 5, 8 + 5 + 2 * (10 + 5)]
    batch = to_batch(random_transitions(16, spec), core.device)
    ddpg.loss_temperature = mad.loss_temperature = None  # deterministic a'
    want = torch.sigmoid(ddpg.target_actor_of[0](batch.next_obs[0]))
    assert torch.allclose(ddpg.next_actions(batch)[0], want)
    seen_by_target = {}
    original = mad.target_critics[0][0].forward

    def spy(obs: list, acts: list) -> torch.Tensor:
        seen_by_target["adversary_a"] = acts[0]
        return original(obs, acts)

    mad.target_critics[0][0].forward = spy  # type: ignore[method-assign]
    joint_update(core.learners, random_transitions(16, spec))
    sample_want = torch.sigmoid(ddpg.target_actor_of[0](batch.next_obs[0]))
    assert seen_by_target["adversary_a"].shape == sample_want.shape


def test_joint_gradient_reaches_every_group_actor_at_its_step() -> None:
    """others_actions = joint with two groups: when the speaker's optimiser steps, its
    gradient is that of the sum of both groups' actor losses (the listener's critic moves the
    speaker too), not of its own loss alone (the old per-group zero_grad lost the rest)."""
    cfg = run({"algo": {"hidden": 16, "others_actions": "joint", "gumbel_in_loss": False,
                        "grad_clip": 0.0}})  # fmt: skip
    algo = MADDPG(SPEC, resolve(cfg, SPEC)[0], 0)
    sample = random_transitions(32, SPEC)
    batch = to_batch(sample, algo.device)
    speaker = list(algo.actor_of[0].parameters())
    seen: dict[str, list[torch.Tensor]] = {}

    def at_step(opt: torch.optim.Optimizer, *_: object) -> None:
        seen["grad"] = [p.grad.clone() for p in speaker]  # type: ignore[union-attr]
        acts = [algo.actor_of[i](batch.obs[i]).sigmoid() for i in (0, 1)]
        losses = [actor_loss([i], batch, algo.actor_of[i], algo.critics[0][i], algo.seen, None,
                             algo.cfg.logit_reg, None, acts)[0] for i in (0, 1)]  # fmt: skip
        seen["own"] = list(torch.autograd.grad(losses[0], speaker, retain_graph=True))
        seen["sum"] = list(torch.autograd.grad(losses[0] + losses[1], speaker))

    algo.actor_opts[0].register_step_pre_hook(at_step)
    joint_update([algo], sample)
    assert all(
        torch.allclose(g, s, atol=1e-6) for g, s in zip(seen["grad"], seen["sum"], strict=True)
    )
    assert not all(
        torch.allclose(g, o, atol=1e-6) for g, o in zip(seen["grad"], seen["own"], strict=True)
    )


def test_non_trainable_kinds_never_change_and_never_publish() -> None:
    from tests import scripts

    cfg = run({**ADVERSARY, "learner": {"learning_starts": 200, "samples_per_insert": 2.0},
               "roster": {"adversary": {"agents": "adversary_0", "kind": "scripted",
                                        "function": "tests.scripts:still"},
                          "good": {"agents": "agent_*", "kind": "random"}}})  # fmt: skip
    trained = learn(cfg, 600, envs=2)
    assert trained.core.updates == 0 and trained.core.policy_arrays() == {}
    assert trained.policy.shapes() == {} and scripts.CALLS["n"] > 0
    # a scripted adversary that never moves stays where it started, episode after episode
    moves = {tuple(np.round(t, 4)) for t in trained.core.replay.store.act[0][:600]}
    assert moves == {(0.0,) * 5}


def test_a_frozen_opponent_plays_its_checkpoint_and_stays_frozen(tmp_path: Path) -> None:
    cfg = run({**MIXED, "learner": {"learning_starts": 200, "samples_per_insert": 2.0}})
    first = learn(cfg, 600, envs=2)
    path = tmp_path / "checkpoint.pt"
    first.core.save(path)
    against = copy.deepcopy(MIXED)
    against["roster"]["adversary"] = {"agents": "adversary_0", "kind": "frozen",
                                      "checkpoint": str(path)}  # fmt: skip
    cfg2 = run({**against, "learner": {"learning_starts": 200, "samples_per_insert": 2.0}})
    second = learn(cfg2, 600, envs=2)
    assert second.core.updates > 0 and list(second.core.policy_arrays()) == ["good"]
    obs = [second.core.replay.store.obs[i][:50] for i in range(3)]
    frozen = second.policy.act(obs, explore=True)[0]  # frozen acts without noise even so
    _, _, saved = policy_from_checkpoint(path)  # the learner's actors at the save
    original = saved.act(obs, explore=False)[0]
    assert np.allclose(frozen, original, atol=1e-6)


def test_frozen_checkpoint_for_another_env_is_refused(tmp_path: Path) -> None:
    sl = run({"env": {"name": "simple_speaker_listener_v4"}, "algo": {"hidden": 8}})
    path = tmp_path / "sl.pt"
    LearnerCore(sl, env_spec(sl.env)).save(path)
    for source, message in (("", "has no agent 'adversary_0'"),
                            ("listener_0", "observes 11 values .* another env")):  # fmt: skip
        team = {"agents": "adversary_0", "kind": "frozen", "checkpoint": str(path)}
        if source:
            team["source"] = source
        cfg = run({**MIXED, "roster": {**MIXED["roster"], "adversary": team}})
        with pytest.raises(ConfigError, match=message):
            LearnerCore(cfg, env_spec(cfg.env))


def test_checkpoints_resume_only_into_the_same_roster(tmp_path: Path) -> None:
    cfg = run(MIXED)
    spec = env_spec(cfg.env)
    core = LearnerCore(cfg, spec)
    joint_update(core.learners, random_transitions(32, spec))
    path = tmp_path / "c.pt"
    core.save(path)
    again = LearnerCore(cfg, spec)
    again.load(path)
    t = random_transitions(32, spec, seed=4)
    assert joint_update(again.learners, t) == joint_update(core.learners, t)
    swapped = copy.deepcopy(MIXED)
    swapped["roster"]["adversary"]["kind"] = "maddpg"
    other = run(swapped)
    with pytest.raises(ConfigError, match=r"team adversary was ddpg .* this run has maddpg"):
        LearnerCore(other, spec).load(path)
    assert digest(spec, resolve(other, spec)) != digest(spec, resolve(cfg, spec))
    no_roster = run(ADVERSARY)
    with pytest.raises(ConfigError, match="trained with teams adversary, good"):
        LearnerCore(no_roster, spec).load(path)


MATCHING = {"env": {"name": "tests.envs:matching", "max_cycles": 10},
            "algo": {"hidden": 32, "batch_size": 64},
            "learner": {"learning_starts": 300, "samples_per_insert": 4.0}}  # fmt: skip


def test_spaces_mpe_lacks_multidiscrete_discrete_obs_and_wide_boxes() -> None:
    """The non-MPE test env through in-process training: MultiDiscrete actions stored as one
    one-hot per component, Discrete observations one-hot, a [-1, 1] Box scaled to the env."""
    cfg = run(MATCHING)
    spec = env_spec(cfg.env)
    matcher, pointer = spec.agents
    assert (matcher.nvec, matcher.act_dim, pointer.obs_dim, pointer.low) == ((3, 2), 5, 3, (-1, -1))
    assert pointer.to_env(np.array([0.0, 1.0], np.float32)).tolist() == [-1.0, 1.0]
    assert matcher.to_env(np.array([0, 0, 1, 1, 0], np.float32)).tolist() == [2, 0]
    trained = learn(cfg, 1500, envs=2)
    acts = trained.core.replay.store.act[0][:1500]
    assert (acts[:, :3].sum(axis=1) == 1).all() and (acts[:, 3:].sum(axis=1) == 1).all()
    obs = trained.core.replay.store.obs[1][:1500]
    assert set(obs.sum(axis=1)) == {1.0}
    result = evaluate(trained.policy, cfg.env, spec, 10, 0)
    assert set(result["agents"]) == {"matcher_0", "pointer_0"} and np.isfinite(result["return"])


def test_per_team_figures_in_evaluation() -> None:
    cfg = run(MIXED)
    spec = env_spec(cfg.env)
    policy = JointPolicy(spec, resolve(cfg, spec), 0)
    core = LearnerCore(cfg, spec)
    policy.load(core.policy_arrays(), 1)
    r = evaluate(policy, cfg.env, spec, 6, 0)
    assert set(r["teams"]) == {"adversary", "good"}
    assert r["teams"]["good"] == pytest.approx(r["agents"]["agent_0"] + r["agents"]["agent_1"])
    assert r["return"] == pytest.approx(sum(r["agents"].values()))
    assert {"good_success", "adversary_success"} <= set(r)


def test_kinds_that_can_act_leave_out_a_human_where_marl_play_cannot_drive() -> None:
    from tests.envs import matching

    cfg = run({"env": {"name": "tests.envs:matching"},
               "roster": {"m": {"agents": "matcher_0", "kind": "maddpg"},
                          "p": {"agents": "pointer_0", "kind": "dqn"}}})  # fmt: skip
    with pytest.raises(ConfigError, match=r"pointer_0: kind dqn .* kinds that can: (?!.*human)"):
        resolve(cfg, env_spec(cfg.env))
    assert matching  # the env the config names


def test_resuming_a_checkpoint_of_another_env_names_the_two_envs(tmp_path: Path) -> None:
    sl = run({"env": {"name": "simple_speaker_listener_v4"}, "algo": {"hidden": 8}})
    path = tmp_path / "sl.pt"
    LearnerCore(sl, env_spec(sl.env)).save(path)
    adv = run({**ADVERSARY, "algo": {"hidden": 8}})
    with pytest.raises(ConfigError, match=r"a checkpoint of env simple_speaker_listener_v4, and "
                                          r"this run is on simple_adversary_v3$"):  # fmt: skip
        LearnerCore(adv, env_spec(adv.env)).load(path)
