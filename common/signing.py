"""Signing and freshness: weights and control come from the run's learner (or its operator),
and signed control is not taken twice."""

from __future__ import annotations

import hashlib
import hmac

from marl_zenoh.codec import WireError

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
