"""The data messages and their msgpack codec: transition batches (from workers), weights (from
the learner), a worker's hello. Arrays travel as raw little-endian bytes whose shape follows
from the run's EnvSpec; every decoded field is checked and any defect is a codec.WireError."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from marl_zenoh.codec import (
    MAX_MAP_LEN,
    MAX_MESSAGE_BYTES,
    MAX_OBJECTS,
    MAX_TRANSITIONS,
    SCHEMA,
    WireError,
    array,
    get_counter,
    get_field,
    get_name,
    get_uint,
    is_number,
    pack,
    unpack,
    valid_name,
)
from marl_zenoh.control import MAX_CTL_BYTES
from marl_zenoh.plausible import MAX_ABS_OBS, MAX_ABS_RETURN, refuse_defects
from marl_zenoh.replay import FIELDS, Field, Transitions
from marl_zenoh.specs import EnvSpec


class Sent(NamedTuple):
    worker: str
    incarnation: str
    seq: int
    n: int
    credit: tuple[str, int]


@dataclass
class TransitionMsg:
    worker: str
    incarnation: str  # changes each time a worker process starts
    seq: int  # per worker incarnation, from 0, +1 per message
    env_steps: int  # worker's joint transitions produced before this message
    transitions: Transitions
    episodes: list[tuple[int, tuple[float, ...]]] = field(default_factory=list)
    """Finished episodes: (length, return of each agent in spec order)."""
    most: int = 0
    """The most transitions one worker step yields: a worker holding less credit waits."""
    credit: tuple[str, int] = ("", 0)
    """(learner, epoch) of the credit these transitions spend: the learner refuses those beyond
    the credit it granted the worker in that epoch. ("", 0): a sender that does not say."""


@dataclass
class WeightsMsg:
    version: int
    updates: int
    spec: str  # roster.digest() of the learner's run: env spec and roster
    learner: str  # the learner's incarnation: versions restart with a new learner
    teams: dict[str, list[dict[str, np.ndarray]]]  # per trainable team, per member
    steps: int = 0  # transitions the learner has inserted: the run's clock for schedules


def encode_transitions(m: TransitionMsg) -> bytes:
    t = m.transitions
    n_agents = len(t.obs)
    agents: list[dict[str, bytes]] = [{} for _ in range(n_agents)]
    obj: dict[str, Any] = {
        "schema": SCHEMA,
        "kind": "transitions",
        "worker": m.worker,
        "incarnation": m.incarnation,
        "seq": m.seq,
        "env_steps": m.env_steps,
        "n": len(t),
        "agents": agents,
        "episodes": [[int(n), [float(r) for r in rets]] for n, rets in m.episodes],
        "most": m.most,
        "credit": [m.credit[0], m.credit[1]],
    }
    # A field with a default is left out where every row holds it (e.g. the log-probabilities
    # of a team whose kind records none): the decoder fills the default back, so nothing is lost.
    for f in FIELDS:
        value = getattr(t, f.name)
        for where, a in zip(agents, value, strict=True) if f.per_agent else [(obj, value)]:
            if f.default is None or (a != f.default).any():
                where[f.name] = np.ascontiguousarray(a, f.dtype).tobytes()
    return pack(obj)


def _field(raw: Any, f: Field, key: str, shape: tuple[int, ...]) -> np.ndarray:
    if raw is None and f.default is not None:  # a sender from before the field existed
        return np.full(shape, f.default, np.dtype(f.dtype).newbyteorder("="))
    arr = array(raw, key, f.dtype, shape, False)  # finiteness: plausible.row_defects
    if f.boolean:
        if arr.max(initial=0) > 1:
            raise WireError("bad_value", f"{key} is not boolean")
        return arr.astype(np.bool_)
    if f.limit is not None and arr.max(initial=0) >= f.limit:
        raise WireError("bad_value", f"{key} must be below {f.limit}")
    return arr.astype(np.dtype(f.dtype).newbyteorder("="), copy=False)


def max_transitions_bytes(spec: EnvSpec) -> int:
    """The largest transitions message this spec allows: MAX_TRANSITIONS of them, plus room
    for the episodes and the envelope. Checked before anything is decoded."""
    per = 0
    for f in FIELDS:
        item = np.dtype(f.dtype).itemsize
        if f.per_agent:
            per += sum(int(np.prod(f.shape(1, a))) * item for a in spec.agents)
        else:
            per += int(np.prod(f.shape(1, None))) * item
    episode = 16 + 9 * spec.n_agents
    return min(MAX_MESSAGE_BYTES, MAX_TRANSITIONS * (per + episode) + (1 << 16))


def decode_transitions(data: bytes, spec: EnvSpec, obs_bound: float = MAX_ABS_OBS) -> TransitionMsg:
    """Decode and check a transitions message; any defect is a WireError with a reason."""
    try:
        return _decode_transitions(data, spec, obs_bound)
    except WireError:
        raise
    except Exception as e:  # a shape or type no check above foresaw: refused, never a crash
        raise WireError("bad_value", f"{type(e).__name__}: {str(e)[:100]}") from None


def _decode_transitions(data: bytes, spec: EnvSpec, obs_bound: float) -> TransitionMsg:
    obj = unpack(data, "transitions", max_transitions_bytes(spec))
    worker = get_field(obj, "worker", str)
    incarnation = get_field(obj, "incarnation", str)
    if not valid_name(worker) or not valid_name(incarnation):
        raise WireError("bad_value", "worker and incarnation must match [A-Za-z0-9_.-]{1,64}")
    n = get_uint(obj, "n")
    if not 1 <= n <= MAX_TRANSITIONS:
        raise WireError("bad_value", f"n = {n}")
    seq, credit = get_uint(obj, "seq"), _credit(obj)
    try:
        return _decode_rows(obj, spec, obs_bound, worker, incarnation, seq, n, credit)
    except WireError as e:
        e.sent = Sent(worker, incarnation, seq, n, credit)
        raise


def _credit(obj: dict[str, Any]) -> tuple[str, int]:
    if "credit" not in obj:
        return ("", 0)
    raw = obj["credit"]
    if not (isinstance(raw, list) and len(raw) == 2 and isinstance(raw[0], str)
            and is_number(raw[1], int) and 0 <= raw[1] < 1 << 62
            and (raw[0] == "" or valid_name(raw[0]))):  # fmt: skip
        raise WireError("bad_value", "credit must be [learner, epoch]")
    return (raw[0], int(raw[1]))


def _decode_rows(
    obj: dict[str, Any], spec: EnvSpec, obs_bound: float, worker: str, incarnation: str,
    seq: int, n: int, credit: tuple[str, int],
) -> TransitionMsg:  # fmt: skip
    agents = get_field(obj, "agents", list)
    if len(agents) != spec.n_agents:
        raise WireError("bad_shape", f"{len(agents)} agents, expected {spec.n_agents}")
    for a, raw in zip(spec.agents, agents, strict=True):
        if not isinstance(raw, dict):
            raise WireError("bad_type", f"agent {a.name} entry is not a map")
    values: dict[str, Any] = {}
    for f in FIELDS:
        if f.per_agent:
            values[f.name] = tuple(
                _field(raw.get(f.name), f, f"{a.name}.{f.name}", f.shape(n, a))
                for a, raw in zip(spec.agents, agents, strict=True)
            )
        else:
            values[f.name] = _field(obj.get(f.name), f, f.name, f.shape(n, None))
    t = Transitions(**values)
    refuse_defects(t, obs_bound)  # the bounds the worker checks before sending
    if t.steps.min(initial=1) < 1:
        raise WireError("bad_value", "steps must be >= 1")
    episodes = []
    raw_episodes = get_field(obj, "episodes", list)
    if len(raw_episodes) > n:  # every episode ends on a transition of this message
        raise WireError("bad_value", f"{len(raw_episodes)} episodes in {n} transitions")
    for e in raw_episodes:
        if not (isinstance(e, list) and len(e) == 2 and is_number(e[0], int)):
            raise WireError("bad_value", "episodes must be [[length, [return per agent]], ...]")
        rets = e[1]
        if not (isinstance(rets, list) and len(rets) == spec.n_agents):
            raise WireError("bad_value", f"an episode needs {spec.n_agents} returns, one per agent")
        if not all(is_number(r, float | int) for r in rets):
            raise WireError("bad_value", "episode returns must be numbers")
        if not 1 <= e[0] <= spec.max_cycles:
            raise WireError("bad_value", f"episode length {e[0]} outside [1, {spec.max_cycles}]")
        if not all(np.isfinite(r) and abs(r) <= MAX_ABS_RETURN for r in rets):
            raise WireError("bad_value", "episode returns must be finite and of sane size")
        episodes.append((int(e[0]), tuple(float(r) for r in rets)))
    most = get_uint(obj, "most") if "most" in obj else 0
    if most > MAX_TRANSITIONS:
        raise WireError("bad_value", f"most = {most}")
    return TransitionMsg(
        worker, incarnation, seq, get_uint(obj, "env_steps"), t, episodes, most, credit
    )


def encode_weights(m: WeightsMsg) -> bytes:
    teams = {
        name: [
            {k: [list(v.shape), np.ascontiguousarray(v, "<f4").tobytes()] for k, v in p.items()}
            for p in members
        ]
        for name, members in m.teams.items()
    }
    return pack(
        {
            "schema": SCHEMA,
            "kind": "weights",
            "version": m.version,
            "updates": m.updates,
            "steps": m.steps,
            "spec": m.spec,
            "learner": m.learner,
            "teams": teams,
        }
    )


Shapes = dict[str, list[dict[str, tuple[int, ...]]]]
"""Per trainable team, per member: each parameter's shape."""


