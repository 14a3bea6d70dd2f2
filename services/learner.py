"""`marl learner`: owns replay and critics, trains at the configured replay ratio, publishes
versioned actor weights, grants workers credit, answers status queries.

Long because ingestion, the loop and reporting read and write one set of counters under one
lock (what came in, what was granted, what was trained); the workers' books (books.py) are
apart and testable without a bus.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marl_zenoh import bus, tblog, wire
from marl_zenoh import config as config_mod
from marl_zenoh.compute import torch_threads
from marl_zenoh.config import ConfigError, RunConfig
from marl_zenoh.learner import DIVERGED_AFTER, LearnerCore, NonFinite, Schedule
from marl_zenoh.services.books import WorkerBooks, WorkerInfo
from marl_zenoh.services.runtime import OncePerReason, StopFlag, incarnation, load_secret, log
from marl_zenoh.specs import env_spec

# The inbox between the subscriber's thread and the loop, bounded in messages, in bytes, and in
# bytes per key beyond one message: a message that does not fit is dropped and counted
# (`inbox_full`), so no sender makes it grow (one worker slot's 60 MB junk grew it to GBs) and
# one key cannot crowd out the others. Honest workers hold a few small batches each: credit
# bounds what they send.
INBOX_MESSAGES = 4096
INBOX_BYTES = 256 << 20
INBOX_KEY_BYTES = 32 << 20
# A learner that finds a later claim than its own on the run waits this long for that learner
# to give way (it gives up on seeing this one's); then this one gives up too.
CLAIM_WAIT_S = 5.0
CREDIT_EVERY_S = 0.02
CREDIT_HEARTBEAT_S = 1.0
# The latest weights again, for a worker whose copy was dropped (DROP: see common/bus.py).
WEIGHTS_HEARTBEAT_S = 2.0
STOP_REPEATS = 5  # copies of ctl/stop at the end of a run ...
STOP_EVERY_S = 0.25  # ... this far apart, while someone may still be listening
STOP_POLL_S = 0.05


class Inbox:
    """What the subscriber's thread hands the learner's loop: (key, payload, tag), bounded in
    messages, in bytes, and per key in bytes beyond one message. offer() never blocks: a
    message that does not fit is dropped (False), and counted in `dropped`."""

    def __init__(self, max_messages: int, max_bytes: int, max_key_bytes: int):
        self.max_messages, self.max_bytes, self.max_key_bytes = (
            max_messages, max_bytes, max_key_bytes,
        )  # fmt: skip
        self.cond = threading.Condition()
        self.items: deque[tuple[str, bytes, bytes | None]] = deque()
        self.bytes = 0
        self.per_key: dict[str, int] = {}
        self.dropped = 0  # offered and not taken in: refused on arrival (size) or no room

    def offer(self, key: str, data: bytes, tag: bytes | None) -> bool:
        n = len(data)
        with self.cond:
            held = self.per_key.get(key, 0)
            if (
                len(self.items) >= self.max_messages
                or self.bytes + n > self.max_bytes
                or (held and held + n > self.max_key_bytes)
            ):
                self.dropped += 1
                return False
            self.items.append((key, data, tag))
            self.bytes += n
            self.per_key[key] = held + n
            self.cond.notify()
        return True

    def refuse(self) -> None:
        """One more message dropped on arrival, before it was offered."""
        with self.cond:
            self.dropped += 1

    def get(self, timeout: float) -> tuple[str, bytes, bytes | None] | None:
        """The oldest message; with a timeout > 0 waits that long for one; None if none."""
        with self.cond:
            if not self.items and timeout > 0:
                self.cond.wait(timeout)
            if not self.items:
                return None
            item = self.items.popleft()
            n = len(item[1])
            self.bytes -= n
            left = self.per_key[item[0]] - n
            if left:
                self.per_key[item[0]] = left
            else:
                del self.per_key[item[0]]
            return item


class Learner:
    def __init__(
        self,
        cfg: RunConfig,
        keys: bus.Keys,
        run_dir: Path,
        session: Any,
        ident: str | None = None,
        token: Any = None,
    ):
        """`ident`, `token`: the incarnation and liveliness token with which run() claimed the
        run (claim()); without them the learner makes its own and declares it in connect()."""
        self.cfg = cfg
        self.keys = keys
        self.run_dir = run_dir
        self.session = session
        self.spec = env_spec(cfg.env)
        self.core = LearnerCore(cfg, self.spec)
        self.schedule = Schedule(self.core)
        self.incarnation = ident or incarnation()
        self.token = token
        self.books = WorkerBooks(cfg.learner, self.incarnation)
        self.inbox = Inbox(INBOX_MESSAGES, INBOX_BYTES, INBOX_KEY_BYTES)
        self.max_in = wire.max_transitions_bytes(self.spec)
        self.credit_counter = 0  # +1 per credit grant: receivers take only newer ones
        self.rejected = OncePerReason("transition message")
        self.signer = wire.Signer(load_secret())
        self.non_finite = 0  # non-finite numbers in metrics, reported as null
        self.write_errors = 0  # metrics, events or checkpoints the disk refused
        self.write_refused = OncePerReason("disk write")
        self.non_finite_refused = OncePerReason("weights hand-out")
        self.messages_in = 0  # transitions messages taken from the inbox, good or bad
        self.last_weights = 0.0
        self.teams = self.core.teams
        # The last 100 training episodes' returns: per team (its agents' sum) and summed over
        # every agent (which means something in cooperative tasks only).
        self.returns: deque[float] = deque(maxlen=100)
        self.team_returns = {t.name: deque[float](maxlen=100) for t in self.teams}
        self.episodes = 0
        self.started = time.monotonic()
        self.elapsed_before = 0.0  # wall time of earlier runs of a resumed learner
        self.weights_bytes = b""
        self.loss_sums: dict[str, float] = {}
        self.loss_counts: dict[str, int] = {}
        self.rates = {"t": time.monotonic(), "inserted": 0, "updates": 0}  # window start
        self.last_rates = (0.0, 0.0)  # (updates/s, transitions/s) of the last full window
        self.done_reason = ""
        self.diverged = False
        # Each worker's own latest metrics (metrics/worker/<id>): what TensorBoard shows of it
        # beyond the learner's books. Only ids the learner keeps books for are written.
        self.reports: dict[str, dict[str, Any]] = {}
        self.refused_reports = OncePerReason("worker metrics")
        self.tb: tblog.TBLog | None = None  # <run-dir>/tb/learner, opened by run()
        self.ingest = (time.monotonic(), 0, 0)  # (time, messages in, bytes in) at the last record

    # The books' tables, as the status and tests read them.
    @property
    def workers(self) -> dict[str, WorkerInfo]:
        return self.books.workers

    @property
    def tokens(self) -> dict[str, float]:
        return self.books.tokens

    @property
    def lock(self) -> threading.Lock:
        return self.books.lock

    @property
    def refused_ids(self) -> OncePerReason:
        return self.books.refused_ids

    # --- bus wiring -------------------------------------------------------------------------
    def connect(self) -> None:
        s, k = self.session, self.keys
        self.weights_pub = bus.broadcast_publisher(s, k.weights)
        self.credit_pub = bus.control_publisher(s, k.ctl("credit"))
        self.stop_pub = bus.control_publisher(s, k.ctl("stop"))
        self.metrics_pub = bus.metrics_publisher(s, k.metrics("learner"))
        sign = self.signer.tag
        if self.token is None:
            self.token = bus.declare_token(s, k.alive("learner", self.incarnation))
        self.entities = [
            bus.subscribe_bounded(
                s, k.all_transitions, self.on_transitions, self.max_in, self.on_oversize
            ),
            bus.watch_alive(s, k.alive_role("worker"), self.on_alive),
            bus.subscribe(s, k.metrics("worker/*"), self.on_worker_metrics),
            bus.watch_alive(s, k.alive_role("learner"), self.on_learner),
            bus.serve(s, k.weights, lambda: self.weights_bytes or None, sign),
            bus.serve(s, k.status, lambda: wire.encode_json(self.status()), sign),
        ]

    def on_transitions(self, key: str, data: bytes, tag: bytes | None) -> None:
        """The subscriber's thread: into the inbox or dropped, nothing else (no decoding)."""
        if not self.inbox.offer(key, data, tag):
            self.rejected("inbox_full", f"{len(data)} bytes from {key[:120]}")

    def on_oversize(self, key: str, n: int) -> None:
        self.inbox.refuse()
        self.rejected("too_large", f"{n} bytes > {self.max_in} (from {key[:120]})")

    def on_worker_metrics(self, key: str, data: bytes) -> None:
        worker = key.rsplit("/", 1)[-1]
        if not wire.valid_name(worker):
            self.refused_reports("bad_name", key[:120])
            return
        try:
            obj = wire.decode_json(data)
        except wire.WireError as e:
            self.refused_reports(e.reason, f"{e.detail} on {key[:120]}")
            return
        report = {"steps_per_s": tblog.number(obj.get("steps_per_s"))}
        most = self.cfg.learner.max_workers
        with self.lock:
            if worker not in self.reports and len(self.reports) >= most:  # forget ids unbooked
                for name in [n for n in self.reports if n not in self.workers]:
                    del self.reports[name]
            if worker in self.reports or len(self.reports) < most:
                self.reports[worker] = report

    def on_learner(self, key: str, alive: bool) -> None:
        other = key.rsplit("/", 1)[-1]
        if alive and other != self.incarnation:
            # Workers stay with the learner they joined; this one goes on, the other is refused.
            log.warning("another learner %s joined run %r: workers ignore it", other, self.keys.run)

    def on_alive(self, key: str, alive: bool) -> None:
        worker = key.rsplit("/", 1)[-1]
        if not wire.valid_name(worker):
            self.refused_ids("bad_name", f"liveliness token {key[:120]}")
            return
        self.books.token(worker, alive)

    # --- data in ------------------------------------------------------------------------------
    def handle(self, key: str, data: bytes, tag: bytes | None = None) -> None:
        try:
            # Size and leading fields before the signature, which costs ~1 ms per MB.
            kind = wire.peek_header(data, self.max_in, ("transitions", "hello"))
            self.signer.check(key, data, tag)
            if kind == "hello":
                self.on_hello(key, wire.decode_hello(data))
                return
            msg = wire.decode_transitions(data, self.spec, self.cfg.env.obs_bound)
        except wire.WireError as e:
            self.rejected(e.reason, f"{e.detail} (from {key})")
            if e.sent is not None and e.sent.worker == key.rsplit("/", 1)[-1]:
                self.book_refused(e.sent)  # signed, so its sender's: it spent that credit
            return
        if key.rsplit("/", 1)[-1] != msg.worker:
            self.rejected("worker_mismatch", f"worker {msg.worker!r} published on {key}")
            return
        now_version = self.core.version
        if (msg.transitions.version > now_version).any() or (msg.transitions.version < 0).any():
            self.rejected("bad_version", f"weight versions outside [0, {now_version}] from {key}")
            return
        with self.lock:
            info = self.workers.get(msg.worker) or self.books.book(msg.worker)
            if info is None:
                self.rejected("too_many_workers", f"{msg.worker}: {len(self.workers)} known")
                return
            if msg.incarnation != info.incarnation:
                if info.incarnation:
                    log.info("worker %s restarted (new incarnation)", msg.worker)
                # The first message of an incarnation this learner sees sets the baseline: a
                # resumed learner must not count what the worker sent its predecessor as gaps.
                info.incarnation, info.last_seq = msg.incarnation, msg.seq - 1
            if msg.seq <= info.last_seq:
                self.rejected("stale_seq", f"seq {msg.seq} after {info.last_seq} from {msg.worker}")
                return
            if msg.seq - info.last_seq - 1 > wire.MAX_SEQ_JUMP:
                self.rejected("seq_jump", f"seq {msg.seq} after {info.last_seq} from {msg.worker}")
                info.last_seq = msg.seq  # a new baseline: the next message is judged from here
                return
            missing = msg.seq - info.last_seq - 1
            if info.outage or not info.alive:
                info.outage_gaps += missing  # lost while it was cut off or stopped: explained
            else:
                info.gaps += missing
            info.outage = not info.alive
            if info.silent and info.token:
                self.books.join(msg.worker, info, "is back")
            info.last_seq = msg.seq
            info.heard = time.monotonic()
            n = len(msg.transitions)
            if not self.books.charge(info, msg.credit, n):
                learner, epoch = msg.credit
                self.rejected(
                    "over_credit",
                    f"{n} transitions from {msg.worker} beyond its credit (epoch {epoch} of "
                    f"{learner or 'no learner'}; now epoch {info.epoch}, "
                    f"{info.limit - info.credited} left)",
                )
                return
            info.most = msg.most
            info.transitions += n
            info.messages += 1
            info.bytes += len(data)
            info.env_steps = msg.env_steps + n
            info.lag = float(now_version - msg.transitions.version.mean())
            info.version = int(msg.transitions.version.max())
            for _, rets in msg.episodes:
                self.returns.append(sum(rets))
                for team in self.teams:
                    self.team_returns[team.name].append(sum(rets[i] for i in team.members))
            self.episodes += len(msg.episodes)
            # Inside the lock, so a status snapshot sees the worker's count and the insert
            # together (the per-worker transitions sum to the inserted ones).
            self.core.add(msg.transitions, f"{msg.worker}/{msg.incarnation}")

    def book_refused(self, sent: wire.Sent) -> None:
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
            if missing <= wire.MAX_SEQ_JUMP:
                info.gaps += missing
            info.last_seq = sent.seq
            self.books.charge(info, sent.credit, sent.n)
            info.refused += sent.n

    def on_hello(self, key: str, hello: wire.HelloMsg) -> None:
        """A worker says it waits for credit: booked (and credited from the next grant) if
        new, back if it was marked gone; a replay of an earlier hello is refused."""
        worker = key.rsplit("/", 1)[-1]
        if hello.worker != worker:
            self.rejected("worker_mismatch", f"hello of {hello.worker!r} on {key}")
            return
        if hello.learner != self.incarnation:  # it acts with another learner's weights
            self.rejected("other_learner", f"hello from {worker} for learner {hello.learner}")
            return
        with self.lock:
            info = self.workers.get(worker)
            if info is not None:
                last_inc, last_counter = info.hello
                if hello.incarnation == last_inc and hello.counter <= last_counter:
                    self.rejected("replayed", f"hello {hello.counter} of {worker} again")
                    return
                then, now = (
                    wire.incarnation_time(last_inc),
                    wire.incarnation_time(hello.incarnation),
                )
                if last_inc and hello.incarnation != last_inc and (now or 0) < (then or 0):
                    self.rejected("stale", f"hello of {worker}'s earlier incarnation")
                    return
            else:
                info = self.books.book(worker)
                if info is None:
                    self.rejected("too_many_workers", f"{worker}: {len(self.workers)} known")
                    return
            info.hello = (hello.incarnation, hello.counter)
            info.hellos += 1
            info.most = hello.most
            if not info.alive:  # a hello is sent now: the worker is there
                self.books.join(worker, info, "joined" if not info.epoch else "is back")

    def drain(self, timeout: float) -> int:
        handled = 0
        item = self.inbox.get(timeout)
        while item is not None:
            self.messages_in += 1
            try:
                self.handle(*item)
            except Exception as e:  # nothing a client sends may stop the learner
                self.rejected("internal", f"{type(e).__name__}: {e} (from {item[0]})")
            handled += 1
            item = self.inbox.get(0)
        return handled

    # --- flow control ---------------------------------------------------------------------
    def grant_credit(self, force: bool) -> None:
        """Share what the data source can take among live workers (WorkerBooks.grant)."""
        changed, limits = self.books.grant(lambda: self.core.insert_limit() - self.core.inserted)
        if changed or force:
            self.credit_counter += 1
            grant = wire.encode_credit(self.incarnation, self.credit_counter, limits)
            self.put(self.credit_pub, self.keys.ctl("credit"), grant)

    def put(self, pub: Any, key: str, data: bytes) -> None:
        bus.put(pub, data, self.signer.tag(key, data))

    # --- data out -------------------------------------------------------------------------
    def publish_weights(self) -> None:
        fresh = self.core.fresh_weights()
        if fresh is None:  # workers keep the last good version
            self.non_finite_refused("non_finite", f"update {self.core.updates}: not published")
            return
        version, arrays = fresh
        msg = wire.WeightsMsg(
            version, self.core.updates, self.core.digest, self.incarnation, arrays,
            self.core.inserted,
        )  # fmt: skip
        self.weights_bytes = wire.encode_weights(msg)
        self.put(self.weights_pub, self.keys.weights, self.weights_bytes)
        self.last_weights = time.monotonic()

    def elapsed(self) -> float:
        return self.elapsed_before + time.monotonic() - self.started

    def status(self, window_end: bool = False) -> dict[str, Any]:
        """What the status query answers; `window_end`: the rates of the metrics window ending
        now (a query mid-window may get the last full window's)."""
        core = self.core
        dt = time.monotonic() - self.rates["t"]
        if dt < (0.1 if window_end else 1.0):  # a window just began: report the last full one
            updates_per_s, transitions_per_s = self.last_rates
        else:
            updates_per_s = round((core.updates - self.rates["updates"]) / dt, 2)
            transitions_per_s = round((core.inserted - self.rates["inserted"]) / dt, 1)
        with self.lock:
            workers = {name: w.public() for name, w in self.workers.items()}
            returns = list(self.returns)
            team_returns = {name: list(r) for name, r in self.team_returns.items()}
            inserted, replay_size = core.inserted, len(core.replay)
        return {
            "run": self.keys.run,
            "state": self.state(),
            "version": core.version,
            "updates": core.updates,
            "transitions": inserted,
            "replay_size": replay_size,
            "replay_trains": core.source.trains,  # false: only on-policy or fixed teams
            "samples_per_insert": round(core.achieved_ratio(), 3),
            "target_samples_per_insert": self.cfg.learner.samples_per_insert,
            "learning_starts": self.cfg.learner.learning_starts,
            "updates_per_s": updates_per_s,
            "transitions_per_s": transitions_per_s,
            "episodes": self.episodes,
            "return_recent": {
                name: round(float(np.mean(r)), 3) if r else None for name, r in team_returns.items()
            },
            "return_recent_total": round(float(np.mean(returns)), 3) if returns else None,
            "teams": {
                t.name: {"kind": t.kind, "agents": [self.spec.names[i] for i in t.members]}
                for t in self.teams
            },
            "workers": workers,
            "rejected": {**self.rejected.snapshot(), **self.refused_ids.snapshot()},
            "non_finite_metrics": self.non_finite,
            "non_finite_weights": core.non_finite_weights,
            "rollouts": core.rollout_stats(),
            # Those dropped on arrival (too large, no room) included: every message counts.
            "messages_in": self.messages_in + self.inbox.dropped,
            "unverified_tokens": len(self.tokens),
            "elapsed_s": round(self.elapsed(), 1),
            "env": self.spec.env,
            "spec": self.core.digest,
            "learner": self.incarnation,
        }

    def state(self) -> str:
        if self.done_reason:
            return "done"
        return "training" if self.core.updates else "filling"

    def record_metrics(self, metrics_file: Any) -> None:
        # Its own window's rates: with metrics_every_s under 1 s every window "just began", and
        # the rates stayed at the first window's (0) for the whole run.
        st = self.status(window_end=True)
        # Each key's mean over the updates that reported it: replay updates and on-policy
        # iterations report different keys.
        losses = {k: v / self.loss_counts[k] for k, v in self.loss_sums.items()}
        record = {**{k: v for k, v in st.items() if k != "workers"}, "losses": losses}
        record["workers_alive"] = sum(w["alive"] for w in st["workers"].values())
        record["gaps"] = sum(w["gaps"] for w in st["workers"].values())
        record, bad = wire.sanitize(record)  # a NaN loss is reported as null and counted
        self.non_finite += bad
        record["non_finite_metrics"] = self.non_finite
        record["write_errors"] = self.write_errors
        try:  # a full disk costs the record on disk, not the run
            metrics_file.write(json.dumps(record, allow_nan=False) + "\n")
            metrics_file.flush()
        except OSError as e:
            self.write_failed("metrics.jsonl", e)
        self.metrics_pub.put(wire.encode_json(record))
        try:
            self.record_tensorboard(record, st)
        except OSError as e:
            self.write_failed("TensorBoard events", e)
        self.loss_sums, self.loss_counts = {}, {}
        self.last_rates = (st["updates_per_s"], st["transitions_per_s"])
        self.rates = {
            "t": time.monotonic(),
            "inserted": self.core.inserted,
            "updates": self.core.updates,
        }

    def record_tensorboard(self, record: dict[str, Any], st: dict[str, Any]) -> None:
        """The record's numbers, each worker's books and own metrics, and the ingest rates as
        TensorBoard scalars at the run's env-step clock."""
        now = time.monotonic()
        nbytes = sum(int(w["bytes"]) for w in st["workers"].values())
        then, messages, before = self.ingest
        dt = max(now - then, 1e-9)
        rates = {
            "messages_per_s": max(0, self.messages_in - messages) / dt,
            "bytes_per_s": max(0, nbytes - before) / dt,
        }
        self.ingest = (now, self.messages_in, nbytes)
        if self.tb is None:
            return
        with self.lock:
            reports = {name: dict(r) for name, r in self.reports.items()}
        scalars = tblog.learner_scalars(record, st["workers"], reports, rates)
        self.tb.scalars(scalars, st["transitions"])

    def write_failed(self, what: str, e: OSError) -> None:
        self.write_errors += 1
        self.write_refused(type(e).__name__, f"writing {what}: {e}")

    def checkpoint(self) -> bool:
        """Write the checkpoint; on a write error (a full disk) warn, count, and keep the last
        good one, which the atomic write leaves untouched."""
        try:
            self.core.save(self.run_dir / "checkpoint.pt", {"elapsed_s": self.elapsed()})
        except OSError as e:
            self.write_failed("the checkpoint", e)
            return False
        except NonFinite as e:
            self.non_finite_refused("checkpoint", str(e))
            return False
        return True

    # --- the loop -------------------------------------------------------------------------
    def run(self, stop: StopFlag) -> str:
        self.publish_weights()
        metrics_path = self.run_dir / "metrics.jsonl"
        self.tb = tblog.TBLog(self.run_dir / "tb" / "learner", "learner TensorBoard")
        try:
            with metrics_path.open("a") as metrics_file:
                self._loop(stop, metrics_file)
        except BaseException as e:
            self.done_reason = self.done_reason or f"learner failed: {type(e).__name__}: {e}"
            raise
        finally:  # every exit path, exceptions included, leaves the final checkpoint ...
            with contextlib.suppress(OSError):
                self.tb.close()
            if not self.checkpoint():
                log.error("the final checkpoint could not be written; the last good one stays")
            self.send_stop()  # ... and tells the workers, whose credit would never come
        return self.done_reason

    def send_stop(self) -> None:
        # ctl/stop is DROP like all control (no stalled worker may hold the learner), so it goes
        # out up to STOP_REPEATS times over about a second: a queue full for a moment loses one
        # copy, not the message. Workers take the first and ignore the rest; once no worker or
        # evaluator token is left, nobody is listening and the repeats end.
        stop_msg = wire.encode_json({"reason": self.done_reason or "stopped",
                                     "learner": self.incarnation})  # fmt: skip
        for i in range(STOP_REPEATS):
            self.put(self.stop_pub, self.keys.ctl("stop"), stop_msg)
            if i == STOP_REPEATS - 1:
                return
            deadline = time.monotonic() + STOP_EVERY_S
            while (listening := self.listeners_left()) and time.monotonic() < deadline:
                time.sleep(STOP_POLL_S)
            if not listening:
                return

    def listeners_left(self) -> bool:
        """Whether a worker's or evaluator's token is still there (True when it cannot tell)."""
        try:
            return any(
                bus.alive_now(self.session, self.keys.alive_role(role), timeout_s=STOP_POLL_S)
                for role in ("worker", "evaluator")
            )
        except Exception:  # a closing or cut session: repeat as if someone were there
            return True

    def _loop(self, stop: StopFlag, metrics_file: Any) -> None:
        lc = self.cfg.learner
        last_credit = last_heartbeat = last_metrics = last_ckpt = time.monotonic()
        while not stop:
            reason = self.schedule.budget_reached(self.elapsed())
            if self.core.bad_streak >= DIVERGED_AFTER:
                reason = (
                    f"training diverged: the actors' weights stayed non-finite for "
                    f"{self.core.bad_streak} hand-outs (update {self.core.updates}); the last "
                    "good checkpoint stays"
                )
                log.error("%s", reason)
                self.diverged = True
            if reason:
                self.done_reason = reason
                break
            # Updates first when the schedule has them due, a slice at a time so data keeps
            # flowing.
            did = 0
            slice_end = time.monotonic() + 0.02
            while self.schedule.update_due() and time.monotonic() < slice_end:
                metrics, publish = self.schedule.update()
                for k, v in metrics.items():
                    self.loss_sums[k] = self.loss_sums.get(k, 0.0) + v
                    self.loss_counts[k] = self.loss_counts.get(k, 0) + 1
                did += 1
                if publish:
                    self.publish_weights()
            self.drain(0 if did else 0.01)
            now = time.monotonic()
            if now - last_credit >= CREDIT_EVERY_S or not did:
                force = now - last_heartbeat >= CREDIT_HEARTBEAT_S
                self.grant_credit(force)
                last_credit = now
                if force:
                    last_heartbeat = now
            if now - self.last_weights >= WEIGHTS_HEARTBEAT_S:
                self.put(self.weights_pub, self.keys.weights, self.weights_bytes)
                self.last_weights = now
            if now - last_metrics >= lc.metrics_every_s:
                self.record_metrics(metrics_file)
                last_metrics = now
            if lc.checkpoint_every_s and now - last_ckpt >= lc.checkpoint_every_s:
                self.checkpoint()
                last_ckpt = now
        self.done_reason = self.done_reason or stop.reason or "stopped"
        self.drain(0)
        self.record_metrics(metrics_file)


