"""Message schemas and their msgpack codec. Every decoded field is checked; no pickle.

Bulk data (transitions, weights) is msgpack with arrays as raw little-endian bytes whose shape
follows from the run's EnvSpec; control, status and metrics are JSON so any Zenoh client can
read them. A bad message raises WireError with a short `reason` the receiver counts by.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from common.replay import FIELDS, Field, Transitions
from common.specs import EnvSpec

SCHEMA = 2
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_TRANSITIONS = 65_536  # per message
_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


class WireError(ValueError):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def valid_name(name: str) -> bool:
    """Worker ids and run names: safe in key expressions and file names."""
    return bool(_NAME.match(name))


@dataclass
class TransitionMsg:
    worker: str
    incarnation: str  # changes each time a worker process starts
    seq: int  # per worker incarnation, from 0, +1 per message
    env_steps: int  # worker's joint transitions produced before this message
    transitions: Transitions
    episodes: list[tuple[int, tuple[float, ...]]] = field(default_factory=list)
    """Finished episodes: (length, return of each agent in spec order)."""


@dataclass
class WeightsMsg:
    version: int
    updates: int
    spec: str  # roster.digest() of the learner's run: env spec and roster
    learner: str  # the learner's incarnation: versions restart with a new learner
    teams: dict[str, list[dict[str, np.ndarray]]]  # per trainable team, per member
    steps: int = 0  # transitions the learner has inserted: the run's clock for schedules


def _pack(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _unpack(data: bytes, kind: str) -> dict[str, Any]:
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError("too_large", f"{len(data)} bytes > {MAX_MESSAGE_BYTES}")
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_MESSAGE_BYTES,
            max_str_len=1 << 16,
            max_array_len=MAX_TRANSITIONS,
            max_map_len=1 << 12,
        )
    except Exception as e:  # msgpack raises several unrelated types
        raise WireError("not_msgpack", str(e)[:120]) from None
    if not isinstance(obj, dict):
        raise WireError("bad_type", f"message is {type(obj).__name__}, not a map")
    if obj.get("schema") != SCHEMA:
        raise WireError("bad_schema", f"schema {obj.get('schema')!r}, expected {SCHEMA}")
    if obj.get("kind") != kind:
        raise WireError("bad_kind", f"kind {obj.get('kind')!r}, expected {kind!r}")
    return obj


def _get(obj: dict[str, Any], key: str, typ: type | tuple[type, ...]) -> Any:
    if key not in obj:
        raise WireError("missing_field", key)
    value = obj[key]
    if not isinstance(value, typ) or (isinstance(value, bool) and typ is int):
        raise WireError("bad_type", f"{key} is {type(value).__name__}")
    return value


def _is_number(value: Any, typ: Any) -> bool:
    return isinstance(value, typ) and not isinstance(value, bool)


def _uint(obj: dict[str, Any], key: str) -> int:
    value = _get(obj, key, int)
    if value < 0 or value >= 1 << 62:
        raise WireError("bad_value", f"{key} = {value}")
    return int(value)


def _array(raw: Any, key: str, dtype: str, shape: tuple[int, ...], finite: bool) -> np.ndarray:
    if raw is None:
        raise WireError("missing_field", key)
    if not isinstance(raw, bytes):
        raise WireError("bad_type", f"{key} is {type(raw).__name__}, not bytes")
    expected = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if len(raw) != expected:
        raise WireError("bad_shape", f"{key}: {len(raw)} bytes, expected {expected} for {shape}")
    arr = np.frombuffer(raw, dtype=dtype).reshape(shape)
    if finite and not np.isfinite(arr).all():
        raise WireError("non_finite", key)
    return arr


# Bounds of plausible values: a finite but absurd number poisons the statistics it enters.
MAX_ABS_REWARD = 1e6
MAX_ABS_RETURN = 1e9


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
    }
    for f in FIELDS:
        value = getattr(t, f.name)
        if f.per_agent:
            for i in range(n_agents):
                agents[i][f.name] = np.ascontiguousarray(value[i], f.dtype).tobytes()
        else:
            obj[f.name] = np.ascontiguousarray(value, f.dtype).tobytes()
    return _pack(obj)


def _field(raw: Any, f: Field, key: str, shape: tuple[int, ...]) -> np.ndarray:
    if raw is None and f.default is not None:  # a sender from before the field existed
        return np.full(shape, f.default, np.dtype(f.dtype).newbyteorder("="))
    arr = _array(raw, key, f.dtype, shape, f.finite)
    if f.boolean:
        if arr.max(initial=0) > 1:
            raise WireError("bad_value", f"{key} is not boolean")
        return arr.astype(np.bool_)
    return arr.astype(np.dtype(f.dtype).newbyteorder("="), copy=False)


def decode_transitions(data: bytes, spec: EnvSpec) -> TransitionMsg:
    obj = _unpack(data, "transitions")
    worker = _get(obj, "worker", str)
    incarnation = _get(obj, "incarnation", str)
    if not valid_name(worker) or not valid_name(incarnation):
        raise WireError("bad_value", "worker and incarnation must match [A-Za-z0-9_.-]{1,64}")
    n = _uint(obj, "n")
    if not 1 <= n <= MAX_TRANSITIONS:
        raise WireError("bad_value", f"n = {n}")
    agents = _get(obj, "agents", list)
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
    # Actions are stored in [0, 1] whatever the space (specs.py); rewards of sane size.
    for a, act, rew in zip(spec.agents, t.act, t.rew, strict=True):
        if act.size and (act.min() < 0.0 or act.max() > 1.0):
            raise WireError("bad_value", f"{a.name}.act outside [0, 1]")
        if rew.size and np.abs(rew).max() > MAX_ABS_REWARD:
            raise WireError("bad_value", f"{a.name}.rew beyond {MAX_ABS_REWARD:g}")
    if t.steps.min(initial=1) < 1:
        raise WireError("bad_value", "steps must be >= 1")
    episodes = []
    for e in _get(obj, "episodes", list):
        if not (isinstance(e, list) and len(e) == 2 and _is_number(e[0], int)):
            raise WireError("bad_value", "episodes must be [[length, [return per agent]], ...]")
        rets = e[1]
        if not (isinstance(rets, list) and len(rets) == spec.n_agents):
            raise WireError("bad_value", f"an episode needs {spec.n_agents} returns, one per agent")
        if not all(_is_number(r, float | int) for r in rets):
            raise WireError("bad_value", "episode returns must be numbers")
        if not 1 <= e[0] <= spec.max_cycles:
            raise WireError("bad_value", f"episode length {e[0]} outside [1, {spec.max_cycles}]")
        if not all(np.isfinite(r) and abs(r) <= MAX_ABS_RETURN for r in rets):
            raise WireError("bad_value", "episode returns must be finite and of sane size")
        episodes.append((int(e[0]), tuple(float(r) for r in rets)))
    return TransitionMsg(
        worker, incarnation, _uint(obj, "seq"), _uint(obj, "env_steps"), t, episodes
    )


def encode_weights(m: WeightsMsg) -> bytes:
    teams = {
        name: [
            {k: [list(v.shape), np.ascontiguousarray(v, "<f4").tobytes()] for k, v in p.items()}
            for p in members
        ]
        for name, members in m.teams.items()
    }
    return _pack(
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


def decode_weights(data: bytes, spec: str, shapes: Shapes) -> WeightsMsg:
    """Decode weights; `spec` is the receiver's run digest (env spec and roster), `shapes` what
    its policies hold, team by team and parameter by parameter."""
    obj = _unpack(data, "weights")
    digest = _get(obj, "spec", str)
    if digest != spec:
        raise WireError(
            "spec_mismatch", f"weights for env spec and roster {digest}, this process has {spec}"
        )
    teams = _get(obj, "teams", dict)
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
                params[k] = _array(entry[1], f"{where}.{k}", "<f4", shape, True)
            out[name].append(params)
    learner = _get(obj, "learner", str)
    steps = _uint(obj, "steps") if "steps" in obj else 0
    return WeightsMsg(_uint(obj, "version"), _uint(obj, "updates"), digest, learner, out, steps)


def encode_json(obj: dict[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def decode_json(data: bytes, max_bytes: int = 1 << 20) -> dict[str, Any]:
    if len(data) > max_bytes:
        raise WireError("too_large", f"{len(data)} bytes > {max_bytes}")
    try:
        obj = json.loads(data)
    except (ValueError, UnicodeDecodeError) as e:
        raise WireError("not_json", str(e)[:120]) from None
    if not isinstance(obj, dict):
        raise WireError("bad_type", "JSON message is not an object")
    return obj


def peek_version(data: bytes) -> int | None:
    """The version of a weights message without checking its arrays (for monitors)."""
    try:
        obj = _unpack(data, "weights")
        return _uint(obj, "version")
    except WireError:
        return None
