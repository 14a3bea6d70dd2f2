"""Message schemas and their msgpack codec. Every decoded field is checked; no pickle.

Bulk data (transitions, weights) is msgpack with arrays as raw little-endian bytes whose shape
follows from the run's EnvSpec; control, status and metrics are JSON so any Zenoh client can
read them. A bad message raises WireError with a short `reason` the receiver counts by.

Long because every message's schema sits beside its checks: the protocol in one file, which a
reviewer of what the bus admits reads whole.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import re
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import msgpack
import numpy as np

from marl_zenoh.replay import FIELDS, Field, Transitions
from marl_zenoh.specs import EnvSpec

SCHEMA = 2
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_TRANSITIONS = 65_536  # per message
# Decoding allocates a Python object per msgpack object: 4 MiB of nested empty arrays became
# 280 MB. A legitimate message holds a few objects per agent and per finished episode, so the
# count is bounded before anything is decoded (a header walk, no allocation).
MAX_OBJECTS = 1 << 17
MAX_MAP_LEN = 1 << 12  # the most keys of one msgpack map (a member's parameters)
MAX_SEQ_JUMP = 4096  # a live worker never skips more; a bigger jump is a forgery or a bug
_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


class WireError(ValueError):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
        # A transitions message refused after its envelope was read: who sent how many under
        # which credit, so the receiver can book the refused rows against the grant.
        self.sent: Sent | None = None


class Sent(NamedTuple):
    worker: str
    incarnation: str
    seq: int
    n: int
    credit: tuple[str, int]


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


def _pack(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# msgpack header byte -> (fixed extra bytes, bytes of a length prefix, kind of length)
# kind: "" scalar, "skip" the length counts payload bytes, "array" items, "map" pairs.
def _header_table() -> list[tuple[int, int, str]]:
    t: list[tuple[int, int, str]] = [(0, 0, "")] * 256
    for b in range(0x80, 0x90):
        t[b] = (b & 0x0F, 0, "map")
    for b in range(0x90, 0xA0):
        t[b] = (b & 0x0F, 0, "array")
    for b in range(0xA0, 0xC0):
        t[b] = (b & 0x1F, 0, "skip")
    fixed = {0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8, 0xD0: 1, 0xD1: 2, 0xD2: 4,
             0xD3: 8, 0xD4: 2, 0xD5: 3, 0xD6: 5, 0xD7: 9, 0xD8: 17}  # fmt: skip
    for b, n in fixed.items():
        t[b] = (n, 0, "skip")
    prefixed = {0xC4: (1, "skip"), 0xC5: (2, "skip"), 0xC6: (4, "skip"), 0xC7: (2, "skip"),
                0xC8: (3, "skip"), 0xC9: (5, "skip"), 0xD9: (1, "skip"), 0xDA: (2, "skip"),
                0xDB: (4, "skip"), 0xDC: (2, "array"), 0xDD: (4, "array"), 0xDE: (2, "map"),
                0xDF: (4, "map")}  # fmt: skip
    for b, (n, kind) in prefixed.items():
        t[b] = (-1, n, kind)
    t[0xC1] = (-2, 0, "")  # never used by msgpack
    return t


_HEADERS = _header_table()


def count_objects(data: bytes, limit: int = MAX_OBJECTS) -> int:
    """How many msgpack objects `data` holds, walking headers only; WireError past `limit`."""
    pos, pending, count, end = 0, 1, 0, len(data)
    while pending:
        if pos >= end:
            raise WireError("not_msgpack", "truncated")
        b = data[pos]
        extra, prefix, kind = _HEADERS[b]
        pos += 1
        if extra == -2:
            raise WireError("not_msgpack", "byte 0xc1")
        if extra == -1:  # a length prefix; ext types (0xc7-0xc9) carry a type byte after it
            size = prefix - 1 if b in (0xC7, 0xC8, 0xC9) else prefix
            extra = int.from_bytes(data[pos : pos + size], "big")
            pos += prefix
        pending -= 1
        count += 1
        if count > limit:
            raise WireError("too_large", f"more than {limit} msgpack objects")
        if kind == "skip":
            pos += extra
        elif kind == "array":
            pending += extra
        elif kind == "map":
            pending += 2 * extra
    return count


def _unpack(data: bytes, kind: str, max_bytes: int = MAX_MESSAGE_BYTES) -> dict[str, Any]:
    if len(data) > max_bytes:
        raise WireError("too_large", f"{len(data)} bytes > {max_bytes}")
    count_objects(data)
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_MESSAGE_BYTES,
            max_str_len=1 << 16,
            max_array_len=MAX_TRANSITIONS,
            max_map_len=MAX_MAP_LEN,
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
MAX_ABS_OBS = 1e6  # the default of env.obs_bound
# An acting policy's log-probability of its action: far inside this for any real policy.
MAX_ABS_LOGP = 1e3


def row_defects(
    t: Transitions, obs_bound: float = MAX_ABS_OBS
) -> tuple[np.ndarray, dict[str, int]]:
    """Which rows a learner takes (a mask), and the rest counted by reason: a non-finite
    number, an observation beyond obs_bound, a reward beyond MAX_ABS_REWARD, an action outside
    the stored form's [0, 1], a log-probability beyond MAX_ABS_LOGP. Workers drop the bad rows
    before sending; the learner refuses a message holding any."""
    good = np.ones(len(t), np.bool_)
    counts: dict[str, int] = {}

    def flag(reason: str, bad: Any) -> None:
        new = np.asarray(bad, np.bool_) & good
        if new.any():
            counts[reason] = counts.get(reason, 0) + int(new.sum())
            good[new] = False

    for per_agent in (t.obs, t.next_obs, t.act):
        for x in per_agent:
            flag("non_finite", ~np.isfinite(x).all(axis=1))
    for r in (*t.rew, *t.logp):
        flag("non_finite", ~np.isfinite(r))
    for per_agent in (t.obs, t.next_obs):
        for x in per_agent:
            flag("obs_bound", (np.abs(x) > obs_bound).any(axis=1))
    for r in t.rew:
        flag("rew_bound", np.abs(r) > MAX_ABS_REWARD)
    for a in t.act:
        flag("act_range", ((a < 0.0) | (a > 1.0)).any(axis=1))
    for lp in t.logp:
        flag("logp_bound", np.abs(lp) > MAX_ABS_LOGP)
    return good, counts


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
    return _pack(obj)


def _field(raw: Any, f: Field, key: str, shape: tuple[int, ...]) -> np.ndarray:
    if raw is None and f.default is not None:  # a sender from before the field existed
        return np.full(shape, f.default, np.dtype(f.dtype).newbyteorder("="))
    arr = _array(raw, key, f.dtype, shape, f.finite)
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
    obj = _unpack(data, "transitions", max_transitions_bytes(spec))
    worker = _get(obj, "worker", str)
    incarnation = _get(obj, "incarnation", str)
    if not valid_name(worker) or not valid_name(incarnation):
        raise WireError("bad_value", "worker and incarnation must match [A-Za-z0-9_.-]{1,64}")
    n = _uint(obj, "n")
    if not 1 <= n <= MAX_TRANSITIONS:
        raise WireError("bad_value", f"n = {n}")
    seq, credit = _uint(obj, "seq"), _credit(obj)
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
            and _is_number(raw[1], int) and 0 <= raw[1] < 1 << 62
            and (raw[0] == "" or valid_name(raw[0]))):  # fmt: skip
        raise WireError("bad_value", "credit must be [learner, epoch]")
    return (raw[0], int(raw[1]))


def _decode_rows(
    obj: dict[str, Any], spec: EnvSpec, obs_bound: float, worker: str, incarnation: str,
    seq: int, n: int, credit: tuple[str, int],
) -> TransitionMsg:  # fmt: skip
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
    # Actions are stored in [0, 1] whatever the space (specs.py); rewards and observations of
    # sane size.
    for a, act, rew in zip(spec.agents, t.act, t.rew, strict=True):
        if act.size and (act.min() < 0.0 or act.max() > 1.0):
            raise WireError("bad_value", f"{a.name}.act outside [0, 1]")
        if rew.size and np.abs(rew).max() > MAX_ABS_REWARD:
            raise WireError("bad_value", f"{a.name}.rew beyond {MAX_ABS_REWARD:g}")
    for a, lp in zip(spec.agents, t.logp, strict=True):
        if lp.size and np.abs(lp).max() > MAX_ABS_LOGP:
            raise WireError("bad_value", f"{a.name}.logp beyond {MAX_ABS_LOGP:g}")
    for a, obs, nxt in zip(spec.agents, t.obs, t.next_obs, strict=True):
        if obs.size and max(np.abs(obs).max(), np.abs(nxt).max()) > obs_bound:
            raise WireError("obs_bound", f"{a.name} observations beyond {obs_bound:g}")
    if t.steps.min(initial=1) < 1:
        raise WireError("bad_value", "steps must be >= 1")
    episodes = []
    raw_episodes = _get(obj, "episodes", list)
    if len(raw_episodes) > n:  # every episode ends on a transition of this message
        raise WireError("bad_value", f"{len(raw_episodes)} episodes in {n} transitions")
    for e in raw_episodes:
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
    most = _uint(obj, "most") if "most" in obj else 0
    if most > MAX_TRANSITIONS:
        raise WireError("bad_value", f"most = {most}")
    return TransitionMsg(
        worker, incarnation, seq, _uint(obj, "env_steps"), t, episodes, most, credit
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
    if not valid_name(learner):
        raise WireError("bad_value", "learner must match [A-Za-z0-9_.-]{1,64}")
    steps = _uint(obj, "steps") if "steps" in obj else 0
    return WeightsMsg(_uint(obj, "version"), _uint(obj, "updates"), digest, learner, out, steps)


def sanitize(obj: Any) -> tuple[Any, int]:
    """`obj` with every non-finite float (and numpy scalar) replaced by None, and how many were:
    JSON has no NaN, and a NaN loss must be counted, not crash the process that reports it."""
    bad = 0

    def clean(v: Any) -> Any:
        nonlocal bad
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            bad += 1
            return None
        return v

    return clean(obj), bad


def encode_json(obj: dict[str, Any]) -> bytes:
    """Compact JSON; non-finite numbers become null (count them first with sanitize)."""
    return json.dumps(sanitize(obj)[0], separators=(",", ":"), allow_nan=False).encode()


# Control messages are small: a credit grant names each live worker (~30 bytes each).
MAX_CTL_BYTES = 1 << 16
MAX_CREDIT_BYTES = 1 << 18


# What a JSON record (metrics, status, eval) may hold: anything a reader formats or adds up
# stays finite and fits a float; strings fit one line of a log or a table.
MAX_JSON_INT = 1 << 62
MAX_JSON_FLOAT = 1e18
MAX_JSON_STR = 1024


def _json_int(text: str) -> int:
    if len(text) > 20 or abs(value := int(text)) > MAX_JSON_INT:
        raise WireError("bad_value", f"integer {text[:24]}... out of range")
    return value


def _json_float(text: str) -> float:
    value = float(text)
    if not abs(value) <= MAX_JSON_FLOAT:
        raise WireError("bad_value", f"number {text[:24]} out of range")
    return value


def _json_constant(text: str) -> float:
    raise WireError("bad_value", f"{text} is not a finite number")


def _json_strings(obj: Any) -> None:
    if isinstance(obj, str):
        if len(obj) > MAX_JSON_STR:
            raise WireError("bad_value", f"a string of {len(obj)} characters")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _json_strings(k)
            _json_strings(v)
    elif isinstance(obj, list):
        for v in obj:
            _json_strings(v)


def decode_json(data: bytes, max_bytes: int = 1 << 20) -> dict[str, Any]:
    """A JSON object from the bus, every number finite and in range and every string short,
    so whoever formats it cannot fail on what a client sent."""
    if len(data) > max_bytes:
        raise WireError("too_large", f"{len(data)} bytes > {max_bytes}")
    try:
        obj = json.loads(data, parse_int=_json_int, parse_float=_json_float,
                         parse_constant=_json_constant)  # fmt: skip
    except WireError:
        raise
    except (ValueError, UnicodeDecodeError, RecursionError) as e:
        raise WireError("not_json", str(e)[:120]) from None
    if not isinstance(obj, dict):
        raise WireError("bad_type", "JSON message is not an object")
    try:
        _json_strings(obj)
    except RecursionError:
        raise WireError("not_json", "nested too deeply") from None
    return obj


def peek_version(data: bytes) -> int | None:
    """The version of a weights message without checking its arrays (for monitors)."""
    try:
        obj = _unpack(data, "weights")
        return _uint(obj, "version")
    except WireError:
        return None


# --- control messages: every field checked, as for data --------------------------------------


def _learner_id(obj: dict[str, Any]) -> str:
    learner = _get(obj, "learner", str)
    if not valid_name(learner):
        raise WireError("bad_value", "learner must match [A-Za-z0-9_.-]{1,64}")
    return learner


def _counter(obj: dict[str, Any]) -> int:
    counter = _get(obj, "counter", int)
    if not 1 <= counter < 1 << 62:
        raise WireError("bad_value", f"counter = {counter}")
    return int(counter)


def encode_credit(learner: str, counter: int, workers: dict[str, list[int]]) -> bytes:
    """A credit grant: the learner's incarnation and its grant counter (+1 per grant) under
    the signature, so a captured grant replayed later is not newer than the last one taken."""
    return encode_json({"learner": learner, "counter": counter, "workers": workers})


def decode_credit_grant(data: bytes, worker: str) -> tuple[str, int, tuple[int, int] | None]:
    """(learner, counter, (epoch, limit) for `worker` or None when it is not named)."""
    obj = decode_json(data, MAX_CREDIT_BYTES)
    learner, mine = _credit_of(obj, worker)
    return learner, _counter(obj), mine


def decode_credit(data: bytes, worker: str) -> tuple[str, tuple[int, int] | None]:
    """(learner, (epoch, limit) for `worker` or None when it is not named)."""
    return _credit_of(decode_json(data, MAX_CREDIT_BYTES), worker)


def _credit_of(obj: dict[str, Any], worker: str) -> tuple[str, tuple[int, int] | None]:
    learner = _learner_id(obj)
    workers = _get(obj, "workers", dict)
    mine = workers.get(worker)
    if mine is None:
        return learner, None
    if not (isinstance(mine, list) and len(mine) == 2 and all(_is_number(x, int) for x in mine)):
        raise WireError("bad_type", f"workers.{worker} must be [epoch, limit]")
    epoch, limit = int(mine[0]), int(mine[1])
    if not (0 <= epoch < 1 << 62 and 0 <= limit < 1 << 62):
        raise WireError("bad_value", f"workers.{worker} = {mine}")
    return learner, (epoch, limit)


def decode_stop(data: bytes) -> tuple[str, str]:
    """(learner, reason) of a ctl/stop message."""
    obj = decode_json(data, MAX_CTL_BYTES)
    reason = _get(obj, "reason", str)
    return _learner_id(obj), reason[:200]


def decode_scale(data: bytes) -> int:
    obj = decode_json(data, MAX_CTL_BYTES)
    n = _get(obj, "workers", int)
    if not 0 <= n <= 256:
        raise WireError("bad_value", f"workers = {n}, expected 0..256")
    return int(n)


@dataclass
class ScaleRequest:
    workers: int
    request: str  # echoed in the launcher's answer on ctl/scale_ack
    sender: str  # the asking process's incarnation (runtime.incarnation: its start time first)
    counter: int  # +1 per request of that sender: a replay is not newer


def encode_scale(m: ScaleRequest) -> bytes:
    return encode_json({"workers": m.workers, "request": m.request, "sender": m.sender,
                        "counter": m.counter})  # fmt: skip


def decode_scale_request(data: bytes) -> ScaleRequest:
    """A ctl/scale request with its sender and counter, every field checked."""
    obj = decode_json(data, MAX_CTL_BYTES)
    n = decode_scale(data)
    request, sender = _get(obj, "request", str), _get(obj, "sender", str)
    if not valid_name(request) or not valid_name(sender):
        raise WireError("bad_value", "request and sender must match [A-Za-z0-9_.-]{1,64}")
    return ScaleRequest(n, request, sender, _counter(obj))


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
    return _pack({"schema": SCHEMA, "kind": "hello", "worker": m.worker,
                  "incarnation": m.incarnation, "learner": m.learner, "counter": m.counter,
                  "most": m.most})  # fmt: skip


def decode_hello(data: bytes) -> HelloMsg:
    obj = _unpack(data, "hello", MAX_CTL_BYTES)
    worker, inc, learner = (_get(obj, k, str) for k in ("worker", "incarnation", "learner"))
    if not all(valid_name(n) for n in (worker, inc, learner)):
        raise WireError("bad_value", "worker, incarnation and learner must be names")
    most = _uint(obj, "most")
    if most > MAX_TRANSITIONS:
        raise WireError("bad_value", f"most = {most}")
    return HelloMsg(worker, inc, learner, _counter(obj), most)


# What a header check looks at before any signature is computed: the message's first bytes.
PEEK_BYTES = 256
_MAP_HEADERS = frozenset([*range(0x80, 0x90), 0xDE, 0xDF])
_ARRAY_HEADERS = frozenset([*range(0x90, 0xA0), 0xDC, 0xDD])


def _not_a_map(data: bytes) -> tuple[str, str]:
    """Why a message that does not start as a map is refused: bad_type for one msgpack value
    of another type, not_msgpack for bytes that are none (as the full decode says)."""
    if data[0] in _ARRAY_HEADERS:
        return "bad_type", "message is an array, not a map"
    if len(data) <= PEEK_BYTES:
        try:
            value = msgpack.unpackb(data, raw=False)
        except Exception:  # msgpack raises several unrelated types
            return "not_msgpack", "not one msgpack value"
        return "bad_type", f"message is {type(value).__name__}, not a map"
    return "not_msgpack", "not a msgpack map"


def peek_header(data: bytes, max_bytes: int, kinds: tuple[str, ...]) -> str:
    """The size and the leading `schema` and `kind` of a msgpack message, checked on its first
    PEEK_BYTES without decoding the rest: cheap enough to run before the signature, which
    costs ~1 ms per MB. Returns the kind ("" when the leading fields do not say; the full
    decode then judges); WireError for a message too large, not a msgpack map, or of another
    schema or kind."""
    if len(data) > max_bytes:
        raise WireError("too_large", f"{len(data)} bytes > {max_bytes}")
    if not data:
        raise WireError("not_msgpack", "empty")
    if data[0] not in _MAP_HEADERS:  # by the reason the full decode would give
        raise WireError(*_not_a_map(data))
    # No length limits of its own: a long value cut off by the peek is OutOfData, and the full
    # decode, behind the signature, judges lengths (and says why by the same reasons).
    unpacker = msgpack.Unpacker(
        raw=False, strict_map_key=True, max_buffer_size=PEEK_BYTES, max_bin_len=max_bytes,
        max_str_len=max_bytes, max_array_len=max_bytes, max_map_len=max_bytes,
        max_ext_len=max_bytes,
    )  # fmt: skip
    unpacker.feed(data[:PEEK_BYTES])
    fields: dict[str, Any] = {}
    try:
        for _ in range(min(unpacker.read_map_header(), 16)):
            key = unpacker.unpack()
            value = unpacker.unpack()
            if key in ("schema", "kind"):
                fields[key] = value
                if len(fields) == 2:
                    break
    except msgpack.OutOfData:
        pass
    except Exception as e:  # msgpack raises several unrelated types
        raise WireError("not_msgpack", str(e)[:120]) from None
    if "schema" in fields and fields["schema"] != SCHEMA:
        raise WireError("bad_schema", f"schema {fields['schema']!r}, expected {SCHEMA}")
    if "kind" in fields and fields["kind"] not in kinds:
        raise WireError("bad_kind", f"kind {str(fields['kind'])[:40]!r}, expected one of {kinds}")
    return str(fields.get("kind", ""))


# What a status reply must hold, with the types its readers (monitor, marl up) rely on.
_STATUS_FIELDS: dict[str, Any] = {
    "run": str, "state": str, "version": int, "updates": int, "transitions": int,
    "replay_size": int, "samples_per_insert": (int, float),
    "target_samples_per_insert": (int, float), "updates_per_s": (int, float),
    "transitions_per_s": (int, float), "episodes": int, "workers": dict, "rejected": dict,
    "elapsed_s": (int, float), "env": str, "learner": str,
}  # fmt: skip
_STATUS_WORKER: dict[str, Any] = {
    "alive": bool,
    "transitions": int,
    "last_seq": int,
    "gaps": int,
    "lag": (int, float),
}


def decode_status(data: bytes) -> dict[str, Any]:
    """A learner status reply, checked field by field: a rogue reply is a WireError."""
    obj = decode_json(data, 1 << 22)
    for key, typ in _STATUS_FIELDS.items():
        _get(obj, key, typ)
    for name, w in obj["workers"].items():
        if not isinstance(w, dict):
            raise WireError("bad_type", f"workers.{name} is not an object")
        for key, typ in _STATUS_WORKER.items():
            _get(w, key, typ)
    if not all(_is_number(v, int) for v in obj["rejected"].values()):
        raise WireError("bad_type", "rejected counts must be integers")
    for key in ("return_recent", "teams", "rollouts"):
        if key in obj and not isinstance(obj[key], dict):
            raise WireError("bad_type", f"{key} is not an object")
    recent = [*obj.get("return_recent", {}).values(), obj.get("return_recent_total")]
    if not all(r is None or _is_number(r, int | float) for r in recent):
        raise WireError("bad_type", "returns must be numbers or null")
    for name, team in obj.get("teams", {}).items():
        if not (isinstance(team, dict) and isinstance(team.get("kind"), str)
                and isinstance(team.get("agents"), list)):  # fmt: skip
            raise WireError("bad_type", f"teams.{name} must hold kind and agents")
    return obj


# --- signing: weights and control come from the run's learner -----------------------------------

SECRET_ENV = "MARL_RUN_SECRET"
SECRET_FILE_ENV = "MARL_RUN_SECRET_FILE"
TAG_BYTES = 32


class Signer:
    """HMAC-SHA256 over key and payload with the run secret, sent as the Zenoh attachment.

    Every process of a run holds the secret (the launcher makes one per run; by hand, pass
    MARL_RUN_SECRET or MARL_RUN_SECRET_FILE). The key is in the tag so a credit message
    cannot be replayed as a stop. Without a secret nothing is signed or checked: then only the
    router's access control (deploy/zenoh) stands between a client and the run."""

    def __init__(self, secret: bytes | None):
        self.secret = secret

    @property
    def enabled(self) -> bool:
        return self.secret is not None

    def tag(self, key: str, payload: bytes) -> bytes | None:
        if self.secret is None:
            return None
        return hmac.new(self.secret, key.encode() + b"\0" + payload, hashlib.sha256).digest()

    def check(self, key: str, payload: bytes, tag: bytes | None) -> None:
        """WireError("bad_signature") unless `tag` signs key and payload (no-op unsigned)."""
        if self.secret is None:
            return
        if tag is None:
            raise WireError("bad_signature", f"unsigned message on {key}")
        want = self.tag(key, payload)
        if want is None or not hmac.compare_digest(want, tag):
            raise WireError("bad_signature", f"wrong signature on {key}")