def weights_unfit(shapes: Shapes) -> str:
    """Why a weights message of these parameters (every trainable team's, every sub-policy of
    an ensemble) would be refused by the receivers' limits on bytes, msgpack objects and keys
    per map, or "" where it fits."""
    members = [p for team in shapes.values() for p in team]
    n_bytes = sum(4 * int(np.prod(s)) + 16 + len(k) for p in members for k, s in p.items())
    # per parameter: its key, [shape, bytes], the shape list and its items
    objects = sum(4 + len(s) for p in members for s in p.values()) + len(members) + 64
    widest = max((len(p) for p in members), default=0)
    if n_bytes + (1 << 16) > MAX_MESSAGE_BYTES:
        return f"{n_bytes} bytes of parameters, more than a message's {MAX_MESSAGE_BYTES}"
    if objects > MAX_OBJECTS:
        return f"{objects} msgpack objects, more than a message's {MAX_OBJECTS}"
    if widest > MAX_MAP_LEN:
        return f"{widest} parameters in one agent's policy, more than {MAX_MAP_LEN}"
    return ""


def decode_weights(data: bytes, spec: str, shapes: Shapes) -> WeightsMsg:
    """Decode weights; `spec` is the receiver's run digest (env spec and roster), `shapes` what
    its policies hold, team by team and parameter by parameter."""
    try:
        return _decode_weights(data, spec, shapes)
    except WireError:
        raise
    except Exception as e:  # never a crash on a shape no check foresaw
        raise WireError("bad_value", f"{type(e).__name__}: {str(e)[:100]}") from None


