"""msgpack primitives every decoder shares: the error each refusal raises (with a short `reason`
the receiver counts by), bounded unpacking (bytes, objects, lengths), typed field getters, and
the header peek that runs before any signature is computed. No pickle anywhere."""

from __future__ import annotations

import re
from typing import Any

import msgpack
import numpy as np

SCHEMA = 2
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_TRANSITIONS = 65_536  # per message
# Decoding allocates a Python object per msgpack object: 4 MiB of nested empty arrays became
# 280 MB. A legitimate message holds a few objects per agent and per finished episode, so the
# count is bounded before anything is decoded (a header walk, no allocation).
MAX_OBJECTS = 1 << 17
MAX_MAP_LEN = 1 << 12  # the most keys of one msgpack map (a member's parameters)
_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


class WireError(ValueError):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
        # A transitions message refused after its envelope was read: who sent how many under
        # which credit, so the receiver can book the refused rows against the grant.
        self.sent: Any = None  # wire.Sent


def valid_name(name: str) -> bool:
    """Worker ids and run names: safe in key expressions and file names."""
    return bool(_NAME.match(name))


def pack(obj: dict[str, Any]) -> bytes:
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


def unpack(data: bytes, kind: str, max_bytes: int = MAX_MESSAGE_BYTES) -> dict[str, Any]:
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


def get_field(obj: dict[str, Any], key: str, typ: type | tuple[type, ...]) -> Any:
    if key not in obj:
        raise WireError("missing_field", key)
    value = obj[key]
    if not isinstance(value, typ) or (isinstance(value, bool) and typ is int):
        raise WireError("bad_type", f"{key} is {type(value).__name__}")
    return value


def is_number(value: Any, typ: Any) -> bool:
    return isinstance(value, typ) and not isinstance(value, bool)


def get_uint(obj: dict[str, Any], key: str) -> int:
    value = get_field(obj, key, int)
    if value < 0 or value >= 1 << 62:
        raise WireError("bad_value", f"{key} = {value}")
    return int(value)


def array(raw: Any, key: str, dtype: str, shape: tuple[int, ...], finite: bool) -> np.ndarray:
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


def get_name(obj: dict[str, Any], key: str) -> str:
    """A field holding a name (valid_name): a worker, learner or incarnation id."""
    value = get_field(obj, key, str)
    if not valid_name(value):
        raise WireError("bad_value", f"{key} must match [A-Za-z0-9_.-]{{1,64}}")
    return str(value)


def get_counter(obj: dict[str, Any]) -> int:
    """A sender's message counter (+1 per message): what freshness compares."""
    counter = get_field(obj, "counter", int)
    if not 1 <= counter < 1 << 62:
        raise WireError("bad_value", f"counter = {counter}")
    return int(counter)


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
