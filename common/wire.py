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

from common.replay import Transitions
from common.specs import EnvSpec

SCHEMA = 1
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
    episodes: list[tuple[float, int]] = field(default_factory=list)  # (summed return, length)


@dataclass
class WeightsMsg:
    version: int
    updates: int
    spec: str  # EnvSpec.digest() of the learner's run
    learner: str  # the learner's incarnation: versions restart with a new learner
    actors: list[dict[str, np.ndarray]]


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


def encode_transitions(m: TransitionMsg) -> bytes:
    t = m.transitions
    agents = [
        {
            "obs": np.ascontiguousarray(t.obs[i], "<f4").tobytes(),
            "act": np.ascontiguousarray(t.act[i], "<f4").tobytes(),
            "rew": np.ascontiguousarray(t.rew[i], "<f4").tobytes(),
            "next_obs": np.ascontiguousarray(t.next_obs[i], "<f4").tobytes(),
            "term": np.ascontiguousarray(t.term[i], "u1").tobytes(),
        }
        for i in range(len(t.obs))
    ]
    return _pack(
        {
            "schema": SCHEMA,
            "kind": "transitions",
            "worker": m.worker,
            "incarnation": m.incarnation,
            "seq": m.seq,
            "env_steps": m.env_steps,
            "n": len(t),
            "trunc": np.ascontiguousarray(t.trunc, "u1").tobytes(),
            "version": np.ascontiguousarray(t.version, "<i8").tobytes(),
            "steps": np.ascontiguousarray(t.steps, "u1").tobytes(),
            "agents": agents,
            "episodes": [[float(r), int(n)] for r, n in m.episodes],
        }
    )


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
    fields: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "act", "rew", "next_obs", "term")}
    for a, raw in zip(spec.agents, agents, strict=True):
        if not isinstance(raw, dict):
            raise WireError("bad_type", f"agent {a.name} entry is not a map")
        dims = {
            "obs": (n, a.obs_dim),
            "act": (n, a.act_dim),
            "rew": (n,),
            "next_obs": (n, a.obs_dim),
        }
        for key, shape in dims.items():
            fields[key].append(_array(raw.get(key), f"{a.name}.{key}", "<f4", shape, True))
        term = _array(raw.get("term"), f"{a.name}.term", "u1", (n,), False)
        if term.max(initial=0) > 1:
            raise WireError("bad_value", f"{a.name}.term is not boolean")
        fields["term"].append(term.astype(np.bool_))
    trunc = _array(obj.get("trunc"), "trunc", "u1", (n,), False)
    if trunc.max(initial=0) > 1:
        raise WireError("bad_value", "trunc is not boolean")
    version = _array(obj.get("version"), "version", "<i8", (n,), False)
    steps = np.ones(n, np.uint8)  # absent: 1-step transitions, as before n-step returns
    if obj.get("steps") is not None:
        steps = _array(obj["steps"], "steps", "u1", (n,), False)
        if steps.min(initial=1) < 1:
            raise WireError("bad_value", "steps must be >= 1")
    episodes = []
    for e in _get(obj, "episodes", list):
        ok = isinstance(e, list) and len(e) == 2 and isinstance(e[0], float | int)
        if not ok or not isinstance(e[1], int) or not np.isfinite(e[0]):
            raise WireError("bad_value", "episodes must be [[return, length], ...]")
        episodes.append((float(e[0]), int(e[1])))
    t = Transitions(
        obs=tuple(fields["obs"]),
        act=tuple(fields["act"]),
        rew=tuple(fields["rew"]),
        next_obs=tuple(fields["next_obs"]),
        term=tuple(fields["term"]),
        trunc=trunc.astype(np.bool_),
        version=version.astype(np.int64),
        steps=steps.astype(np.uint8),
    )
    return TransitionMsg(
        worker, incarnation, _uint(obj, "seq"), _uint(obj, "env_steps"), t, episodes
    )


def encode_weights(m: WeightsMsg) -> bytes:
    actors = [
        {k: [list(v.shape), np.ascontiguousarray(v, "<f4").tobytes()] for k, v in a.items()}
        for a in m.actors
    ]
    return _pack(
        {
            "schema": SCHEMA,
            "kind": "weights",
            "version": m.version,
            "updates": m.updates,
            "spec": m.spec,
            "learner": m.learner,
            "actors": actors,
        }
    )


def decode_weights(data: bytes, spec: str, shapes: list[dict[str, tuple[int, ...]]]) -> WeightsMsg:
    """Decode actor weights; `shapes` is what the receiving actors hold, parameter by parameter."""
    obj = _unpack(data, "weights")
    digest = _get(obj, "spec", str)
    if digest != spec:
        raise WireError("spec_mismatch", f"weights for env spec {digest}, this process has {spec}")
    actors = _get(obj, "actors", list)
    if len(actors) != len(shapes):
        raise WireError("bad_shape", f"{len(actors)} actors, expected {len(shapes)}")
    out = []
    for i, (raw, want) in enumerate(zip(actors, shapes, strict=True)):
        if not isinstance(raw, dict) or set(raw) != set(want):
            raise WireError("bad_shape", f"actor {i}: parameters differ from this network's")
        params = {}
        for k, shape in want.items():
            entry = raw[k]
            if not (isinstance(entry, list) and len(entry) == 2 and tuple(entry[0]) == shape):
                raise WireError("bad_shape", f"actor {i}.{k}: expected shape {shape}")
            params[k] = _array(entry[1], f"actor {i}.{k}", "<f4", shape, True)
        out.append(params)
    learner = _get(obj, "learner", str)
    return WeightsMsg(_uint(obj, "version"), _uint(obj, "updates"), digest, learner, out)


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