def _decode_weights(data: bytes, spec: str, shapes: Shapes) -> WeightsMsg:
    obj = unpack(data, "weights")
    digest = get_field(obj, "spec", str)
    if digest != spec:
        raise WireError(
            "spec_mismatch", f"weights for env spec and roster {digest}, this process has {spec}"
        )
    teams = get_field(obj, "teams", dict)
    if set(teams) != set(shapes):
        raise WireError("bad_shape", f"teams {sorted(teams)}, expected {sorted(shapes)}")
    out: dict[str, list[dict[str, np.ndarray]]] = {}
    for name, want_members in shapes.items():
        members = teams[name]
        if not isinstance(members, list) or len(members) != len(want_members):
            raise WireError("bad_shape", f"team {name}: expected {len(want_members)} members")
        out[name] = []
        for i, (raw, want) in enumerate(zip(members, want_members, strict=True)):
            where = f"team {name} member {i}"
            if not isinstance(raw, dict) or set(raw) != set(want):
                raise WireError("bad_shape", f"{where}: parameters differ from this network's")
            params = {}
            for k, shape in want.items():
                entry = raw[k]
                if not (isinstance(entry, list) and len(entry) == 2 and tuple(entry[0]) == shape):
                    raise WireError("bad_shape", f"{where}.{k}: expected shape {shape}")
                params[k] = array(entry[1], f"{where}.{k}", "<f4", shape, True)
            out[name].append(params)
    learner = get_name(obj, "learner")
    steps = get_uint(obj, "steps") if "steps" in obj else 0
    version, updates = get_uint(obj, "version"), get_uint(obj, "updates")
    return WeightsMsg(version, updates, digest, learner, out, steps)


def weights_version(data: bytes) -> int:
    """The version of a weights message without checking its arrays (for monitors)."""
    return get_uint(unpack(data, "weights"), "version")


@dataclass
class HelloMsg:
    """A worker's signed hello on its transitions key, sent while it waits for credit (at most
    once a second): the learner books, and grants credit to, only worker ids it heard a valid
    signed message from, never one known from a liveliness token alone."""

    worker: str
    incarnation: str  # the worker process's (runtime.incarnation)
    learner: str  # the learner whose weights it acts with: counted by that one only
    counter: int  # +1 per hello of this incarnation: a replay is not newer
    most: int = 0  # the most transitions one of its steps yields


def encode_hello(m: HelloMsg) -> bytes:
    return pack({"schema": SCHEMA, "kind": "hello", "worker": m.worker,
                  "incarnation": m.incarnation, "learner": m.learner, "counter": m.counter,
                  "most": m.most})  # fmt: skip


def decode_hello(data: bytes) -> HelloMsg:
    obj = unpack(data, "hello", MAX_CTL_BYTES)
    worker, inc, learner = (get_field(obj, k, str) for k in ("worker", "incarnation", "learner"))
    if not all(valid_name(n) for n in (worker, inc, learner)):
        raise WireError("bad_value", "worker, incarnation and learner must be names")
    most = get_uint(obj, "most")
    if most > MAX_TRANSITIONS:
        raise WireError("bad_value", f"most = {most}")
    return HelloMsg(worker, inc, learner, get_counter(obj), most)
