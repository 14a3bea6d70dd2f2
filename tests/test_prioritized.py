"""Prioritized replay (replay.prioritized): the sum tree against a brute-force search, sampling
in proportion to priority with its importance weights, priorities written back from each
replay-trained kind's TD errors after a real update, what a checkpoint keeps, the config's
one-line refusals, and the uniform path left as it was."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_zenoh import config
from marl_zenoh.algorithms.base import to_batch
from marl_zenoh.algorithms.kinds import learner_for
from marl_zenoh.algorithms.maddpg.losses import critic_target
from marl_zenoh.algorithms.training import critic_view
from marl_zenoh.config import ConfigError, EnvConfig
from marl_zenoh.learner import LearnerCore, check_prioritized, joint_update
from marl_zenoh.replay import JointReplay
from marl_zenoh.sources import Draw
from marl_zenoh.specs import EnvSpec, env_spec
from marl_zenoh.sumtree import SumTree
from tests.helpers import ROOT, SPEC, maddpg, random_transitions, teams

BOX = env_spec(EnvConfig(name="simple_speaker_listener_v4"))
CATEGORICAL = env_spec(
    EnvConfig(name="simple_speaker_listener_v4", options={"continuous_actions": False})
)

# --------------------------------------------------------------------------------------------
# the sum tree


def brute_find(priorities: np.ndarray, prefix: np.ndarray) -> np.ndarray:
    """The slot whose cumulative range [c_{i-1}, c_i) holds each prefix."""
    return np.searchsorted(np.cumsum(priorities), prefix, side="right")


@pytest.mark.parametrize("capacity", [1, 2, 3, 7, 8, 100, 1000])
def test_the_tree_finds_what_a_cumulative_sum_finds(capacity: int) -> None:
    rng = np.random.default_rng(capacity)
    tree = SumTree(capacity)
    p = rng.random(capacity) * (rng.random(capacity) < 0.8)  # some slots 0
    p[0] = max(p[0], 0.1)
    tree.update(np.arange(capacity), p)
    assert tree.total == pytest.approx(p.sum())
    np.testing.assert_array_equal(tree.get(np.arange(capacity)), p)
    prefix = rng.random(500) * p.sum()
    found = tree.find(prefix)
    np.testing.assert_array_equal(found, brute_find(p, prefix))
    assert (p[found] > 0).all()


@settings(max_examples=60, deadline=None)
@given(
    capacity=st.integers(1, 70),
    writes=st.lists(
        st.tuples(st.integers(0, 69), st.floats(0, 10, allow_nan=False, allow_subnormal=False)),
        min_size=1,
        max_size=60,
    ),
    fractions=st.lists(st.floats(0, 1, exclude_max=True), min_size=1, max_size=20),
)
def test_any_sequence_of_updates_keeps_sums_and_search_exact(
    capacity: int, writes: list[tuple[int, float]], fractions: list[float]
) -> None:
    tree = SumTree(capacity)
    p = np.zeros(capacity)
    for slot, value in writes:
        slot %= capacity
        tree.update(np.array([slot]), value)
        p[slot] = value
    # every inner node is exactly its children's sum (recomputed, never accumulated)
    inner = np.arange(1, tree.leaves)
    np.testing.assert_array_equal(tree.tree[inner], tree.tree[2 * inner] + tree.tree[2 * inner + 1])
    assert tree.total == pytest.approx(p.sum(), rel=1e-12, abs=1e-12)
    if p.sum() > 0:
        prefix = np.array(fractions) * tree.total
        found = tree.find(prefix)
        assert (p[found] > 0).all()  # never a slot of priority 0, even at a boundary
        interior = [
            k for k, s in enumerate(prefix) if not np.isclose(np.cumsum(p), s, rtol=1e-9).any()
        ]
        np.testing.assert_array_equal(found[interior], brute_find(p, prefix[interior]))


def test_a_batch_update_with_repeated_slots_and_bad_values() -> None:
    tree = SumTree(5)
    tree.update(np.array([1, 1, 3]), np.array([2.0, 2.0, 1.0]))
    assert tree.total == 3.0 and tree.find(np.array([2.5]))[0] == 3
    with pytest.raises(IndexError):
        tree.update(np.array([5]), 1.0)
    with pytest.raises(ValueError, match="finite and >= 0"):
        tree.update(np.array([0]), -1.0)
    with pytest.raises(ValueError, match="all 0"):
        SumTree(4).find(np.array([0.0]))


# --------------------------------------------------------------------------------------------
# sampling and importance weights


def filled(n: int, capacity: int | None = None) -> JointReplay:
    replay = JointReplay(SPEC, capacity or n, prioritized=True)
    replay.add(random_transitions(n, SPEC))
    return replay


def test_sampling_follows_the_priorities_and_weights_undo_it() -> None:
    replay = filled(8)
    rows = replay.sample_prioritized(8, np.random.default_rng(0), 1.0)
    p = np.arange(1, 9, dtype=np.float64)  # slot i at priority i + 1
    replay.set_priorities(rows._replace(idx=np.arange(8), serial=np.arange(8)), p)
    rng = np.random.default_rng(1)
    counts = np.zeros(8)
    for _ in range(2000):
        counts += np.bincount(replay.sample_prioritized(64, rng, 0.4).idx, minlength=8)
    np.testing.assert_allclose(counts / counts.sum(), p / p.sum(), atol=0.005)
    # w_i = (N P(i))^-beta over the largest in the batch: the rarest row weighs 1
    rows = replay.sample_prioritized(64, rng, 0.5)
    want = (8 * p[rows.idx] / p.sum()) ** -0.5
    np.testing.assert_allclose(rows.weights, want / want.max(), rtol=1e-6)
    assert rows.weights.dtype == np.float32 and rows.weights.max() == 1.0
    assert (replay.sample_prioritized(64, rng, 0.0).weights == 1.0).all()


def test_stratified_sampling_covers_equal_priorities_evenly() -> None:
    """n segments of equal mass: with equal priorities each row of n is drawn exactly once."""
    rows = filled(16).sample_prioritized(16, np.random.default_rng(0), 0.4)
    assert sorted(rows.idx.tolist()) == list(range(16))
    assert (rows.weights == 1.0).all()


def test_new_rows_get_the_largest_priority_and_overwritten_rows_keep_theirs() -> None:
    replay = filled(4)
    rows = replay.sample_prioritized(4, np.random.default_rng(0), 1.0)
    replay.set_priorities(rows, np.full(4, 5.0))
    assert replay.max_priority == 5.0
    drawn = replay.sample_prioritized(4, np.random.default_rng(1), 1.0)
    replay.add(random_transitions(1, SPEC, seed=1))  # overwrites slot 0
    assert replay.tree is not None and replay.tree.get(np.array([0]))[0] == 5.0  # p_max
    set_ = replay.set_priorities(drawn, np.full(4, 0.5))
    kept = (drawn.idx == 0).sum()
    assert set_ == 4 - kept
    assert replay.tree.get(np.array([0]))[0] == 5.0  # not the old row's priority
    others = np.unique(drawn.idx[drawn.idx != 0])
    assert (replay.tree.get(others) == 0.5).all()


def test_beta_rises_linearly_to_one() -> None:
    from marl_zenoh.sources import ReplaySource

    cfg = config.from_dict({"replay": {"prioritized": True, "beta": 0.4, "beta_steps": 1000}})
    source = ReplaySource(cfg, SPEC, trains=True, infers=False)
    assert [source.beta_at(s) for s in (0, 500, 1000, 5000)] == pytest.approx([0.4, 0.7, 1, 1])
    now = config.from_dict({"replay": {"prioritized": True, "beta_steps": 0}})
    assert ReplaySource(now, SPEC, trains=True, infers=False).beta_at(0) == 1.0


def test_priorities_go_with_a_saved_replay(tmp_path: Path) -> None:
    replay = filled(10, capacity=16)
    rows = replay.sample_prioritized(10, np.random.default_rng(0), 1.0)
    replay.set_priorities(rows, np.linspace(0.1, 3.0, 10))
    replay.save(tmp_path / "r.npz")
    again = JointReplay(SPEC, 16, prioritized=True)
    again.load(tmp_path / "r.npz")
    assert again.tree is not None and replay.tree is not None
    np.testing.assert_array_equal(again.tree.tree, replay.tree.tree)
    np.testing.assert_array_equal(again.serial, replay.serial)
    assert again.max_priority == replay.max_priority
    # A uniform replay's file: every row at the starting p_max; and the reverse reads too.
    plain = JointReplay(SPEC, 16)
    plain.add(random_transitions(10, SPEC))
    plain.save(tmp_path / "u.npz")
    again.load(tmp_path / "u.npz")
    assert again.tree.total == 10.0
    JointReplay(SPEC, 16).load(tmp_path / "r.npz")


# --------------------------------------------------------------------------------------------
# priorities from a real update of each replay-trained kind


def core_for(spec: EnvSpec, algo: dict[str, Any], **extra: Any) -> LearnerCore:
    """A prioritized run's learner on `spec` (extra: [replay] keys, and env options, roster)."""
    env = {"name": spec.env, "options": dict(extra.pop("options", {}))}
    roster = extra.pop("roster", {})
    cfg = config.from_dict({
        "env": env, "algo": {"hidden": 16, "batch_size": 64, **algo}, "roster": roster,
        "replay": {"capacity": 400, "prioritized": True, **extra},
        "learner": {"learning_starts": 0, "prefetch": False, "threads": 1, "precision": "fp32"},
    })  # fmt: skip
    return LearnerCore(cfg, spec, device="cpu")


