"""Acting and the in-process loop: real mpe2 envs, exact episode boundaries, determinism."""

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from marl_zenoh import config, config_dump
from marl_zenoh.algorithms.base import arrays_of, stored
from marl_zenoh.config import ConfigError
from marl_zenoh.evaluation import evaluate, task_measure
from marl_zenoh.learner import LearnerCore, learn, policy_from_checkpoint
from marl_zenoh.replay import Transitions, concat
from marl_zenoh.rollout import JointPolicy, Rollout, VectorEnv, env_seeds
from marl_zenoh.specs import EnvSpec, env_spec, make_env
from tests.helpers import teams


def Policy(spec: EnvSpec, seed: int = 0, **algo: object) -> JointPolicy:
    """Every agent's policy of a run on `spec` with these [algo] settings."""
    return JointPolicy(spec, teams(spec, **algo), seed)


SL = config.from_dict({"env": {"name": "simple_speaker_listener_v4", "max_cycles": 25}})


def test_spec_of_speaker_listener() -> None:
    spec = env_spec(SL.env)
    assert [(a.name, a.obs_dim, a.act_dim, a.discrete) for a in spec.agents] == [
        ("speaker_0", 3, 3, False), ("listener_0", 11, 5, False),
    ]  # fmt: skip
    assert spec.digest() == env_spec(SL.env).digest()


def test_last_transition_keeps_the_real_final_observation() -> None:
    """Auto-reset must not hand the new episode's first obs back as the last next_obs."""
    spec = env_spec(SL.env)
    venv = VectorEnv(SL.env, spec, [7])
    ref = make_env(SL.env)
    ref_obs, _ = ref.reset(seed=7)
    venv.reset()
    assert np.array_equal(venv.obs[1][0], ref_obs["listener_0"])
    rng = np.random.default_rng(0)
    total = 0.0
    for step in range(25):
        acts = [rng.random((1, a.act_dim)).astype(np.float32) for a in spec.agents]
        t, done = venv.step(acts)
        ref_obs, r, _, _, _ = ref.step({a.name: acts[i][0] for i, a in enumerate(spec.agents)})
        total += sum(r.values())
        for i, a in enumerate(spec.agents):
            assert np.array_equal(t.next_obs[i][0], ref_obs[a.name])
            assert t.rew[i][0] == np.float32(r[a.name])
        assert not t.term[0][0] and not t.term[1][0]  # MPE never terminates ...
        assert bool(t.trunc[0]) == (step == 24)  # ... it truncates at max_cycles
    assert len(done) == 1 and done[0].length == 25
    assert abs(done[0].ret - total) < 1e-4
    # After the reset the env continues from a fresh episode, not from the final obs.
    assert not np.array_equal(venv.obs[1][0], t.next_obs[1][0])
    venv.close()
    ref.close()


def test_deception_measures_tell_reaching_the_target_from_ending_on_it() -> None:
    """A good agent put on the target for the first two steps only reached it (`good_reached`
    is 1, not a count of steps); the adversary put on it for the last step also ended on it
    (`adversary_success`)."""
    cfg = config.from_dict({"env": {"name": "simple_adversary_v3", "max_cycles": 4}})
    spec = env_spec(cfg.env)
    venv = VectorEnv(cfg.env, spec, [3], task_measure(cfg.env.name))
    venv.reset()
    world = venv.envs[0].unwrapped.world
    good = next(a for a in world.agents if not a.adversary)
    bad = next(a for a in world.agents if a.adversary)
    goal = good.goal_a.state.p_pos.copy()
    still = [np.zeros((1, a.act_dim), np.float32) for a in spec.agents]  # no force

    def put(agent: Any, offset: tuple[float, float]) -> None:
        agent.state.p_pos = goal + np.array(offset)
        agent.state.p_vel = np.zeros(2)

    for i, agent in enumerate(world.agents):  # everyone far from the target, apart
        put(agent, (1.5 * np.cos(2 * i), 1.5 * np.sin(2 * i)))
    put(good, (0.0, 0.0))
    for _ in range(2):
        venv.step(still)
    put(good, (1.5, 0.0))
    venv.step(still)
    put(bad, (0.0, 0.0))
    _, done = venv.step(still)
    assert len(done) == 1
    m = done[0].measures
    assert (m["good_reached"], m["good_success"]) == (1.0, 0.0)
    assert (m["adversary_reached"], m["adversary_success"]) == (1.0, 1.0)
    venv.close()


