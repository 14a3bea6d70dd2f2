"""algo.expert: a hand-written policy's actions in place of the kind's while exploring, with a
decaying probability, for every trainable kind; what the kinds record follows the action taken."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import mpe2.simple_speaker_listener_v4 as sl
import numpy as np
import pytest
import torch

from marl_zenoh import IPPO, MADDPG, MARL, Frozen, config, consent, experts, exploration
from marl_zenoh.algorithms.ppo import StochasticActor
from marl_zenoh.algorithms.tabular import state_index
from marl_zenoh.config import ConfigError
from marl_zenoh.envs import soccer
from marl_zenoh.errors import CodeRefused
from marl_zenoh.rollout import LOCAL, JointPolicy, joint_policy
from marl_zenoh.roster import resolve
from marl_zenoh.specs import AgentSpec, EnvSpec, env_spec
from tests.helpers import teams

BOX = "marl_zenoh.experts:speaker_listener"
DISCRETE = "marl_zenoh.experts:speaker_listener_discrete"
SL = config.EnvConfig()  # speaker-listener, Box actions
SL_DISCRETE = config.EnvConfig(options={"continuous_actions": False})
SOCCER = "marl_zenoh.envs.soccer:parallel_env"
TINY = {
    "algo": {"hidden": 16, "batch_size": 32},
    "learner": {"learning_starts": 100, "samples_per_insert": 2.0, "publish_every": 2},
    "worker": {"envs": 2},
}


def observations(spec: EnvSpec, n: int, seed: int = 0) -> list[np.ndarray]:
    """n real speaker-listener observations per agent, from uniform play."""
    env = sl.parallel_env(continuous_actions=not spec.agents[0].discrete)
    rows: dict[str, list[np.ndarray]] = {a.name: [] for a in spec.agents}
    obs, _ = env.reset(seed=seed)
    while len(rows[spec.agents[0].name]) < n:
        for name, o in obs.items():
            rows[name].append(o)
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
        if not env.agents:
            obs, _ = env.reset()
    return [np.asarray(rows[a.name][:n], np.float32) for a in spec.agents]


def expert_rows(fn: Any, spec: EnvSpec, obs: list[np.ndarray]) -> list[np.ndarray]:
    """The expert's actions in the stored form, per agent and row."""
    pairs = zip(spec.agents, obs, strict=True)
    return [np.stack([a.from_env(fn(o)) for o in rows]) for a, rows in pairs]


def replaced(actions: list[np.ndarray], expert: list[np.ndarray]) -> np.ndarray:
    """Per env, whether every agent's action is the expert's."""
    same = [np.all(a == e, axis=1) for a, e in zip(actions, expert, strict=True)]
    return np.logical_and.reduce(same)


def test_the_schedule_decays_like_epsilons() -> None:
    cfg = config.AlgoConfig(expert=BOX, expert_start=0.8, expert_final=0.2,
                            expert_decay_steps=100)  # fmt: skip
    probs = [exploration.expert_probability(cfg, t) for t in (0, 50, 100, 10**6)]
    assert probs == pytest.approx([0.8, 0.5, 0.2, 0.2])
    cfg = config.AlgoConfig(expert=BOX, expert_start=1.0, expert_final=0.01,
                            expert_decay_steps=100, expert_decay="exponential")  # fmt: skip
    assert exploration.expert_probability(cfg, 50) == pytest.approx(0.1)
    assert exploration.expert_probability(config.AlgoConfig(), 0) == 0.0  # no expert


def test_the_expert_acts_for_the_whole_team_as_often_as_its_schedule_says() -> None:
    spec = env_spec(SL)
    schedule = {"expert_start": 0.3, "expert_final": 0.0, "expert_decay_steps": 1000}
    policy = joint_policy(0, spec, teams(spec, hidden=8, expert=BOX, **schedule), LOCAL)
    obs = observations(spec, 4000)
    want = expert_rows(experts.speaker_listener, spec, obs)
    share = replaced(policy.act(obs, explore=True), want).mean()
    assert share == pytest.approx(0.3, abs=0.03)
    assert policy.exploration()["all"]["expert"] == pytest.approx(0.3)
    assert not replaced(policy.act(obs, explore=False), want).any()  # never in evaluation
    policy.set_progress(500)
    assert replaced(policy.act(obs, explore=True), want).mean() == pytest.approx(0.15, abs=0.03)
    policy.set_progress(1000)
    assert not replaced(policy.act(obs, explore=True), want).any()


