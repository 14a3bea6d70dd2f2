"""The one receive path: every subscriber, in every process, takes a message through the same
pipeline, in this order:

    bounded size -> header -> signature -> decode -> freshness -> books (the topic's handler)

A topic declares what its messages must be (a `Topic`: its size limit, the msgpack kinds its
header may name, whether it is signed, its decoder, where its freshness counter is); the order
of the checks is written here once. Each refusal is counted by its reason (the first of each
reason logged) and nothing is raised past the pipeline: a handler refuses by raising
codec.WireError, and any other exception is counted as `internal`.

The cheap stages (size, header, signature: `admit`) may run on Zenoh's callback thread, so a
stranger's messages are refused before they take any room in a queue; the rest (`take`) runs
where the message is used. `__call__` runs both.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from marl_zenoh import bus
from marl_zenoh.codec import WireError, peek_header
from marl_zenoh.signing import Freshness, Signer

log = logging.getLogger("marl")
T = TypeVar("T")


class OncePerReason:
    """Count events by reason and log the first of each reason only (thread-safe)."""

    def __init__(self, what: str):
        self.what = what
        self.counts: Counter[str] = Counter()
        self.lock = threading.Lock()

    def snapshot(self) -> dict[str, int]:
        with self.lock:
            return dict(self.counts)

    def __call__(self, reason: str, detail: str) -> None:
        with self.lock:
            self.counts[reason] += 1
            first = self.counts[reason] == 1
        if first:
            log.warning(
                "%s refused (%s): %s; further ones are only counted", self.what, reason, detail
            )


@dataclass(frozen=True)
class Topic(Generic[T]):
    """What one topic's messages must be."""

    what: str
    """What a message is, for the log: "credit message"."""
    max_bytes: int
    """The largest message taken; a larger one is refused before its payload is copied."""
    decode: Callable[[bytes], T]
    """Every field checked; WireError on any defect."""
    kinds: tuple[str, ...] = ()
    """msgpack messages: the `kind`s a header may name, peeked before the signature is
    computed (which costs ~1 ms per MB). () for JSON."""
    signed: bool = True
    """Checked against the run secret (no-op in a run without one)."""
    fresh: Callable[[T], tuple[str, int]] | None = None
    """(sender, counter) of a message that must be newer than the sender's last one taken."""


class Receiver(Generic[T]):
    """One topic's pipeline into `handle(key, message)`, which books the message and returns
    its outcome ("" or None: accepted) or refuses it by raising WireError. `on_refused(key,
    data, error, admitted)` sees each refusal, `admitted` when the message had passed size,
    header and signature (e.g. to book a signed batch's refused rows)."""

    def __init__(
        self,
        topic: Topic[T],
        signer: Signer,
        handle: Callable[[str, T], str | None],
        freshness: Freshness | None = None,
        on_refused: Callable[[str, bytes, WireError, bool], None] | None = None,
        refused: OncePerReason | None = None,
    ):
        """`refused`: a counter shared with other receivers (one per topic by default)."""
        self.topic = topic
        self.signer = signer
        self.handle = handle
        self.freshness = freshness if freshness is not None or topic.fresh is None else Freshness()
        self.on_refused = on_refused
        self.refused = refused if refused is not None else OncePerReason(topic.what)
        self.lock = threading.Lock()
        self.outcomes: Counter[str] = Counter()

    @property
    def max_bytes(self) -> int:
        return self.topic.max_bytes

    def count(self, outcome: str) -> None:
        with self.lock:
            self.outcomes[outcome] += 1

    def snapshot(self) -> dict[str, int]:
        """Messages taken, by outcome, and refused, by reason."""
        with self.lock:
            return {**self.outcomes, **self.refused.snapshot()}

    def refuse(self, key: str, data: bytes, error: WireError, admitted: bool = False) -> None:
        self.refused(error.reason, f"{error.detail} (on {key[:120]})")
        if self.on_refused is not None:
            try:
                self.on_refused(key, data, error, admitted)
            except Exception as e:  # the refusal's own books must not raise past the pipeline
                self.refused("internal", f"{type(e).__name__}: {e} (on {key[:120]})")

    def oversize(self, key: str, n: int) -> None:
        """A message refused by its size alone, before its payload was copied."""
        self.refuse(key, b"", WireError("too_large", f"{n} bytes > {self.topic.max_bytes}"))

    def admit(self, key: str, data: bytes, tag: bytes | None) -> bool:
        """The cheap stages: size, header, signature. False (counted) for a refusal."""
        topic = self.topic
        try:
            if len(data) > topic.max_bytes:
                raise WireError("too_large", f"{len(data)} bytes > {topic.max_bytes}")
            if topic.kinds:
                peek_header(data, topic.max_bytes, topic.kinds)
            if topic.signed:
                self.signer.check(key, data, tag)
        except WireError as e:
            self.refuse(key, data, e)
            return False
        except Exception as e:  # no check may raise past the pipeline
            self.refuse(key, data, WireError("internal", f"{type(e).__name__}: {e}"))
            return False
        return True

    def take(self, key: str, data: bytes) -> bool:
        """The rest, for an admitted message: decode, freshness, books. Whether it was taken."""
        topic = self.topic
        try:
            msg = topic.decode(data)
            if topic.fresh is not None and self.freshness is not None:
                sender, counter = topic.fresh(msg)
                why = self.freshness.admit(sender, counter)
                if why:
                    raise WireError(why, f"message {counter} of {sender}, not newer than the last")
            outcome = self.handle(key, msg)
        except WireError as e:
            self.refuse(key, data, e, admitted=True)
            return False
        except Exception as e:
            self.refuse(key, data, WireError("internal", f"{type(e).__name__}: {e}"), admitted=True)
            return False
        self.count(outcome or "accepted")
        return True

    def __call__(self, key: str, data: bytes, tag: bytes | None = None) -> bool:
        return self.admit(key, data, tag) and self.take(key, data)


def subscribe(session: Any, key: str, receiver: Receiver[Any]) -> Any:
    """A subscription whose every message goes through `receiver` on Zenoh's thread (for small
    control messages); one over the topic's size is refused before its payload is copied."""

    def take(k: str, data: bytes, tag: bytes | None) -> None:
        receiver(k, data, tag)

    return bus.subscribe_bounded(session, key, take, receiver.max_bytes, receiver.oversize)


def query(session: Any, key: str, receiver: Receiver[Any], timeout_s: float = 2.0) -> int:
    """A get on `key` whose every reply goes through `receiver`; how many were taken."""
    return sum(receiver(k, data, tag) for k, data, tag in bus.query_signed(session, key, timeout_s))
