import numpy as np
import pytest

from marl_zenoh.replay import JointReplay, concat
from marl_zenoh.specs import AgentSpec, EnvSpec
from tests.helpers import random_transitions

SPEC = EnvSpec("test", 25, (AgentSpec("a", 3, 3, False), AgentSpec("b", 11, 5, False)))


def numbered(start: int, n: int):
    """Transitions whose every field encodes its own number, to check where it landed."""
    t = random_transitions(n, spec=SPEC)
    ids = np.arange(start, start + n)
    for i in range(2):
        t.obs[i][:] = ids[:, None]
        t.next_obs[i][:] = ids[:, None] + 0.5
        t.rew[i][:] = ids * (i + 1)
    t.version[:] = ids
    return t


@pytest.mark.parametrize(
    ("adds", "pos", "size", "kept"),
    [
        ([3], 3, 3, [0, 1, 2]),
        ([3, 2], 0, 5, [0, 1, 2, 3, 4]),
        ([3, 4], 2, 5, [5, 6, 2, 3, 4]),  # wraps: slots 0,1 overwritten by 5,6
        ([4, 4, 4], 2, 5, [10, 11, 7, 8, 9]),
        ([12], 0, 5, [7, 8, 9, 10, 11]),  # more than capacity at once: the newest survive
    ],
)
def test_wrap_around(adds: list[int], pos: int, size: int, kept: list[int]) -> None:
    replay = JointReplay(SPEC, capacity=5)
    start = 0
    for n in adds:
        replay.add(numbered(start, n))
        start += n
    assert (replay.pos, replay.size, replay.added) == (pos, size, start)
    assert replay.store.version[:size].tolist() == kept
    assert replay.store.obs[1][:size, 0].tolist() == kept


def test_heterogeneous_agents_and_shared_indices() -> None:
    replay = JointReplay(SPEC, capacity=100)
    replay.add(numbered(0, 60))
    assert replay.store.obs[0].shape == (100, 3) and replay.store.obs[1].shape == (100, 11)
    assert replay.store.act[0].shape == (100, 3) and replay.store.act[1].shape == (100, 5)
    sample = replay.sample(256, np.random.default_rng(0))
    ids = sample.version
    assert ids.max() < 60
    # Every agent's row is the same joint transition.
    assert (sample.obs[0][:, 0] == ids).all() and (sample.obs[1][:, 0] == ids).all()
    assert (sample.next_obs[1][:, 0] == ids + 0.5).all()
    assert (sample.rew[1] == 2 * ids).all()


@pytest.mark.parametrize(
    ("adds", "window", "latest"),
    [
        ([7], 3, {4, 5, 6}),
        ([7, 5], 4, {8, 9, 10, 11}),  # the window spans the wrap-around of a full replay
        ([4], 10, {0, 1, 2, 3}),  # a window beyond what replay holds: all of it
        ([7, 5], 0, set(range(2, 12))),  # 0: the whole replay
    ],
)
def test_the_latest_rows(adds: list[int], window: int, latest: set[int]) -> None:
    """sample_recent draws only from the last `window` rows written (algo.infer_window)."""
    replay = JointReplay(SPEC, capacity=10)
    start = 0
    for n in adds:
        replay.add(numbered(start, n))
        start += n
    sample = replay.sample_recent(400, window, np.random.default_rng(0))
    assert set(sample.version.tolist()) == latest
    assert (sample.obs[1][:, 0] == sample.version).all()


def test_sampling_an_empty_replay_is_an_error() -> None:
    with pytest.raises(ValueError, match="empty"):
        JointReplay(SPEC, 10).sample(4, np.random.default_rng(0))


def test_concat_keeps_order() -> None:
    t = concat([numbered(0, 3), numbered(3, 4)])
    assert t.version.tolist() == list(range(7))
    assert t.obs[1].shape == (7, 11)


def test_save_and_load(tmp_path) -> None:
    a = JointReplay(SPEC, capacity=8)
    a.add(numbered(0, 11))
    a.save(tmp_path / "r.npz")
    b = JointReplay(SPEC, capacity=8)
    b.load(tmp_path / "r.npz")
    assert (b.pos, b.size, b.added) == (a.pos, a.size, a.added)
    for name in ("obs", "act", "rew", "next_obs", "term"):
        for i in range(2):
            assert np.array_equal(getattr(a.store, name)[i], getattr(b.store, name)[i])
    assert (
        np.array_equal(a.store.steps, b.store.steps) and a.store.steps.max() > 1
    )  # n-step horizons kept
    with pytest.raises(ValueError, match="capacity"):
        JointReplay(SPEC, capacity=9).load(tmp_path / "r.npz")