# --- freshness: signed control is not taken twice ----------------------------------------------


def incarnation_time(ident: str) -> int | None:
    """When the process of an incarnation id started, in ns since the epoch (the id's leading
    number, runtime.incarnation), or None for an id that does not start with one."""
    head = ident.split("-", 1)[0]
    return int(head) if head.isdigit() and len(head) <= 20 else None


class Freshness:
    """The last counter taken from each sender of signed control (a learner's credit grants,
    `marl scale` processes): a message whose counter is not above it is `replayed`, one from a
    sender that started before `since_ns` is `stale` (a capture from before the receiver
    started). Only messages whose signature checked get here, so no client can fill it; the
    oldest of more than `most` senders is forgotten."""

    def __init__(self, since_ns: int = 0, most: int = 4096):
        self.since_ns = since_ns
        self.most = most
        self.last: dict[str, int] = {}

    def admit(self, sender: str, counter: int) -> str:
        """ "" and remember the counter when the message is fresh, else why it is not."""
        if sender in self.last:
            if counter <= self.last[sender]:
                return "replayed"
        elif self.since_ns:
            started = incarnation_time(sender)
            if started is None or started < self.since_ns:
                return "stale"
        self.last.pop(sender, None)  # re-inserted last: the most recent sender is kept longest
        self.last[sender] = counter
        while len(self.last) > self.most:
            del self.last[next(iter(self.last))]
        return ""