def assert_written(replay: JointReplay, idx: np.ndarray, want: np.ndarray) -> None:
    """Each drawn slot holds its row's priority; a slot drawn twice, one of its rows' (the
    same transition, whose errors differ only by the noise of a sampled target)."""
    assert replay.tree is not None
    got = replay.tree.get(idx)
    for slot in np.unique(idx):
        here = idx == slot
        assert np.isclose(got[here][0], want[here], rtol=1e-6).any(), slot


def drawn_by(core: LearnerCore) -> list[Draw]:
    """Every Draw the core's source hands out from now on."""
    seen: list[Draw] = []
    sample = core.source.sample

    def keep() -> Draw:
        seen.append(sample())
        return seen[-1]

    core.source.sample = keep  # type: ignore[method-assign]
    return seen


KINDS = [
    ("maddpg", BOX, {}),
    ("maddpg-loop", BOX, {"name": "maddpg", "batch_critics": False}),
    ("matd3", BOX, {"name": "matd3"}),
    ("ddpg", BOX, {"name": "ddpg"}),
    ("maddpg-categorical", CATEGORICAL, {}),
    ("dqn", CATEGORICAL, {"name": "dqn"}),
    ("sac", BOX, {"name": "sac"}),
    ("sac-categorical", CATEGORICAL, {"name": "sac"}),
]