def test_stored_forms_for_discrete_and_a_box_with_bounds() -> None:
    spec = env_spec(SL_DISCRETE)
    (team,) = teams(spec, name="dqn", hidden=8, expert=DISCRETE, expert_start=1.0)
    policy = JointPolicy(spec, [team], 0)
    obs = observations(spec, 50)
    taken = policy.act(obs, explore=True)
    for agent, rows, a in zip(spec.agents, obs, taken, strict=True):
        picks = [experts.speaker_listener_discrete(o) for o in rows]
        np.testing.assert_array_equal(a, np.eye(agent.act_dim, dtype=np.float32)[picks])
    # A Box in [-1, 1] stores its position in the box: the expert's 0.5 is 0.75.
    wide = EnvSpec("test", 25, (AgentSpec("a", 2, 2, False, (), (-1.0, -1.0), (1.0, 1.0)),))
    always = config.AlgoConfig(expert=BOX, expert_start=1.0)
    expert = exploration.Expert(lambda o: np.array([0.5, -1.0]), wide.agents, always, 0, "algo")
    (team,) = teams(wide, name="ddpg", hidden=8)
    from marl_zenoh.algorithms.kinds import policy_for

    out = expert.apply(policy_for(wide, team, 0), [np.zeros((3, 2), np.float32)],
                       [np.zeros((3, 2), np.float32)])  # fmt: skip
    np.testing.assert_allclose(out[0], [[0.75, 0.0]] * 3)


@pytest.mark.parametrize("discrete", [False, True])
def test_ppo_records_the_log_probability_of_the_action_taken(discrete: bool) -> None:
    spec = env_spec(SL_DISCRETE if discrete else SL)
    fn = DISCRETE if discrete else BOX
    policy = JointPolicy(spec, teams(spec, name="ippo", hidden=8, expert=fn, expert_start=0.5), 0)
    obs = observations(spec, 400)
    taken = policy.act(obs, explore=True)
    logp = policy.recorded()["logp"]
    want = expert_rows(experts.speaker_listener_discrete if discrete else experts.speaker_listener,
                       spec, obs)  # fmt: skip
    assert 0.4 < replaced(taken, want).mean() < 0.6
    actors = policy.policies[0].actors  # type: ignore[attr-defined]
    for actor, o, a, lp in zip(actors, obs, taken, logp, strict=True):
        assert isinstance(actor, StochasticActor)
        with torch.no_grad():
            expected = actor.log_prob(actor(torch.from_numpy(o)), torch.from_numpy(a)).numpy()
        np.testing.assert_allclose(lp, expected, rtol=1e-5, atol=1e-5)


def test_a_table_kind_counts_the_expert_actions_it_takes_under_ucb1() -> None:
    roster = {
        "team1": {"agents": "team1_*", "kind": "qlearning", "exploration": "ucb1",
                  "expert": "marl_zenoh.envs.soccer:hand_built_team1", "expert_start": 0.5},
        "team2": {"agents": "team2_*", "kind": "random"},
    }  # fmt: skip
    cfg = config.from_dict({"env": {"name": SOCCER}, "roster": roster})
    spec = env_spec(cfg.env)
    policy = JointPolicy(spec, resolve(cfg, spec), 0)
    env = soccer.parallel_env()
    obs_rows = []
    obs, _ = env.reset(seed=0)
    for _ in range(200):
        obs_rows.append(obs)
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
        if not env.agents:
            obs, _ = env.reset()
    from marl_zenoh.specs import flatten_obs

    stacked = [np.stack([flatten_obs(a, o[a.name]) for o in obs_rows]) for a in spec.agents]
    taken = policy.act(stacked, explore=True)[0]
    picks = [soccer.hand_built_team1(o) for o in stacked[0]]
    share = (taken.argmax(axis=1) == picks).mean()
    assert share > 0.5  # the expert's half, and ucb1's own picks where they agree
    counts = np.zeros_like(policy.policies[0].local[0])  # type: ignore[attr-defined]
    np.add.at(counts, (state_index(spec.agents[0], stacked[0]), taken.argmax(axis=1)), 1.0)
    np.testing.assert_array_equal(policy.policies[0].local[0], counts)  # type: ignore[attr-defined]


