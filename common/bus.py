"""Zenoh: opening sessions from config, the key-expression layout, QoS per topic kind.

The only module that imports zenoh. Transitions travel reliable with BLOCK congestion control
(the default, DROP, loses data silently): a full learner slows its workers down, by design.
What the learner broadcasts (weights, credit, stop, metrics) goes with DROP instead: with
BLOCK one stopped or partitioned subscriber filled its queue in the router and then blocked
the learner's puts, its status replies and every other worker's weights (measured: puts stuck
for minutes, status unanswered; with DROP the worst put took 23 ms). Each of those messages
is latest-wins and re-sent (weights every few seconds and on the queryable, credit every
second), so one dropped for a stalled peer costs nothing. Same-host shared memory is off: that
path can drop a message silently too (see deploy/zenoh/router.json5).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

PREFIX = "marl"
# A receiver paused longer than this (checkpoint, GC) gets its link closed by the router and
# loses what was queued for it; zenoh's 5 s default is too short for a learner.
BLOCK_WAIT_US = 60_000_000
# Zenoh's own limit on one message (default 1 GiB): a little above the decoders' limit, so an
# oversized message is refused by the link that carries it before anyone buffers it.
MAX_MESSAGE_BYTES = 80 * 1024 * 1024


class BusError(RuntimeError):
    """The bus could not be reached or configured; the message says what to check."""


@dataclass(frozen=True)
class Keys:
    """Run-scoped key expressions. Versions and sequence numbers live in messages, not keys."""

    run: str
    prefix: str = PREFIX

    def _k(self, *parts: str) -> str:
        return "/".join((self.prefix, self.run, *parts))

    def transitions(self, worker: str) -> str:
        return self._k("transitions", worker)

    @property
    def all_transitions(self) -> str:
        return self._k("transitions", "*")

    @property
    def weights(self) -> str:
        return self._k("weights")

    @property
    def status(self) -> str:
        return self._k("learner", "status")

    def metrics(self, component: str) -> str:
        return self._k("metrics", component)

    @property
    def all_metrics(self) -> str:
        return self._k("metrics", "**")

    def alive(self, role: str, ident: str) -> str:
        return self._k("alive", role, ident)

    def alive_role(self, role: str) -> str:
        return self._k("alive", role, "*")

    @property
    def all_alive(self) -> str:
        return self._k("alive", "**")

    def ctl(self, name: str) -> str:
        return self._k("ctl", name)

    @property
    def everything(self) -> str:
        return self._k("**")

    def topic_of(self, key: str) -> str:
        """The topic kind of a concrete key: transitions, weights, metrics, ctl, ..."""
        parts = key.split("/")
        return parts[2] if len(parts) > 2 else key


def _base_config(config_file: str | None) -> zenoh.Config:
    if not config_file:
        return zenoh.Config()
    try:
        return zenoh.Config.from_file(config_file)
    except Exception as e:
        raise BusError(f"zenoh config {config_file}: {e}") from None


def _insert(cfg: zenoh.Config, key: str, value: Any) -> None:
    cfg.insert_json5(key, json.dumps(value))


def router_config(listen: list[str], config_file: str | None = None) -> zenoh.Config:
    cfg = _base_config(config_file)
    _insert(cfg, "mode", "router")
    if listen:
        _insert(cfg, "listen/endpoints", listen)
    if not config_file:
        _insert(cfg, "scouting/multicast/enabled", False)
        _insert(cfg, "adminspace/enabled", True)
        _insert(
            cfg, "transport/link/tx/queue/congestion_control/block/wait_before_close", BLOCK_WAIT_US
        )
        _insert(cfg, "transport/shared_memory/enabled", False)
    _insert(cfg, "transport/link/rx/max_message_size", MAX_MESSAGE_BYTES)  # also over a file's
    return cfg


def client_config(connect: list[str], config_file: str | None = None) -> zenoh.Config:
    cfg = _base_config(config_file)
    _insert(cfg, "mode", "client")
    _insert(cfg, "connect/endpoints", connect)
    _insert(cfg, "scouting/multicast/enabled", False)
    _insert(
        cfg, "transport/link/tx/queue/congestion_control/block/wait_before_close", BLOCK_WAIT_US
    )
    _insert(cfg, "transport/shared_memory/enabled", False)  # see deploy/zenoh/router.json5
    _insert(cfg, "transport/link/rx/max_message_size", MAX_MESSAGE_BYTES)
    return cfg


def open_router(listen: list[str], config_file: str | None = None) -> zenoh.Session:
    try:
        return zenoh.open(router_config(listen, config_file))
    except BusError:
        raise
    except Exception as e:
        raise BusError(f"cannot start a router on {listen}: {e}") from None


@dataclass(frozen=True)
class Link:
    """How a client process reaches the bus."""

    connect: tuple[str, ...]
    """Router endpoints, e.g. ("tcp/127.0.0.1:7447",)."""
    zenoh_config: str | None = None
    """A Zenoh client config file (credentials, TLS); mode and endpoints are set on top."""
    wait_s: float = 30.0
    """How long to keep trying to reach a router before giving up."""


def open_client(link: Link) -> zenoh.Session:
    """A client session; retries with backoff for `link.wait_s` so processes may start before
    the router (a client that cannot reach a router otherwise fails at once)."""
    last_error: Exception | None = None
    deadline = time.monotonic() + link.wait_s
    delay = 0.1
    while True:
        try:
            return zenoh.open(client_config(list(link.connect), link.zenoh_config))
        except BusError:
            raise
        except Exception as e:
            last_error = e
        if time.monotonic() + delay > deadline:
            hint = "is `marl router` running there?"
            if link.zenoh_config:  # a refused login looks the same as no router
                hint += f" Are the credentials in {link.zenoh_config} right?"
            raise BusError(
                f"cannot reach a Zenoh router at {', '.join(link.connect)} within "
                f"{link.wait_s:.0f} s ({_without_source(last_error)}); {hint}"
            )
        time.sleep(delay)
        delay = min(delay * 2, 2.0)


def _without_source(error: Exception | None) -> str:
    """Zenoh's error text without the Rust source location it ends with (`at .../x.rs:447.`),
    which says nothing to a user."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(error)).strip()