@pytest.mark.parametrize(("label", "spec", "algo"), KINDS, ids=[k[0] for k in KINDS])
def test_an_update_writes_each_rows_td_error_back(
    label: str, spec: EnvSpec, algo: dict[str, Any], one_torch_thread: None
) -> None:
    options = {"continuous_actions": False} if spec is CATEGORICAL else {}
    core = core_for(spec, algo, options=options, alpha=0.7, epsilon=0.01)
    core.add(random_transitions(300, spec, one_hot=True))
    draws = drawn_by(core)
    assert core.update()
    (draw,) = draws
    assert draw.rows is not None
    (learner,) = core.learners
    assert learner.td_error is not None and learner.td_error.shape == (64,)
    td = learner.td_error.numpy().astype(np.float64)
    assert np.isfinite(td).all() and (td > 0).all()
    want = (td + 0.01) ** 0.7
    assert_written(core.replay, draw.rows.idx, want)
    assert core.replay.tree is not None
    untouched = np.setdiff1d(np.arange(300), draw.rows.idx)
    assert (core.replay.tree.get(untouched) == 1.0).all()
    assert core.replay.max_priority >= want.max()


def test_maddpgs_td_error_is_the_mean_over_its_critics_of_q_minus_y() -> None:
    """Worked by hand from the networks before the update: one critic per agent, each
    |Q_i(x, a) - y_i| per row, then their mean (deterministic targets: no Gumbel noise)."""
    learner = maddpg(BOX, hidden=16, gumbel_in_loss=False, batch_size=64)
    t = random_transitions(64, BOX)
    before = copy.deepcopy(learner.critics), copy.deepcopy(learner.target_critics)
    batch = to_batch(t, torch.device("cpu"))
    next_actions = learner.next_actions(batch)
    errors = []
    for g, members in enumerate(learner.groups):
        critic, target = before[0][0][g], before[1][0][g]
        y = critic_target(members, batch, [target], list(next_actions), learner.seen, 0.95)
        x = critic_view(members, learner.seen, lambda _i, k: batch.obs[k])
        q = critic(x, critic_view(members, learner.seen, lambda _i, k: batch.act[k]))
        errors.append((q - y).abs().detach())
    joint_update([learner], t, weights=np.ones(64, np.float32))
    assert learner.td_error is not None
    torch.testing.assert_close(learner.td_error, torch.stack(errors).mean(dim=0))