def test_env_seeds_are_reproducible_and_distinct() -> None:
    a, b = env_seeds(0, "w0", 4), env_seeds(0, "w0", 4)
    assert a == b and len(set(a)) == 4
    assert set(a).isdisjoint(env_seeds(0, "w1", 4)) and a != env_seeds(1, "w0", 4)


def test_exploration_is_applied_and_eval_is_deterministic() -> None:
    spec = env_spec(SL.env)
    policy = Policy(spec, hidden=16)
    policy.version = 4
    obs = [np.zeros((3, a.obs_dim), np.float32) for a in spec.agents]
    noisy = policy.act(obs, explore=True)
    assert not np.allclose(noisy[0][0], noisy[0][1])  # same obs, different samples
    clean = policy.act(obs, explore=False)
    assert np.allclose(clean[0][0], clean[0][1])
    assert all(((a >= 0) & (a <= 1)).all() for a in noisy + clean)  # inside the Box(0, 1)
    rollout = Rollout(VectorEnv(SL.env, spec, [1, 2]), policy)
    t, _ = rollout.step()
    rollout.venv.close()
    assert (t.version == 4).all() and len(t) == 2
    r1 = evaluate(policy, SL.env, spec, 5, seed=3)
    r2 = evaluate(policy, SL.env, spec, 5, seed=3)
    assert r1 == r2 and {"return", "reach", "distance"} <= set(r1)


def test_discrete_agents_store_one_hot_of_the_executed_action() -> None:
    cfg = config.from_dict({"env": {"name": "simple_v3", "options": {"continuous_actions": False}}})
    spec = env_spec(cfg.env)
    assert spec.agents[0].discrete and spec.agents[0].act_dim == 5
    soft = [np.array([[0.1, 0.6, 0.1, 0.1, 0.1]], np.float32)]
    assert stored(spec.agents[0], soft[0]).tolist() == [[0, 1, 0, 0, 0]]
    policy = Policy(spec, hidden=16)
    t, _ = Rollout(VectorEnv(cfg.env, spec, [0]), policy).step()
    assert t.act[0].sum() == 1.0 and set(np.unique(t.act[0])) <= {0.0, 1.0}


def test_replay_ratio_is_held() -> None:
    cfg = config.from_dict({"env": {"name": "simple_v3"}, "algo": {"batch_size": 32, "hidden": 8},
                            "learner": {"samples_per_insert": 8.0, "learning_starts": 100,
                                        "insert_slack": 50}})  # fmt: skip
    core = LearnerCore(cfg, env_spec(cfg.env))
    assert not core.ready() and core.insert_limit() == 150
    trained = learn(cfg, 1000, envs=2)
    core = trained.core
    assert core.inserted == 1000
    # sampled / (inserted - learning_starts) is within one batch of the target ratio
    assert abs(core.sampled - 8.0 * (core.inserted - 100)) <= 32
    assert core.inserted <= core.insert_limit()


def test_in_process_training_is_deterministic() -> None:
    cfg = config.from_dict({"env": {"name": "simple_v3"}, "algo": {"batch_size": 32, "hidden": 8},
                            "learner": {"learning_starts": 100}})  # fmt: skip
    a = learn(cfg, 600, envs=2)
    b = learn(cfg, 600, envs=2)
    sa, sb = a.core.learners[0].state_dict(), b.core.learners[0].state_dict()
    assert all(torch.equal(sa["critics"][k], sb["critics"][k]) for k in sa["critics"])
    assert [e.ret for e in a.episodes] == [e.ret for e in b.episodes]
    c = learn(config.from_dict({**config_dump.to_dict(cfg), "seed": 1}), 600, envs=2)
    assert [e.ret for e in c.episodes] != [e.ret for e in a.episodes]


def test_checkpoints_keep_their_action_head(tmp_path: Path) -> None:
    """A checkpoint does not load into actors of another head or width, and one written before
    algo.box_head existed (all softmax then) acts with the softmax head."""
    cfg = config.from_dict({"env": {"name": "simple_v3"}, "algo": {"hidden": 8}})
    path = tmp_path / "checkpoint.pt"
    LearnerCore(cfg, env_spec(cfg.env)).save(path)
    other = config.from_dict(
        {**config_dump.to_dict(cfg), "algo": {"hidden": 8, "box_head": "softmax"}}
    )
    with pytest.raises(ConfigError, match=r"algo\.box_head = 'sigmoid'.*--set algo\.box_head"):
        LearnerCore(other, env_spec(other.env)).load(path)
    shared = config.from_dict(
        {**config_dump.to_dict(cfg), "algo": {"hidden": 8, "share_params": True}}
    )
    with pytest.raises(ConfigError, match=r"algo\.share_params = False.*share_params=False"):
        LearnerCore(shared, env_spec(shared.env)).load(path)
    state = torch.load(path, weights_only=True)
    del state["config"]["algo"]["box_head"]
    torch.save(state, path)
    _, _, policy = policy_from_checkpoint(path)
    assert [a.head for a in policy.policies[0].heads] == ["softmax"]  # type: ignore[attr-defined]


