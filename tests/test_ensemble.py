"""Policy ensembles (algo.ensemble, Lowe et al. 2017 section 4.3): the drawn sub-policy's index
from acting to the batch, sub-policies training on their own rows only, ensemble = 1 as before,
checkpoints and weights holding all K, and the options' config errors."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from marl_zenoh import codec, config, wire
from marl_zenoh.algorithms.base import to_batch
from marl_zenoh.algorithms.fixed import FixedLearner
from marl_zenoh.algorithms.maddpg import MADDPG
from marl_zenoh.config import ConfigError
from marl_zenoh.learner import LearnerCore, policy_from_checkpoint
from marl_zenoh.replay import JointReplay, concat
from marl_zenoh.rollout import JointPolicy, Rollout, VectorEnv, env_seeds
from marl_zenoh.roster import resolve
from marl_zenoh.specs import env_spec
from tests.helpers import SPEC, random_transitions, teams, update

ADVERSARY: dict[str, Any] = {
    "env": {"name": "simple_adversary_v3", "max_cycles": 5},
    "algo": {"hidden": 16, "batch_size": 32, "ensemble": 3},
    "learner": {"threads": 1},  # LearnerCore's thread tuner would take both shared cores
    "roster": {
        "adversary": {"agents": "adversary_*", "kind": "ddpg"},
        "good": {"agents": "agent_*", "kind": "maddpg", "infer_policies": True},
    },
}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tell_apart(learner: MADDPG) -> None:
    """Make sub-policy k of every member push MPE movement component k + 1 only, whatever it
    sees: its actions then say which sub-policy chose them."""
    with torch.no_grad():
        for k, actors in enumerate(learner.sub_of):
            for actor in actors.values():
                last = actor.net[-1]
                assert isinstance(last, torch.nn.Linear)
                last.weight.zero_()
                last.bias.fill_(-20.0)
                last.bias[k + 1] = 20.0


def tell_apart_core(core: LearnerCore) -> None:
    for learner in core.trainable:
        assert isinstance(learner, MADDPG)
        tell_apart(learner)


def test_drawn_index_goes_from_rollout_through_wire_and_replay_to_the_batch() -> None:
    cfg = config.from_dict(ADVERSARY)
    spec = env_spec(cfg.env)
    core = LearnerCore(cfg, spec, device="cpu")
    tell_apart_core(core)
    policy = JointPolicy(spec, core.teams, 5)
    version, arrays = core.next_weights()
    policy.load(arrays, version)
    envs = 6
    rollout = Rollout(VectorEnv(cfg.env, spec, env_seeds(0, "w", envs)), policy)
    steps = [rollout.step()[0] for _ in range(4 * cfg.env.max_cycles)]  # 4 episodes per env
    rollout.venv.close()
    for t in steps:  # the index is the sub-policy that acted: its component is the one pushed
        for act, index in zip(t.act, t.policy_index, strict=True):
            assert np.array_equal(act.argmax(axis=1), index + 1)
    for i in range(spec.n_agents):  # constant within an episode, drawn anew at each start
        per_step = np.stack([t.policy_index[i] for t in steps])  # [step, env]
        episodes = per_step.reshape(4, cfg.env.max_cycles, envs)
        assert (episodes == episodes[:, :1]).all()
        assert len(np.unique(episodes[:, 0])) == 3
    sent = concat(steps)
    msg = wire.TransitionMsg("w", "inc", 0, 0, sent, [])
    got = wire.decode_transitions(wire.encode_transitions(msg), spec).transitions
    replay = JointReplay(spec, 1000)
    replay.add(got)
    rows = np.array([3, 0, 17, 60, 119])
    batch = to_batch(replay.gather(rows), torch.device("cpu"))
    for i in range(spec.n_agents):
        assert batch.policy_index[i].tolist() == sent.policy_index[i][rows].tolist()


def test_wire_refuses_an_index_beyond_any_ensemble() -> None:
    t = random_transitions(4, SPEC)
    t.policy_index[1][:] = config.MAX_ENSEMBLE
    with pytest.raises(codec.WireError) as e:
        wire.decode_transitions(
            wire.encode_transitions(wire.TransitionMsg("w", "i", 0, 0, t)), SPEC
        )
    assert e.value.reason == "bad_value"


def params(modules: Any) -> list[torch.Tensor]:
    return [p.detach().clone() for p in modules.parameters()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize(
    ("name", "rows_of", "trained"), [("maddpg", [1], {1}), ("matd3", [0, 2], {0, 2})]
)
def test_only_the_sub_policies_in_the_batch_train(name: str, rows_of: list, trained: set) -> None:
    algo = MADDPG(SPEC, teams(SPEC, name=name, hidden=16, ensemble=3)[0], 0)
    t = random_transitions(64, SPEC)
    for index in t.policy_index:
        index[:] = np.resize(rows_of, 64)
    before = [(params(algo.subs[k]), params(algo.target_subs[k])) for k in range(3)]
    critic = params(algo.critics)
    update(algo, t)
    assert not same(critic, params(algo.critics))  # the shared critic trains on every row
    for k in range(3):
        actors, targets = before[k]
        changed = not same(actors, params(algo.subs[k]))
        assert changed == (k in trained), k
        assert (not same(targets, params(algo.target_subs[k]))) == (k in trained), k


def test_a_shared_group_weights_each_members_rows_by_its_own_index() -> None:
    """share_params: the group's sub-policy k learns from the rows where some member acted
    with k, each member's row counted only where it was that member's choice."""
    spec = env_spec(config.EnvConfig("simple_spread_v3"))
    algo = MADDPG(spec, teams(spec, hidden=16, ensemble=2, share_params=True)[0], 0)
    t = random_transitions(32, spec)
    t.policy_index[0][:] = 1  # agent_0 always sub-policy 1, the others 0: both train
    before = [params(sub) for sub in algo.subs]
    update(algo, t)
    assert all(not same(b, params(sub)) for b, sub in zip(before, algo.subs, strict=True))
    rows = algo._rows_of(1, algo.groups[0], to_batch(t, algo.device), to_batch(t, "cpu").act)
    assert rows is not None
    part, _, weights = rows
    assert len(part.obs[0]) == 32 and weights is not None
    assert weights.tolist() == [1.0] * 32 + [0.0] * 64


def test_ensemble_one_is_the_update_without_ensembles() -> None:
    """ensemble = 1 (and infer_policies off) is the default config's learner from the same seed,
    update for update, whatever indices a batch carries; it keeps the old state and weights
    layout (checkpoints and workers of before read it)."""
    default = MADDPG(SPEC, teams(SPEC, hidden=16)[0], 0)
    explicit = MADDPG(SPEC, teams(SPEC, hidden=16, ensemble=1, infer_policies=False)[0], 0)
    for seed in range(3):
        t = random_transitions(64, SPEC, seed)
        forged = copy.deepcopy(t)
        for index in forged.policy_index:
            index[:] = np.random.default_rng(seed).integers(0, 60, 64)
        assert update(default, t) == update(explicit, forged)
    a, b = default.state_dict(), explicit.state_dict()
    assert set(a) == set(b) and "ensemble" not in a and "inferred" not in a
    for key in ("actors", "critics", "target_actors", "target_critics"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key])
    assert [set(p) for p in default.policy_arrays()] == [set(default.actors[0].state_dict())] * 2


# Computed by the code before ensembles existed (commit 3d73576): after three updates from seed
# 0, each network list's summed |parameters| and the speaker's last critic and actor losses.
BEFORE_ENSEMBLES = {
    "maddpg": ((134.67539978027344, 150.224853515625, 134.6239013671875, 150.19415283203125),
               (1.4403434991836548, 0.055253785103559494)),
    "matd3": ((134.6606903076172, 295.0101013183594, 134.62344360351562, 295.1702880859375),
              (1.4341505765914917, 0.055171508342027664)),
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(BEFORE_ENSEMBLES))
def test_ensemble_one_reproduces_the_update_from_before_ensembles(name: str) -> None:
    algo = MADDPG(SPEC, teams(SPEC, name=name, hidden=16, ensemble=1)[0], 0)
    for seed in range(3):
        m = update(algo, random_transitions(64, SPEC, seed))
    state = algo.state_dict()
    sums = [float(sum(v.abs().sum() for v in state[key].values()))
            for key in ("actors", "critics", "target_actors", "target_critics")]  # fmt: skip
    want_sums, (critic_loss, actor_loss) = BEFORE_ENSEMBLES[name]
    assert sums == pytest.approx(want_sums, rel=1e-5)
    assert m["speaker/critic_loss"] == pytest.approx(critic_loss, rel=1e-5)
    assert m["speaker/actor_loss"] == pytest.approx(actor_loss, rel=1e-5)


def test_checkpoints_keep_every_sub_policy_and_inferred_policy(tmp_path: Path) -> None:
    cfg = config.from_dict(
        {**ADVERSARY, "learner": {"learning_starts": 32, "prefetch": False, "threads": 1}}
    )
    spec = env_spec(cfg.env)
    core = LearnerCore(cfg, spec, device="cpu")
    core.add(random_transitions(200, spec, ensemble=3))
    for _ in range(4):
        core.update()
    path = tmp_path / "checkpoint.pt"
    core.save(path)
    again = LearnerCore(cfg, spec, device="cpu")
    again.load(path)
    for old, new in zip(core.learners, again.learners, strict=True):
        a, b = old.state_dict(), new.state_dict()
        assert "ensemble" in a and len(a["ensemble"]["actors"]) == 2
        assert ("inferred" in a) == (old.team.name == "good")
        flat_a, flat_b = flatten(a), flatten(b)
        assert flat_a.keys() == flat_b.keys()
        assert all(equal(flat_a[k], flat_b[k]) for k in flat_a)
    _, _, policy = policy_from_checkpoint(path)  # the K sub-policies of every member act
    shapes = policy.shapes()
    assert all(len({key.split(".")[0] for key in member}) == 3 for member in shapes["good"])
    for name, arrays in core.policy_arrays().items():
        loaded = [{k: v.numpy() for k, v in m.state_dict().items()} for m in
                  policy.trainable[name].networks or []]  # fmt: skip
        assert all(np.array_equal(m[k], p[k]) for m, p in zip(loaded, arrays, strict=True)
                   for k in p)  # fmt: skip
    other = config.from_dict({**ADVERSARY, "algo": {**ADVERSARY["algo"], "ensemble": 2}})
    with pytest.raises(ConfigError, match=r"ensemble = 3, this run has 2: pass --set algo.ens"):
        LearnerCore(other, spec, device="cpu").load(path)


def flatten(state: Any, prefix: str = "") -> dict[str, Any]:
    """A nested state as {path: leaf}."""
    out: dict[str, Any] = {}
    if isinstance(state, torch.Tensor):
        out[prefix] = state
    elif isinstance(state, dict):
        for k, v in state.items():
            out.update(flatten(v, f"{prefix}.{k}"))
    elif isinstance(state, list | tuple):
        for k, v in enumerate(state):
            out.update(flatten(v, f"{prefix}.{k}"))
    else:
        out[prefix] = state
    return out


def equal(a: Any, b: Any) -> bool:
    return torch.equal(a, b) if isinstance(a, torch.Tensor) else bool(a == b)


def test_weights_carry_every_sub_policy_and_workers_load_them() -> None:
    cfg = config.from_dict(ADVERSARY)
    spec = env_spec(cfg.env)
    core = LearnerCore(cfg, spec, device="cpu")
    tell_apart_core(core)
    version, arrays = core.next_weights()
    worker = JointPolicy(spec, core.teams, 1)
    data = wire.encode_weights(wire.WeightsMsg(version, 0, "d", "L", arrays))
    worker.load(wire.decode_weights(data, "d", worker.shapes()).teams, version)
    obs = [np.random.default_rng(i).normal(size=(8, a.obs_dim)).astype(np.float32)
           for i, a in enumerate(spec.agents)]  # fmt: skip
    for k in range(3):  # evaluation may fix one sub-policy
        worker.fix_sub_policy(k)
        assert all((a.argmax(axis=1) == k + 1).all() for a in worker.act(obs, explore=False))
    worker.fix_sub_policy(None)  # by default each row draws
    picks = {int(x) for a in worker.act(obs, explore=False) for x in a.argmax(axis=1)}
    assert picks == {1, 2, 3}
    with pytest.raises(ConfigError, match=r"team adversary has sub-policies 0\.\.2, not 3"):
        worker.fix_sub_policy(3)
    huge = {"team": [{f"{k}.w": (1024, 1024) for k in range(20)}]}
    assert "bytes" in wire.weights_unfit(huge)
    assert wire.weights_unfit(worker.shapes()) == ""


def test_a_frozen_ensemble_draws_per_episode_and_answers_with_the_acting_sub_policy(
    tmp_path: Path,
) -> None:
    cfg = config.from_dict(ADVERSARY)
    spec = env_spec(cfg.env)
    core = LearnerCore(cfg, spec, device="cpu")
    tell_apart_core(core)
    path = tmp_path / "checkpoint.pt"
    core.save(path)
    against = copy.deepcopy(ADVERSARY)
    against["roster"]["adversary"] = {"agents": "adversary_0", "kind": "frozen",
                                      "checkpoint": str(path)}  # fmt: skip
    frozen_cfg = config.from_dict(against)
    team = resolve(frozen_cfg, spec)[0]
    learner = FixedLearner(spec, team, 0, torch.device("cpu"))
    t = random_transitions(30, spec)
    t.policy_index[0][:] = np.arange(30) % 3
    batch = to_batch(t, torch.device("cpu"))
    (a_next,) = learner.next_actions(batch)  # a' of the sub-policy that acted in the row
    assert a_next.argmax(dim=1).tolist() == (np.arange(30) % 3 + 1).tolist()
    assert torch.equal(batch.next_policy[0](), a_next)
    policy = JointPolicy(spec, resolve(frozen_cfg, spec), 0)
    venv = VectorEnv(frozen_cfg.env, spec, env_seeds(0, "w", 4))
    rollout = Rollout(venv, policy)
    chosen = [rollout.step()[0].policy_index[0] for _ in range(3 * 5)]
    venv.close()
    per_episode = np.stack(chosen).reshape(3, 5, 4)
    assert (per_episode == per_episode[:, :1]).all() and len(np.unique(per_episode)) > 1


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"algo": {"ensemble": 0}}, "algo.ensemble must be > 0, got 0"),
        ({"algo": {"ensemble": 65}}, "algo.ensemble must be at most 64, got 65"),
        ({"algo": {"ensemble": 2.5}}, "algo.ensemble must be int"),
        ({"roster": {"x": {"agents": "*", "kind": "maddpg", "ensemble": -1}}},
         "roster.x.ensemble must be > 0"),
    ],
)  # fmt: skip
def test_bad_ensemble_values_are_one_line(data: dict, message: str) -> None:
    with pytest.raises(ConfigError) as e:
        config.from_dict(data)
    assert message in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize(
    ("algo", "roster", "message"),
    [
        ({"name": "dqn", "ensemble": 2}, None, "team all (kind dqn): algo.ensemble is for maddpg"),
        ({"name": "sac", "ensemble": 2}, None, "team all (kind sac): algo.ensemble is for"),
        ({}, {"r": {"agents": "*", "kind": "random", "ensemble": 3}},
         "team r (kind random): algo.ensemble is for"),
    ],
)  # fmt: skip
def test_ensembles_on_kinds_without_them_are_one_line(
    algo: dict, roster: dict | None, message: str
) -> None:
    spec = env_spec(
        config.EnvConfig("simple_speaker_listener_v4", options={"continuous_actions": False})
    )
    cfg = config.from_dict({"env": {"name": spec.env, "options": {"continuous_actions": False}},
                            "algo": {"hidden": 8, **algo}, "roster": roster or {}})  # fmt: skip
    with pytest.raises(ConfigError) as e:
        JointPolicy(spec, resolve(cfg, spec), 0)
    assert message in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ConfigError) as e:
        LearnerCore(cfg, spec, device="cpu")
    assert message in str(e.value)


def test_algo_wide_ensemble_leaves_teams_that_never_train_alone() -> None:
    """[algo] ensemble = 3 with a scripted opponent: the trained team has 3 sub-policies, the
    scripted one ignores [algo] like any other [algo] key."""
    data = copy.deepcopy(ADVERSARY)
    data["roster"]["adversary"] = {"agents": "adversary_0", "kind": "scripted",
                                   "function": "tests.scripts:still"}  # fmt: skip
    cfg = config.from_dict(data)
    spec = env_spec(cfg.env)
    policy = JointPolicy(spec, resolve(cfg, spec), 0)
    assert [len({k.split(".")[0] for k in m}) for m in policy.shapes()["good"]] == [3, 3]
