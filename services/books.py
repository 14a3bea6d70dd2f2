"""The learner's books of its workers, without a bus: who is there (liveliness tokens, and
the valid signed messages that book an id), each one's credit epochs and what it was granted
and has sent, its sequence numbers and gaps, and the hellos it sent. The learner service feeds
it the messages its receive pipeline decoded and asks it for grants; a message the books
refuse raises codec.WireError, which the pipeline counts. Tests drive it directly."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from marl_zenoh.codec import WireError
from marl_zenoh.config import LearnerConfig
from marl_zenoh.receive import OncePerReason
from marl_zenoh.services.runtime import log
from marl_zenoh.signing import incarnation_time
from marl_zenoh.wire import HelloMsg, Sent, TransitionMsg

MAX_SEQ_JUMP = 4096  # a live worker never skips more; a bigger jump is a forgery or a bug

# Worker ids known from a liveliness token alone: at most learner.max_workers of them, each
# forgotten after this long, never booked nor granted credit until a valid signed message
# (a hello or transitions) comes from it.
TOKEN_EXPIRE_S = 60.0
GONE_EXPIRE_S = 600.0  # a gone worker's books are kept this long, then forgotten

PUBLIC_WORKER_FIELDS = (
    "alive", "transitions", "last_seq", "gaps", "outage_gaps", "messages", "bytes", "env_steps",
    "version", "lag", "limit", "silent", "hellos", "refused",
)  # fmt: skip


@dataclass
class WorkerInfo:
    alive: bool = True  # its token is there (or it just said hello) and it is not silent
    token: bool = True  # its liveliness token exists
    silent: bool = False  # held unused credit without sending for learner.worker_timeout_s
    incarnation: str = ""
    epoch: int = 0  # bumped at each (re)join; the worker restarts its credit count with it
    transitions: int = 0  # received from this id, all incarnations
    credited: int = 0  # received in the current epoch
    limit: int = 0  # credit: transitions this epoch may reach
    stale_room: int = 0  # unused credit of its earlier epochs: what may still be in flight
    foreign_room: int = -1  # what it may send under a predecessor learner's credit (-1: unset)
    last_seq: int = -1
    hello: tuple[str, int] = ("", 0)  # (incarnation, counter) of its last hello taken
    hellos: int = 0  # hellos taken from this id
    refused: int = 0  # transitions it sent, signed, that were refused (booked against credit)
    gaps: int = 0  # messages missing in seq order while it was alive throughout
    outage_gaps: int = 0  # missing across a time it was gone or silent (link cut, stop)
    messages: int = 0
    bytes: int = 0
    env_steps: int = 0
    lag: float = 0.0  # weight versions behind, last batch
    version: int = -1  # newest weight version stamped on its transitions
    most: int = 0  # the most transitions one of its steps yields (it waits with less credit)
    heard: float = 0.0  # monotonic time of its last message, or since it holds enough credit
    gone_at: float = 0.0  # when it was last marked gone (for expiry)
    outage: bool = False  # was gone or silent since its last message

    def public(self) -> dict[str, Any]:
        """What the status query shows of a worker."""
        d = asdict(self)
        return {k: d[k] for k in PUBLIC_WORKER_FIELDS}


class WorkerBooks:
    """Every worker id the learner knows, bounded (learner.max_workers booked, as many bare
    tokens), guarded by `lock` (the liveliness callback and the loop both write)."""

    def __init__(
        self,
        lc: LearnerConfig,
        incarnation: str,
        on_booked: Callable[[str, bool], None] = lambda worker, booked: None,
    ):
        """`on_booked(worker, booked)`: an id was booked, or its books were dropped."""
        self.lc = lc
        self.incarnation = incarnation  # the learner's: credit it granted is charged as its own
        self.on_booked = on_booked
        self.workers: dict[str, WorkerInfo] = {}
        # Worker ids with a liveliness token and no valid message yet -> when the token came.
        self.tokens: dict[str, float] = {}
        self.tokens_swept = 0.0
        self.lock = threading.Lock()
        self.refused_ids = OncePerReason("worker id")

    def token(self, worker: str, alive: bool) -> None:
        """A worker id's liveliness token came or went."""
        with self.lock:
            info = self.workers.get(worker)
            if info is None:  # not booked: remembered, bounded, until a valid message
                if not alive:
                    self.tokens.pop(worker, None)
                elif worker not in self.tokens:
                    if len(self.tokens) >= self.lc.max_workers:
                        self.sweep_tokens()
                    if len(self.tokens) < self.lc.max_workers:
                        self.tokens[worker] = time.monotonic()
                    else:
                        self.refused_ids("too_many_tokens", f"{worker}: {len(self.tokens)} held")
                return
            if alive:
                info.token = True
                if not info.alive:
                    self.join(worker, info, "is back")
            else:
                info.token = False
                if info.alive:
                    self.gone(info)
                    log.info("worker %s left (%d alive)", worker, self.n_alive())

    def sweep_tokens(self) -> None:
        """Forget tokens held past TOKEN_EXPIRE_S (at most once a second: a flood at the cap
        costs one sweep a second, not one per token)."""
        now = time.monotonic()
        if now - self.tokens_swept < 1.0:
            return
        self.tokens_swept = now
        for name in [n for n, t in self.tokens.items() if now - t > TOKEN_EXPIRE_S]:
            del self.tokens[name]

    def book(self, worker: str) -> WorkerInfo | None:
        """Books for a worker id a valid message came from, or None when the table is full.
        Alive at once if its token is known (its process is there)."""
        if not self.make_room():
            return None
        token = self.tokens.pop(worker, None) is not None
        info = WorkerInfo(alive=False, token=token, heard=time.monotonic())
        self.workers[worker] = info
        self.on_booked(worker, True)
        if token:
            self.join(worker, info, "joined")
        return info

    def join(self, worker: str, info: WorkerInfo, how: str) -> None:
        # A join, a return after the lease expired or after silence: a new credit epoch.
        self.retire_credit(info)
        info.alive, info.silent, info.epoch = True, False, info.epoch + 1
        info.credited = info.limit = 0
        info.heard = time.monotonic()
        self.workers[worker] = info
        log.info("worker %s %s (%d alive)", worker, how, self.n_alive())

    def gone(self, info: WorkerInfo) -> None:
        info.alive, info.outage, info.gone_at = False, True, time.monotonic()
        self.retire_credit(info)  # its unused credit goes back to the others

    def retire_credit(self, info: WorkerInfo) -> None:
        """End the epoch's unused credit; what the worker sent under it may still be in flight,
        so it stays spendable by messages labelled with an earlier epoch. Credit granted once
        buys transitions once, in whichever epoch they land."""
        info.stale_room += max(0, info.limit - info.credited)
        info.limit = info.credited

    def charge(self, info: WorkerInfo, credit: tuple[str, int], n: int) -> bool:
        """Whether n transitions sent under `credit` (learner, epoch) fit what was granted, and
        if so book them: the current epoch's credit; an earlier (or retired) epoch's unused
        credit (a batch in flight across a rejoin or a lost token); a predecessor learner's (a
        batch in flight across a learner restart), for which each worker id gets insert_slack
        once. An epoch never granted fits nothing."""
        learner, epoch = credit
        if learner == self.incarnation:
            if epoch == info.epoch and info.alive:
                if info.credited + n > info.limit:
                    return False
                info.credited += n
                return True
            # An earlier epoch, or this one retired by gone (its token went, the batch did not)
            if epoch > info.epoch or n > info.stale_room:
                return False
            info.stale_room -= n
            return True
        if info.foreign_room < 0:
            info.foreign_room = self.lc.insert_slack
        if n > info.foreign_room:
            return False
        info.foreign_room -= n
        return True

    def make_room(self) -> bool:
        """Whether a new worker id may be booked: forget gone ones past GONE_EXPIRE_S, then the
        longest-gone one if the table is full. Bounded, whatever a client declares."""
        now = time.monotonic()
        expired = [
            n for n, w in self.workers.items()
            if not w.alive and not w.token and now - max(w.gone_at, w.heard) > GONE_EXPIRE_S
        ]  # fmt: skip
        for name in expired:
            self.forget(name)
        if len(self.workers) < self.lc.max_workers:
            return True
        gone = [
            (max(w.gone_at, w.heard), n)
            for n, w in self.workers.items()
            if not w.alive and not w.token
        ]
        if not gone:
            return False
        self.forget(min(gone)[1])
        return True

    def forget(self, worker: str) -> None:
        del self.workers[worker]
        self.on_booked(worker, False)

    def n_alive(self) -> int:
        return sum(w.alive for w in self.workers.values())

    def grant(self, room: Callable[[], int]) -> tuple[bool, dict[str, list[int]]]:
        """Share room() (the transitions the data source may still take in, read under the
        lock, where inserts are booked) among live workers, beyond what they hold unspent
        (Reverb-style rate limiting); a worker silent with credit it could use is marked gone
        first. Whether any limit grew, and every live worker's [epoch, limit]."""
        now = time.monotonic()
        timeout = self.lc.worker_timeout_s
        with self.lock:
            self.sweep_tokens()
            for name, w in self.workers.items():
                # Silent with credit it could use: stopped, partitioned or a token without a
                # process. Its credit goes back to the others; its next message brings it back.
                if w.alive and w.limit - w.credited >= max(1, w.most) and now - w.heard > timeout:
                    w.silent = True
                    self.gone(w)
                    log.info("worker %s silent for %.1f s with credit: marked gone", name,
                             now - w.heard)  # fmt: skip
            alive = [w for w in self.workers.values() if w.alive]
            outstanding = sum(max(0, w.limit - w.credited) for w in alive)
            free = room() - outstanding
            changed = False
            if alive and free >= len(alive):
                share = free // len(alive)
                for w in alive:
                    if w.limit - w.credited < max(1, w.most):  # it was waiting: clock starts now
                        w.heard = now
                    w.limit = max(w.limit, w.credited) + share
                changed = True
            limits = {name: [w.epoch, w.limit] for name, w in self.workers.items() if w.alive}
        return changed, limits

    # --- messages, as the receive pipeline decoded them ----------------------------------------
    def transitions(
        self, msg: TransitionMsg, n_bytes: int, version_now: int, insert: Callable[[], None]
    ) -> None:
        """A transitions batch of a worker (stamped with versions up to `version_now`): booked,
        its seq checked and gaps counted, its rows charged against its credit; then `insert()`
        runs under the lock, so a status snapshot sees the worker's count and the insert
        together. WireError for what the books refuse."""
        with self.lock:
            info = self.workers.get(msg.worker) or self.book(msg.worker)
            if info is None:
                raise WireError("too_many_workers", f"{msg.worker}: {len(self.workers)} known")
            if msg.incarnation != info.incarnation:
                if info.incarnation:
                    log.info("worker %s restarted (new incarnation)", msg.worker)
                # The first message of an incarnation this learner sees sets the baseline: a
                # resumed learner must not count what the worker sent its predecessor as gaps.
                info.incarnation, info.last_seq = msg.incarnation, msg.seq - 1
            if msg.seq <= info.last_seq:
                last = info.last_seq
                raise WireError("stale_seq", f"seq {msg.seq} after {last} from {msg.worker}")
            if msg.seq - info.last_seq - 1 > MAX_SEQ_JUMP:
                last, info.last_seq = info.last_seq, msg.seq  # the next is judged from here
                raise WireError("seq_jump", f"seq {msg.seq} after {last} from {msg.worker}")
            missing = msg.seq - info.last_seq - 1
            if info.outage or not info.alive:
                info.outage_gaps += missing  # lost while it was cut off or stopped: explained
            else:
                info.gaps += missing
            info.outage = not info.alive
            if info.silent and info.token:
                self.join(msg.worker, info, "is back")
            info.last_seq = msg.seq
            info.heard = time.monotonic()
            n = len(msg.transitions)
            if not self.charge(info, msg.credit, n):
                learner, epoch = msg.credit
                raise WireError(
                    "over_credit",
                    f"{n} transitions from {msg.worker} beyond its credit (epoch {epoch} of "
                    f"{learner or 'no learner'}; now epoch {info.epoch}, "
                    f"{info.limit - info.credited} left)",
                )
            info.most = msg.most
            info.transitions += n
            info.messages += 1
            info.bytes += n_bytes
            info.env_steps = msg.env_steps + n
            info.lag = float(version_now - msg.transitions.version.mean())
            info.version = int(msg.transitions.version.max())
            insert()

    def refused(self, sent: Sent) -> None:
        """A signed batch refused for what it holds: its rows are booked against the credit
        they were sent under and its seq is used, as the worker counts them, so a refusal
        neither starves the worker nor shows as a gap. Only a booked worker's."""
        with self.lock:
            info = self.workers.get(sent.worker)
            if info is None:
                return
            if sent.incarnation != info.incarnation:  # its first message seen: the baseline
                info.incarnation, info.last_seq = sent.incarnation, sent.seq - 1
            if sent.seq <= info.last_seq:
                return
            missing = sent.seq - info.last_seq - 1
            if missing <= MAX_SEQ_JUMP:
                info.gaps += missing
            info.last_seq = sent.seq
            self.charge(info, sent.credit, sent.n)
            info.refused += sent.n

    def hello(self, worker: str, hello: HelloMsg) -> None:
        """A worker says it waits for credit: booked (and credited from the next grant) if
        new, back if it was marked gone; WireError for a replay of an earlier hello."""
        if hello.learner != self.incarnation:  # it acts with another learner's weights
            raise WireError("other_learner", f"hello from {worker} for learner {hello.learner}")
        with self.lock:
            info = self.workers.get(worker)
            if info is not None:
                last_inc, last_counter = info.hello
                if hello.incarnation == last_inc and hello.counter <= last_counter:
                    raise WireError("replayed", f"hello {hello.counter} of {worker} again")
                then, now = incarnation_time(last_inc), incarnation_time(hello.incarnation)
                if last_inc and hello.incarnation != last_inc and (now or 0) < (then or 0):
                    raise WireError("stale", f"hello of {worker}'s earlier incarnation")
            else:
                info = self.book(worker)
                if info is None:
                    raise WireError("too_many_workers", f"{worker}: {len(self.workers)} known")
            info.hello = (hello.incarnation, hello.counter)
            info.hellos += 1
            info.most = hello.most
            if not info.alive:  # a hello is sent now: the worker is there
                self.join(worker, info, "joined" if not info.epoch else "is back")
