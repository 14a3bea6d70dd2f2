"""The codec: round trips, and every kind of malformed input refused with a reason."""

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_zenoh import codec, control, wire
from marl_zenoh.codec import WireError
from marl_zenoh.replay import empty
from marl_zenoh.specs import AgentSpec, EnvSpec
from tests.helpers import random_transitions

SPEC = EnvSpec("test", 25, (AgentSpec("a", 3, 3, False), AgentSpec("b", 11, 5, True)))
floats = st.floats(-1e6, 1e6, allow_nan=False, width=32)


@st.composite
def transition_msgs(draw: st.DrawFn) -> wire.TransitionMsg:
    n = draw(st.integers(1, 40))
    seed = draw(st.integers(0, 2**32 - 1))
    t = random_transitions(n, SPEC, seed)
    t.version[:] = np.random.default_rng(seed).integers(0, 10**6, n)
    returns = st.tuples(floats.map(float), floats.map(float))
    # a message holds at most one finished episode per transition
    episodes = draw(st.lists(st.tuples(st.integers(1, 25), returns), max_size=min(5, n)))
    worker = draw(st.from_regex(r"[A-Za-z0-9_.\-]{1,64}", fullmatch=True))
    return wire.TransitionMsg(
        worker, "inc-1", draw(st.integers(0, 2**40)), draw(st.integers(0, 2**40)), t, episodes
    )


@given(transition_msgs())
@settings(max_examples=60, deadline=None)
def test_transitions_round_trip(m: wire.TransitionMsg) -> None:
    out = wire.decode_transitions(wire.encode_transitions(m), SPEC)
    assert (out.worker, out.incarnation, out.seq, out.env_steps) == (
        m.worker, m.incarnation, m.seq, m.env_steps,
    )  # fmt: skip
    for a, b in zip(out.transitions, m.transitions, strict=True):
        if isinstance(a, tuple):
            assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        else:
            assert np.array_equal(a, b)
    assert out.episodes == m.episodes


@given(st.binary(max_size=2000))
@settings(max_examples=200, deadline=None)
def test_arbitrary_bytes_are_refused_never_crash(data: bytes) -> None:
    with pytest.raises(WireError):
        wire.decode_transitions(data, SPEC)


def _valid_obj(n: int = 4) -> dict:
    m = wire.TransitionMsg("w0", "inc", 0, 0, empty(SPEC, n), [(25, (1.0, 2.0))])
    return msgpack.unpackb(wire.encode_transitions(m))


@pytest.mark.parametrize(
    "bad", [["L1"], ["L1", -1], [7, 7], ["a b", 1], "L1:7", ["L1", 2**62], ["L1", True]]
)
def test_a_malformed_credit_label_is_refused(bad) -> None:
    obj = _valid_obj()
    obj["credit"] = bad
    with pytest.raises(WireError, match="credit") as e:
        wire.decode_transitions(msgpack.packb(obj), SPEC)
    assert e.value.reason == "bad_value"


def test_the_credit_label_travels() -> None:
    m = wire.TransitionMsg("w0", "inc", 0, 0, empty(SPEC, 2), [], 1, ("L1", 7))
    assert wire.decode_transitions(wire.encode_transitions(m), SPEC).credit == ("L1", 7)
    obj = _valid_obj()
    del obj["credit"]  # a sender that does not say
    assert wire.decode_transitions(msgpack.packb(obj), SPEC).credit == ("", 0)


def _set(o: dict, agent: int, key: str, value: float) -> None:
    """Set every element of one agent's float array field to `value`."""
    arr = np.frombuffer(o["agents"][agent][key], np.float32).copy()
    arr[:] = value
    o["agents"][agent][key] = arr.tobytes()


def _nan_obs(o: dict) -> None:
    arr = np.frombuffer(o["agents"][0]["obs"], np.float32).copy()
    arr[1] = np.nan
    o["agents"][0]["obs"] = arr.tobytes()


MUTATIONS = {
    "bad_schema": lambda o: o.update(schema=99),
    "bad_kind": lambda o: o.update(kind="weights"),
    "missing_field": lambda o: o.pop("seq"),
    "bad_type": lambda o: o.update(seq="7"),
    "bad_value": lambda o: o.update(seq=-1),
    "bad_shape": lambda o: o["agents"][1].update(obs=b"\x00" * 12),
    "non_finite": _nan_obs,
    "wrong_agents": lambda o: o["agents"].pop(),
    "bool_field": lambda o: o.update(trunc=b"\x02" * 4),
    "bad_worker": lambda o: o.update(worker="../etc"),
    "bad_episodes": lambda o: o.update(episodes=[["x", 1]]),
    "n_mismatch": lambda o: o.update(n=5),
    "zero_steps": lambda o: o.update(steps=b"\x00" * 4),
    "act_outside_box": lambda o: _set(o, 0, "act", 7.5),
    "huge_reward": lambda o: _set(o, 1, "rew", 1e30),
    "episode_too_long": lambda o: o.update(episodes=[[26, [0.0, 0.0]]]),
    "episode_huge_return": lambda o: o.update(episodes=[[25, [1.7e308, 0.0]]]),
    "episode_missing_agent": lambda o: o.update(episodes=[[25, [0.0]]]),
}


