"""JSON on the bus (metrics, status, control) and the control messages: credit grants, stop,
scale requests, status replies. JSON so any Zenoh client can read them; every decoded number is
finite and in range and every string short, so whoever formats them cannot fail on what a client
sent."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from marl_zenoh.codec import WireError, get_counter, get_field, get_name, is_number, valid_name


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


# --- control messages: every field checked, as for data --------------------------------------


def encode_credit(
    learner: str, counter: int, workers: dict[str, list[int]], refusing: str = ""
) -> bytes:
    """A credit grant: the learner's incarnation and its grant counter (+1 per grant) under
    the signature, so a captured grant replayed later is not newer than the last one taken;
    `refusing`: why every batch the learner was sent lately was refused (workers log it)."""
    obj: dict[str, Any] = {"learner": learner, "counter": counter, "workers": workers}
    if refusing:
        obj["refusing"] = refusing[:MAX_JSON_STR]
    return encode_json(obj)


class Grant(NamedTuple):
    learner: str
    counter: int
    mine: tuple[int, int] | None
    """(epoch, limit) of the worker that decoded it, None when it is not named."""
    refusing: str = ""


def decode_credit_grant(data: bytes, worker: str) -> Grant:
    obj = decode_json(data, MAX_CREDIT_BYTES)
    learner, mine = _credit_of(obj, worker)
    refusing = obj.get("refusing", "")
    if not isinstance(refusing, str):
        raise WireError("bad_type", "refusing must be a string")
    return Grant(learner, get_counter(obj), mine, refusing)


def decode_credit(data: bytes, worker: str) -> tuple[str, tuple[int, int] | None]:
    """(learner, (epoch, limit) for `worker` or None when it is not named)."""
    return _credit_of(decode_json(data, MAX_CREDIT_BYTES), worker)


def _credit_of(obj: dict[str, Any], worker: str) -> tuple[str, tuple[int, int] | None]:
    learner = get_name(obj, "learner")
    workers = get_field(obj, "workers", dict)
    mine = workers.get(worker)
    if mine is None:
        return learner, None
    if not (isinstance(mine, list) and len(mine) == 2 and all(is_number(x, int) for x in mine)):
        raise WireError("bad_type", f"workers.{worker} must be [epoch, limit]")
    epoch, limit = int(mine[0]), int(mine[1])
    if not (0 <= epoch < 1 << 62 and 0 <= limit < 1 << 62):
        raise WireError("bad_value", f"workers.{worker} = {mine}")
    return learner, (epoch, limit)


def decode_stop(data: bytes) -> tuple[str, str]:
    """(learner, reason) of a ctl/stop message."""
    obj = decode_json(data, MAX_CTL_BYTES)
    reason = get_field(obj, "reason", str)
    return get_name(obj, "learner"), reason[:200]


def decode_scale(data: bytes) -> int:
    obj = decode_json(data, MAX_CTL_BYTES)
    n = get_field(obj, "workers", int)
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
    request, sender = get_field(obj, "request", str), get_field(obj, "sender", str)
    if not valid_name(request) or not valid_name(sender):
        raise WireError("bad_value", "request and sender must match [A-Za-z0-9_.-]{1,64}")
    return ScaleRequest(n, request, sender, get_counter(obj))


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
        get_field(obj, key, typ)
    for name, w in obj["workers"].items():
        if not isinstance(w, dict):
            raise WireError("bad_type", f"workers.{name} is not an object")
        for key, typ in _STATUS_WORKER.items():
            get_field(w, key, typ)
    if not all(is_number(v, int) for v in obj["rejected"].values()):
        raise WireError("bad_type", "rejected counts must be integers")
    for key in ("return_recent", "teams", "rollouts"):
        if key in obj and not isinstance(obj[key], dict):
            raise WireError("bad_type", f"{key} is not an object")
    recent = [*obj.get("return_recent", {}).values(), obj.get("return_recent_total")]
    if not all(r is None or is_number(r, int | float) for r in recent):
        raise WireError("bad_type", "returns must be numbers or null")
    for name, team in obj.get("teams", {}).items():
        if not (isinstance(team, dict) and isinstance(team.get("kind"), str)
                and isinstance(team.get("agents"), list)):  # fmt: skip
            raise WireError("bad_type", f"teams.{name} must hold kind and agents")
    return obj