def test_several_teams_combine_by_the_mean(one_torch_thread: None) -> None:
    roster = {"speaker": {"agents": "speaker_0", "kind": "dqn"},
              "listener": {"agents": "listener_0", "kind": "maddpg"}}  # fmt: skip
    core = core_for(CATEGORICAL, {}, options={"continuous_actions": False}, roster=roster)
    core.add(random_transitions(300, CATEGORICAL, one_hot=True))
    draws = drawn_by(core)
    core.update()
    rows = draws[0].rows
    assert rows is not None and core.replay.tree is not None
    a, b = (lr.td_error for lr in core.learners)
    assert a is not None and b is not None
    cfg = core.cfg.replay
    want = (((a + b) / 2).numpy().astype(np.float64) + cfg.epsilon) ** cfg.alpha
    assert_written(core.replay, rows.idx, want)


@pytest.mark.parametrize(
    ("spec", "algo", "key"),
    [
        (BOX, {}, "speaker_0/critic_loss"),
        (BOX, {"batch_critics": False}, "speaker_0/critic_loss"),
        (BOX, {"name": "matd3"}, "listener_0/critic_loss2"),
        (CATEGORICAL, {"name": "dqn"}, "speaker_0/q_loss"),
        (BOX, {"name": "sac"}, "listener_0/critic_loss"),
    ],
)
def test_the_weights_scale_the_critic_losses_and_ones_change_nothing(
    spec: EnvSpec, algo: dict[str, Any], key: str
) -> None:
    t = random_transitions(64, spec, one_hot=True)
    (team,) = teams(spec, hidden=16, **algo)
    plain, ones, halves = (learner_for(spec, team, 0, torch.device("cpu")) for _ in range(3))
    m_plain = joint_update([plain], t)
    m_ones = joint_update([ones], t, weights=np.ones(64, np.float32))
    m_half = joint_update([halves], t, weights=np.full(64, 0.5, np.float32))
    assert plain.td_error is None and ones.td_error is not None
    assert m_ones == pytest.approx(m_plain, rel=1e-6, abs=1e-7)
    assert m_half[key] == pytest.approx(0.5 * m_plain[key], rel=1e-5)