def _rank(ident: str) -> tuple[int, str]:
    """The order of two claims on a run: the earlier start first, the id breaking a tie; an id
    without a start time (not a learner's) ranks after every learner's."""
    started = wire.incarnation_time(ident)
    return (1 << 63 if started is None else started, ident)


def claim(session: Any, keys: bus.Keys, me: str) -> Any:
    """Claim the run for the learner `me`, or raise ConfigError: one learner per run. The token
    is declared first, then the tokens are asked for; two learners starting together each see
    the other (whichever asks last sees the other's token), and the later claim gives up. One
    that sees only later claims waits CLAIM_WAIT_S for them to give way, then gives up too:
    two learners on one run would hand out two sets of versions and credit and write one
    run dir, so when in doubt neither goes on. Returns the token, which stays declared."""
    token = bus.declare_token(session, keys.alive("learner", me))
    mine = _rank(me)
    deadline = time.monotonic() + CLAIM_WAIT_S
    while True:
        others = [
            key.rsplit("/", 1)[-1]
            for key in bus.alive_now(session, keys.alive_role("learner"), timeout_s=2.0)
        ]
        others = sorted((o for o in others if o != me), key=_rank)
        if not others:
            return token
        if _rank(others[0]) < mine or time.monotonic() > deadline:
            token.undeclare()
            waited = (
                "" if _rank(others[0]) < mine else f" that did not give way in {CLAIM_WAIT_S:g} s"
            )
            raise ConfigError(
                f"run {keys.run!r} already has a learner ({others[0]}){waited}: stop it first, "
                "or use another --run"
            )
        time.sleep(0.1)