def data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Transitions and weights: reliable and BLOCK, so nothing is dropped on congestion."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        priority=zenoh.Priority.DATA,
    )


def broadcast_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Weights: reliable but DROP, so a stalled subscriber never blocks the learner (see the
    module docstring); the latest weights are re-sent and served, so a drop is harmless."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.DROP,
        reliability=zenoh.Reliability.RELIABLE,
        priority=zenoh.Priority.DATA,
    )


def control_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Control: reliable, express (not batched), above data, and DROP like the weights: credit
    is re-sent every second, and no stalled worker may block the learner's loop."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.DROP,
        reliability=zenoh.Reliability.RELIABLE,
        priority=zenoh.Priority.INTERACTIVE_HIGH,
        express=True,
    )


def request_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A one-shot request from a command-line client (`marl scale`): BLOCK, since nothing else
    waits on this session and a dropped request would be silently lost."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        priority=zenoh.Priority.INTERACTIVE_HIGH,
        express=True,
    )


def metrics_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Metrics: best-effort by nature; DROP so a stopped monitor stalls no one."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.DROP,
        reliability=zenoh.Reliability.RELIABLE,
        encoding=zenoh.Encoding.APPLICATION_JSON,
    )


def put(publisher: zenoh.Publisher, data: bytes, tag: bytes | None = None) -> None:
    """Put with an optional signature (signing.Signer) as the attachment."""
    if tag is None:
        publisher.put(data)
    else:
        publisher.put(data, attachment=tag)


def payload(sample: Any) -> bytes:
    return bytes(sample.payload.to_bytes())