def test_uniform_replay_draws_as_before() -> None:
    """Off, the source draws with the same generator calls as ever: the same rows."""
    cfg = config.from_dict({"learner": {"learning_starts": 0, "prefetch": False}})
    core = LearnerCore(cfg, SPEC, device="cpu")
    core.add(random_transitions(200, SPEC))
    draw = core.source.sample()
    want = np.random.default_rng(cfg.seed + 2).integers(0, 200, size=cfg.algo.batch_size)
    assert draw.rows is None and core.replay.tree is None
    np.testing.assert_array_equal(draw.batch.obs[0], core.replay.store.obs[0][want])


def test_priorities_survive_a_checkpoint_with_its_replay(tmp_path: Path) -> None:
    cfg = config.from_dict({
        "env": {"name": BOX.env}, "algo": {"hidden": 16, "batch_size": 32},
        "replay": {"capacity": 300, "prioritized": True},
        "learner": {"learning_starts": 0, "prefetch": False, "save_replay": True},
    })  # fmt: skip
    core = LearnerCore(cfg, BOX, device="cpu")
    core.add(random_transitions(200, BOX))
    core.update()
    core.save(tmp_path / "c.pt")
    again = LearnerCore(cfg, BOX, device="cpu")
    again.load(tmp_path / "c.pt")
    assert core.replay.tree is not None and again.replay.tree is not None
    np.testing.assert_array_equal(again.replay.tree.tree, core.replay.tree.tree)
    assert again.replay.max_priority == core.replay.max_priority
    np.testing.assert_array_equal(again.replay.serial, core.replay.serial)


# --------------------------------------------------------------------------------------------
# config


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"replay": {"alpha": -0.1}}, r"replay\.alpha must be >= 0"),
        ({"replay": {"beta": 1.5}}, r"replay\.beta must be in \[0, 1\]"),
        ({"replay": {"epsilon": 0}}, r"replay\.epsilon must be > 0"),
        ({"replay": {"beta_steps": -1}}, r"replay\.beta_steps must be >= 0"),
        ({"replay": {"prioritized": 1}}, r"replay\.prioritized must be bool"),
        (
            {"replay": {"prioritized": True}, "algo": {"name": "mappo"}},
            r"^replay\.prioritized: no team of this run trains from replay \(kinds: mappo\); it "
            r"is for maddpg, ddpg, matd3, dqn, sac",
        ),
    ],
)
def test_config_refusals_are_one_line(data: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message) as e:
        config.from_dict(data)
    assert "\n" not in str(e.value)


def test_a_roster_with_no_replay_team_or_a_kind_without_td_errors_is_refused() -> None:
    cfg = config.from_dict({
        "env": {"name": BOX.env}, "replay": {"prioritized": True},
        "roster": {"all": {"agents": "*", "kind": "mappo"}},
    })  # fmt: skip
    with pytest.raises(ConfigError, match="no team of this run trains from replay"):
        LearnerCore(cfg, BOX, device="cpu")
    team = types.SimpleNamespace(name="t", kind="toy")
    silent = types.SimpleNamespace(reports_td_error=False, team=team)
    with pytest.raises(ConfigError, match="team t's kind toy reports no TD errors"):
        check_prioritized([silent], ["replay"])  # type: ignore[list-item]


# --------------------------------------------------------------------------------------------
# through the real processes


@pytest.mark.process
def test_a_prioritized_run_trains_through_up(small_config: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    sets = ["replay.prioritized=true", "learner.max_env_steps=1500",
            "learner.samples_per_insert=1.0"]  # fmt: skip
    cmd = [sys.executable, "-m", "marl_zenoh.services.cli", "up", "--config", str(small_config),
           "--workers", "1", "--run-dir", str(run_dir),
           *[a for s in sets for a in ("--set", s)]]  # fmt: skip
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr
    last = json.loads((run_dir / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["updates"] > 0 and last["transitions"] >= 1500, last