def run(
    cfg: RunConfig,
    link: bus.Link,
    run_name: str,
    run_dir: Path,
    resume: bool,
) -> int:
    torch.set_num_threads(torch_threads(cfg.learner))
    stop = StopFlag().install()
    ckpt = run_dir / "checkpoint.pt"
    if not resume and ckpt.exists():
        raise ConfigError(
            f"{run_dir} already holds a run: pass --resume to continue it, or "
            "choose another --run-dir"
        )
    session = bus.open_client(link)
    try:
        keys = bus.Keys(run_name)
        # The claim before anything is written: a learner that loses it leaves the run dir
        # (config, metrics, checkpoint) to the one that holds the run.
        me = incarnation()
        token = claim(session, keys, me)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(config_mod.to_dict(cfg), indent=2))
        learner = Learner(cfg, keys, run_dir, session, ident=me, token=token)
        if not learner.signer.enabled:
            log.warning(
                "no run secret (%s or %s): weights and control are unsigned, so any client of "
                "the router can forge them unless its access control forbids it",
                wire.SECRET_ENV, wire.SECRET_FILE_ENV,
            )  # fmt: skip
        if resume:
            if not ckpt.exists():
                raise ConfigError(f"--resume: no checkpoint at {ckpt}")
            try:
                extra = learner.core.load(ckpt)
            except (ValueError, OSError, KeyError) as e:  # e.g. a replay file of another run
                raise ConfigError(f"--resume from {ckpt}: {e}") from None
            learner.elapsed_before = float(extra.get("elapsed_s", 0.0))
            log.info(
                "resumed from %s: %d transitions, %d updates, version %d",
                ckpt,
                learner.core.inserted,
                learner.core.updates,
                learner.core.version,
            )
        learner.connect()
        log.info(
            "learner for run %r on %s: env %s, %d agents, spec %s",
            run_name,
            link.connect,
            learner.spec.env,
            learner.spec.n_agents,
            learner.core.digest,
        )
        for team in learner.teams:
            log.info("team %s: %s, agents %s", team.name, team.kind,
                     ", ".join(learner.spec.names[i] for i in team.members))  # fmt: skip
        reason = learner.run(stop)
        st = learner.status()
        log.info(
            "stopped: %s; %d transitions, %d updates, version %d, checkpoint %s",
            reason,
            st["transitions"],
            st["updates"],
            st["version"],
            ckpt,
        )
    finally:
        session.close()
    if stop.signal is not None:
        return 130
    return 1 if learner.diverged else 0