def attachment(sample: Any) -> bytes | None:
    att = sample.attachment
    return None if att is None else bytes(att.to_bytes())


def subscribe(session: zenoh.Session, key: str, fn: Callable[[str, bytes], None]) -> Any:
    """Callback subscriber: fn(key, payload). Callbacks must be quick (decode or enqueue)."""
    return session.declare_subscriber(key, lambda s: fn(str(s.key_expr), payload(s)))


def subscribe_signed(
    session: zenoh.Session, key: str, fn: Callable[[str, bytes, bytes | None], None]
) -> Any:
    """Callback subscriber: fn(key, payload, attachment) (the signature, if any)."""
    return session.declare_subscriber(key, lambda s: fn(str(s.key_expr), payload(s), attachment(s)))


def subscribe_bounded(
    session: zenoh.Session,
    key: str,
    fn: Callable[[str, bytes, bytes | None], None],
    max_bytes: int,
    on_oversize: Callable[[str, int], None],
) -> Any:
    """subscribe_signed, but a sample over `max_bytes` goes to on_oversize(key, size) without
    its payload being copied: a flood of large junk costs the callback thread nothing but
    the length check (Zenoh itself holds each message only until the callback returns)."""

    def cb(s: Any) -> None:
        n = len(s.payload)
        if n > max_bytes:
            on_oversize(str(s.key_expr), n)
        else:
            fn(str(s.key_expr), payload(s), attachment(s))

    return session.declare_subscriber(key, cb)


def serve(
    session: zenoh.Session,
    key: str,
    fn: Callable[[], bytes | None],
    sign: Callable[[str, bytes], bytes | None] | None = None,
) -> Any:
    """A queryable answering every get with fn()'s bytes (nothing when it returns None),
    signed by `sign(key, data)` when given."""

    def on_query(query: Any) -> None:
        data = fn()
        if data is not None:
            tag = sign(key, data) if sign else None
            if tag is None:
                query.reply(key, data)
            else:
                query.reply(key, data, attachment=tag)

    return session.declare_queryable(key, on_query)


def query_signed(
    session: zenoh.Session, key: str, timeout_s: float = 2.0
) -> list[tuple[str, bytes, bytes | None]]:
    """Every ok reply to a get on `key` within the timeout, with its attachment. Without
    consolidation: by default a get keeps one reply per key, so a rogue replier hid the real
    status (or weights) in 12 of 20 gets measured here."""
    out = []
    for reply in session.get(key, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is not None:
            out.append((str(reply.ok.key_expr), payload(reply.ok), attachment(reply.ok)))
    return out


def query(session: zenoh.Session, key: str, timeout_s: float = 2.0) -> list[tuple[str, bytes]]:
    """Every ok reply to a get on `key` within the timeout."""
    return [(k, data) for k, data, _ in query_signed(session, key, timeout_s)]


def flush(session: zenoh.Session, key: str, timeout_s: float = 2.0) -> bool:
    """Waits until what this session put at priority DATA before now has left it: a get on
    `key` (a queryable on the receiving side) at the same priority, whose answer comes back
    only after the puts queued ahead of it went out. Closing a session drops what its queues
    still hold, so a process calls this after its last put and before closing. False if no
    answer came within the timeout (nothing serves `key`, or the link is gone)."""
    replies = session.get(
        key,
        timeout=timeout_s,
        priority=zenoh.Priority.DATA,
        congestion_control=zenoh.CongestionControl.BLOCK,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    return any(reply.ok is not None for reply in replies)


def declare_token(session: zenoh.Session, key: str) -> Any:
    return session.liveliness().declare_token(key)


def watch_alive(session: zenoh.Session, key: str, on_change: Callable[[str, bool], None]) -> Any:
    """fn(key, alive) for every token matching key, including those already present."""

    def cb(sample: Any) -> None:
        on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(key, cb, history=True)


def alive_now(session: zenoh.Session, key: str, timeout_s: float = 2.0) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout_s) if r.ok]
