"""What a worker or evaluator takes in from the learner: weights, credit and ctl/stop, each
through its topic's receive pipeline, and whom to trust for them (the learner whose weights
it loaded)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

from marl_zenoh import bus, codec, control, receive, signing, wire
from marl_zenoh.receive import Receiver, Topic
from marl_zenoh.rollout import JointPolicy
from marl_zenoh.roster import digest
from marl_zenoh.services.runtime import StopFlag, log
from marl_zenoh.specs import EnvSpec

REFUSING_LOG_S = 60.0  # how often a worker repeats that the learner refuses what it is sent


class Trust:
    """Which learner this process follows: the one whose weights it loaded. Another learner's
    weights are taken only once that one's liveliness token is gone (a restart), never while it
    lives (a second learner, or a forger). With a run secret every message must be signed."""

    def __init__(self, signer: signing.Signer):
        self.signer = signer
        self.lock = threading.Lock()
        self.learner = ""  # incarnation of the learner whose weights we hold
        self.live: set[str] = set()  # learner tokens seen alive
        self.on_gone: list[Callable[[str], None]] = []  # called with a learner whose token went

    def on_alive(self, key: str, alive: bool) -> None:
        learner = key.rsplit("/", 1)[-1]
        with self.lock:
            (self.live.add if alive else self.live.discard)(learner)
        if not alive:
            for hook in self.on_gone:
                hook(learner)

    def may_switch_to(self, learner: str) -> bool:
        with self.lock:
            return learner == self.learner or not self.learner or self.learner not in self.live

    def live_learner(self) -> str:
        """The learner whose weights we hold, if its token is alive; else ""."""
        with self.lock:
            return self.learner if self.learner in self.live else ""

    def follows(self, learner: str) -> bool:
        """Whether control from `learner` counts: the learner we follow, or before any weights
        a learner whose token is alive."""
        with self.lock:
            return learner == self.learner if self.learner else learner in self.live


class WeightsInbox:
    """Holds the newest weights message seen (subscription or query), taken through the
    receive pipeline on take(): latest wins, and what is superseded is never decoded."""

    def __init__(self, spec: EnvSpec, policy: JointPolicy, trust: Trust):
        digest_, shapes = digest(spec, policy.teams), policy.shapes()
        self.trust = trust
        self.lock = threading.Lock()
        self.latest: tuple[str, bytes, bytes | None] | None = None
        self.arrived = threading.Event()
        self.received = Receiver(
            Topic(
                "weights message",
                codec.MAX_MESSAGE_BYTES,
                lambda data: wire.decode_weights(data, digest_, shapes),
                ("weights",),
            ),
            trust.signer,
            self._judge,
            on_refused=self._refused,
        )
        self.refused = self.received.refused
        self.mismatch = ""
        self._current = -1
        self._taken: wire.WeightsMsg | None = None

    @property
    def learner(self) -> str:
        return self.trust.learner

    def offer(self, key: str, data: bytes, tag: bytes | None = None) -> None:
        with self.lock:
            if self.latest is not None:
                self.received.count("superseded")  # latest wins; never decoded
            self.latest = (key, data, tag)
        self.arrived.set()

    def _refused(self, key: str, data: bytes, e: codec.WireError, admitted: bool) -> None:
        if e.reason == "spec_mismatch":
            self.mismatch = e.detail

    def _judge(self, key: str, msg: wire.WeightsMsg) -> str:
        if msg.learner == self.learner and msg.version <= self._current:
            return "duplicate"  # the periodic re-send of what we hold
        if not self.trust.may_switch_to(msg.learner):
            raise codec.WireError(
                "other_learner", f"weights of {msg.learner} while {self.learner} lives"
            )
        if msg.learner != self.learner and self.learner:
            log.info("learner %s replaces %s (gone)", msg.learner, self.learner)
        with self.trust.lock:
            self.trust.learner = msg.learner
        self._taken = msg
        return "accepted"

    def take(self, current: int) -> wire.WeightsMsg | None:
        """The newest weights if they are news: a higher version, or a new learner."""
        with self.lock:
            item, self.latest = self.latest, None
            self.arrived.clear()
        if item is None:
            return None
        self._current, self._taken = current, None
        self.received(*item)
        return self._taken


class Credit:
    """This worker's credit from the learner: how many transitions it may have sent."""

    def __init__(self, worker: str, trust: Trust):
        self.worker = worker
        self.trust = trust
        self.cond = threading.Condition()
        self.epoch: tuple[str, int] = ("", 0)
        self.limit = 0
        self.sent = 0  # in the current epoch
        # Per learner, the last grant counter taken: a captured grant sent again is refused.
        self.received = Receiver(
            Topic(
                "credit message",
                control.MAX_CREDIT_BYTES,
                lambda data: control.decode_credit_grant(data, worker),
                fresh=lambda g: (g.learner, g.counter),
            ),
            trust.signer,
            self._take,
        )
        self.refused = self.received.refused
        # Credit came signed while this worker has no secret: the learner refuses everything it
        # sends (bad_signature), so waiting for credit waits forever.
        self.no_secret_for_signed_run = False
        self.refusing = ""  # what the learner says it refuses, as its last grant said
        self.refusing_logged = -math.inf
        trust.on_gone.append(self.void)

    def _signed_run(self) -> None:
        with self.cond:
            first, self.no_secret_for_signed_run = not self.no_secret_for_signed_run, True
        if first:
            log.error(
                "the learner signs its messages but this worker has no run secret: its "
                "transitions are refused (bad_signature); give it the run's secret (%s=FILE as "
                "`marl up` printed, <run-dir>/run.secret, or %s)",
                signing.SECRET_FILE_ENV,
                signing.SECRET_ENV,
            )

    def void(self, learner: str) -> None:
        """The learner's token went (it died, or the link to the router did): its credit buys
        nothing more until it grants again (it re-sends every second), so a dead learner's
        credit is not spent at its successor."""
        with self.cond:
            if self.epoch[0] == learner:
                self.limit = self.sent

    def offer(self, key: str, data: bytes, tag: bytes | None = None) -> None:
        if tag is not None and not self.trust.signer.enabled:
            self._signed_run()
        self.received(key, data, tag)

    def _take(self, key: str, grant: control.Grant) -> str:
        if not self.trust.learner:
            # Not yet acting with any learner's weights (a worker joining a running run hears
            # credit first): nothing to spend it on, nor anyone to prefer; the learner re-sends.
            return "before_weights"
        if grant.learner != self.trust.learner:  # only the learner whose weights we act with
            raise codec.WireError("other_learner", f"credit from {grant.learner}")
        self.refusing = grant.refusing
        if grant.refusing and time.monotonic() - self.refusing_logged > REFUSING_LOG_S:
            log.error("the learner refuses every batch it was sent lately: %s", grant.refusing)
            self.refusing_logged = time.monotonic()
        if grant.mine is None:
            return "not_named"
        epoch, limit = (grant.learner, grant.mine[0]), grant.mine[1]
        with self.cond:
            if epoch != self.epoch:  # a new learner, or it saw us (re)join: count afresh
                self.epoch, self.sent = epoch, 0
            self.limit = limit
            self.cond.notify_all()
        return "accepted"

    def state(self) -> tuple[tuple[str, int], int]:
        """The current epoch, whose credit new transitions spend, and the room left in it."""
        with self.cond:
            return self.epoch, self.limit - self.sent

    def wait(self, need: int, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.limit - self.sent >= need, timeout)

    def spend(self, n: int, epoch: tuple[str, int]) -> None:
        """n transitions sent under `epoch`'s credit: counted if that is still the epoch (a
        batch collected before a new epoch began spent the old one's credit, not the new)."""
        with self.cond:
            if epoch == self.epoch:
                self.sent += n


class StopInbox:
    """ctl/stop, checked: signed (with a secret) and from the learner this process follows."""

    def __init__(self, stop: StopFlag, trust: Trust):
        self.stop = stop
        self.trust = trust
        self.received = Receiver(
            Topic("stop message", control.MAX_CTL_BYTES, control.decode_stop),
            trust.signer,
            self._take,
        )

    def _take(self, key: str, msg: tuple[str, str]) -> None:
        learner, reason = msg
        if not self.trust.follows(learner):
            raise codec.WireError("other_learner", f"stop from {learner}")
        self.stop.set(f"learner stopped: {reason}")


def listen(
    session: Any, keys: bus.Keys, trust: Trust, weights: WeightsInbox, stop_inbox: StopInbox
) -> list[Any]:
    """What workers and the evaluator read: weights, ctl/stop and the learners' tokens. A
    message over its topic's size limit is refused before its payload is even copied."""
    return [
        bus.watch_alive(session, keys.alive_role("learner"), trust.on_alive),
        bus.subscribe_bounded(
            session,
            keys.weights,
            weights.offer,
            weights.received.max_bytes,
            weights.received.oversize,
        ),
        receive.subscribe(session, keys.ctl("stop"), stop_inbox.received),
    ]