def _stream(policy: JointPolicy, n_step: int, gamma: float, steps: int) -> list[Transitions]:
    spec = policy.spec
    rollout = Rollout(VectorEnv(SPREAD.env, spec, [5, 6]), policy, n_step, gamma)
    try:
        return [rollout.step()[0] for _ in range(steps)]
    finally:
        rollout.venv.close()


SPREAD = config.from_dict({"env": {"name": "simple_spread_v3", "max_cycles": 5}})


def test_n_step_transitions_fold_the_one_step_stream() -> None:
    """n = 3 on real envs: every step's transition comes out once, with the discounted sum of
    the next 3 rewards (fewer at the episode's end), the observation 3 steps on, and steps."""
    spec = env_spec(SPREAD.env)
    policies = [Policy(spec, hidden=8) for _ in range(2)]
    first = policies[0].policies[0]
    policies[1].load({"all": arrays_of(list(first.actors))}, 0)  # type: ignore[attr-defined]
    one = concat(_stream(policies[0], 1, 0.9, 10))
    three = concat(_stream(policies[1], 3, 0.9, 10))
    assert len(three) == len(one) == 20  # 2 envs x 2 episodes of 5 steps, all flushed
    row = {one.obs[0][j].tobytes(): j for j in range(len(one))}
    seen = set()
    for j in range(len(three)):
        s = row[three.obs[0][j].tobytes()]  # the 1-step transition this one starts at
        seen.add(s)
        env, t = s % 2, s // 2
        m = min(3, 5 - t % 5)  # episodes of 5 steps
        assert three.steps[j] == m
        ends = [(t + k) * 2 + env for k in range(m)]
        for i in range(spec.n_agents):
            want = sum(0.9**k * one.rew[i][e] for k, e in enumerate(ends))
            assert three.rew[i][j] == pytest.approx(want, rel=1e-5)
            assert np.array_equal(three.next_obs[i][j], one.next_obs[i][ends[-1]])
            assert np.array_equal(three.act[i][j], one.act[i][s])
        assert three.trunc[j] == one.trunc[ends[-1]]
    assert len(seen) == 20


def test_an_env_that_outruns_max_cycles_is_cut_there_as_a_truncation(caplog) -> None:
    """An env with its own horizon (15) under max_cycles = 10: every episode ends at 10,
    truncated, and the worker says so once; the learner would refuse longer ones."""
    cfg = config.from_dict({"env": {"name": "tests.envs:own_horizon", "max_cycles": 10}})
    spec = env_spec(cfg.env)
    venv = VectorEnv(cfg.env, spec, [1, 2])
    venv.reset()
    rng = np.random.default_rng(0)
    ends = []
    with caplog.at_level("WARNING", "marl"):
        for step in range(30):
            acts = [rng.random((2, a.act_dim)).astype(np.float32) for a in spec.agents]
            t, done = venv.step(acts)
            assert t.trunc.tolist() == [step % 10 == 9] * 2
            ends += [(step, e.length) for e in done]
    assert ends == [(s, 10) for s in (9, 9, 19, 19, 29, 29)]
    cut = [r for r in caplog.records if "past env.max_cycles = 10" in r.getMessage()]
    assert len(cut) == 1 and "tests.envs:own_horizon" in cut[0].getMessage()


def test_a_wrongly_shaped_observation_is_one_line_naming_env_agent_and_shapes() -> None:
    cfg = config.from_dict({"env": {"name": "tests.envs:misshapen", "max_cycles": 10}})
    spec = env_spec(cfg.env)
    venv = VectorEnv(cfg.env, spec, [1])
    venv.reset()
    acts = [np.full((1, a.act_dim), 0.5, np.float32) for a in spec.agents]
    for _ in range(2):
        venv.step(acts)
    with pytest.raises(ConfigError) as e:
        venv.step(acts)
    assert str(e.value) == (
        "env tests.envs:misshapen: agent matcher_0's observation has shape (6,), where its "
        "observation space (Box(0.0, 1.0, (5,), float32)) gives 5 numbers"
    )