def test_an_outside_expert_named_by_a_checkpoint_needs_consent() -> None:
    spec = env_spec(SL)
    outside = teams(spec, hidden=8, expert="json:dumps")  # imported by no test of this process
    with consent.scope(False, source="saved.pt"), pytest.raises(CodeRefused, match="--allow-code"):
        joint_policy(0, spec, outside, LOCAL)
    with consent.scope(False, source="saved.pt"):
        joint_policy(0, spec, teams(spec, hidden=8, expert=BOX), LOCAL)  # the package's own
        joint_policy(0, spec, outside, "evaluate")  # never explores: never imports it
    with consent.scope(True, source="saved.pt"):
        joint_policy(0, spec, outside, LOCAL)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"algo": {"expert": "experts.speaker_listener"}}, "algo.expert must look like"),
        ({"roster": {"s": {"agents": "*", "kind": "scripted", "function": BOX, "expert": BOX}}},
         "roster.s.expert: kind scripted learns nothing"),
        ({"roster": {"r": {"agents": "*", "kind": "random", "expert": BOX}}},
         "roster.r.expert: kind random learns nothing"),
        ({"algo": {"expert_start": 1.5}}, "algo.expert_start must be in [0, 1]"),
    ],
)  # fmt: skip
def test_config_mistakes_are_one_line(data: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{message.replace('[', '.').replace(']', '.')}"):
        config.from_dict(data)


def test_an_expert_that_does_not_import_or_acts_wrong_is_one_line() -> None:
    spec = env_spec(SL)
    with pytest.raises(ConfigError, match=r"^algo: cannot import 'no_such_module:f'"):
        joint_policy(0, spec, teams(spec, hidden=8, expert="no_such_module:f"), LOCAL)
    bad = JointPolicy(spec, teams(spec, hidden=8, expert="tests.scripts:bad_action",
                                  expert_start=1.0), 0)  # fmt: skip
    with pytest.raises(RuntimeError, match=r"algo\.expert: tests\.scripts:bad_action returned"):
        bad.act(observations(spec, 2), explore=True)


def test_a_scripted_team_beside_an_expert_run_ignores_it() -> None:
    spec = env_spec(SL)
    roster = {"speaker": {"agents": "speaker_0", "kind": "scripted", "function": BOX},
              "listener": {"agents": "listener_0", "kind": "maddpg"}}  # fmt: skip
    policy = joint_policy(0, spec, teams(spec, roster, hidden=8, expert=BOX), LOCAL)
    assert [e is None for e in policy.experts.load()] == [True, False]


def test_the_library_api_trains_with_an_expert_and_its_checkpoint_plays_frozen(
    tmp_path: Path,
) -> None:
    # mpe2's own parallel_env() is discrete
    system = MARL(sl.parallel_env(), agents={"speaker_0": IPPO(rollout_rows=64, expert=DISCRETE),
                                             "listener_0": MADDPG(expert=DISCRETE)},
                  **TINY)  # fmt: skip
    system.learn(total_timesteps=300, progress=False)
    assert system.timesteps >= 300 and system.updates > 0
    assert system.run.policy.exploration()["listener_0"]["expert"] == pytest.approx(0.5, abs=0.01)
    path = system.save(tmp_path / "expert.pt")
    # The checkpoint as if its speaker's expert were another package's code.
    state = torch.load(path, weights_only=True)
    state["config"]["roster"]["speaker_0"]["expert"] = "json:loads"
    torch.save(state, path)
    with pytest.raises(CodeRefused, match=r"roster\.speaker_0\.expert = 'json:loads'.*allow_code"):
        MARL.load(path)  # resuming would act with it
    # A frozen team plays the trained actor alone, without the expert: nothing to consent to.
    frozen = MARL(sl.parallel_env(), agents={"speaker_0": Frozen(path), "listener_0": MADDPG()},
                  **TINY)  # fmt: skip
    obs, _ = sl.parallel_env().reset(seed=0)
    assert set(frozen.act(obs)) == {"speaker_0", "listener_0"}