@pytest.mark.parametrize("name", sorted(MUTATIONS))
def test_malformed_fields_are_refused_with_a_reason(name: str) -> None:
    obj = _valid_obj()
    MUTATIONS[name](obj)
    with pytest.raises(WireError) as e:
        wire.decode_transitions(msgpack.packb(obj), SPEC)
    expected = {"wrong_agents": "bad_shape", "bool_field": "bad_value", "bad_worker": "bad_value",
                "bad_episodes": "bad_value", "n_mismatch": "bad_shape",
                "zero_steps": "bad_value", "act_outside_box": "act_range",
                "huge_reward": "rew_bound", "episode_too_long": "bad_value",
                "episode_huge_return": "bad_value",
                "episode_missing_agent": "bad_value"}  # fmt: skip
    assert e.value.reason == expected.get(name, name)


def test_transitions_without_steps_are_one_step() -> None:
    """Steps are left out where all are 1 (and a worker from before n-step returns sends none):
    such transitions span one step."""
    obj = _valid_obj()
    assert "steps" not in obj
    out = wire.decode_transitions(msgpack.packb(obj), SPEC)
    assert out.transitions.steps.tolist() == [1, 1, 1, 1]


def test_oversized_and_non_map_messages() -> None:
    with pytest.raises(WireError) as e:
        wire.decode_transitions(b"\x00" * (codec.MAX_MESSAGE_BYTES + 1), SPEC)
    assert e.value.reason == "too_large"
    with pytest.raises(WireError) as e:
        wire.decode_transitions(msgpack.packb([1, 2, 3]), SPEC)
    assert e.value.reason == "bad_type"


def _weights(version: int = 3) -> wire.WeightsMsg:
    rng = np.random.default_rng(0)
    actors = [{"w": rng.normal(size=(4, 3)).astype(np.float32), "b": np.ones(4, np.float32)}]
    return wire.WeightsMsg(version, 10, SPEC.digest(), "L1", {"team": actors}, 77)


def test_weights_round_trip_and_checks() -> None:
    m = _weights()
    shapes = {"team": [{"w": (4, 3), "b": (4,)}]}
    data = wire.encode_weights(m)
    out = wire.decode_weights(data, SPEC.digest(), shapes)
    assert (out.version, out.updates, out.learner, out.steps) == (3, 10, "L1", 77)
    assert np.array_equal(out.teams["team"][0]["w"], m.teams["team"][0]["w"])
    assert wire.weights_version(data) == 3
    with pytest.raises(WireError) as e:
        wire.decode_weights(data, "another-spec", shapes)
    assert e.value.reason == "spec_mismatch"
    with pytest.raises(WireError) as e:
        wire.decode_weights(data, SPEC.digest(), {"team": [{"w": (4, 4), "b": (4,)}]})
    assert e.value.reason == "bad_shape"
    with pytest.raises(WireError) as e:
        wire.decode_weights(data, SPEC.digest(), {"team": [{"w": (4, 3)}]})
    assert e.value.reason == "bad_shape"
    with pytest.raises(WireError) as e:  # weights for another roster's teams
        wire.decode_weights(data, SPEC.digest(), {"other": [{"w": (4, 3), "b": (4,)}]})
    assert e.value.reason == "bad_shape"
    bad = _weights()
    bad.teams["team"][0]["b"][0] = np.inf
    with pytest.raises(WireError) as e:
        wire.decode_weights(wire.encode_weights(bad), SPEC.digest(), shapes)
    assert e.value.reason == "non_finite"


@given(st.binary(max_size=500))
@settings(max_examples=100, deadline=None)
def test_weights_decoder_refuses_garbage(data: bytes) -> None:
    with pytest.raises(WireError):
        wire.decode_weights(data, SPEC.digest(), {"team": [{"w": (4, 3)}]})
    with pytest.raises(WireError):
        wire.weights_version(data)


def test_json_codec() -> None:
    assert control.decode_json(control.encode_json({"a": [1, 2]})) == {"a": [1, 2]}
    for bad, reason in ((b"{", "not_json"), (b"[1]", "bad_type"), (b"\xff", "not_json")):
        with pytest.raises(WireError) as e:
            control.decode_json(bad)
        assert e.value.reason == reason
    # never NaN on the wire (JSON has none): non-finite numbers go as null
    text = control.encode_json({"x": float("nan"), "y": [float("inf"), 1.0]})
    assert control.decode_json(text) == {"x": None, "y": [None, 1.0]}


def test_a_field_at_its_default_everywhere_is_left_out_and_restored() -> None:
    t = random_transitions(5, SPEC, 3)
    t.logp[0][:] = 0.0  # agent a's kind records no log-probabilities
    t.logp[1][:] = np.float32(-1.5)
    t.env[:] = 0
    obj = msgpack.unpackb(wire.encode_transitions(wire.TransitionMsg("w", "i", 0, 0, t, [])))
    assert "logp" not in obj["agents"][0] and "logp" in obj["agents"][1] and "env" not in obj
    assert "obs" in obj["agents"][0]  # a field without a default is always sent
    out = wire.decode_transitions(msgpack.packb(obj), SPEC).transitions
    assert out.logp[0].tolist() == [0.0] * 5 and out.logp[1].tolist() == [-1.5] * 5
    assert out.env.dtype == t.env.dtype and out.env.tolist() == [0] * 5
