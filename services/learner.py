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
from pathlib import Path
from typing import Any, NamedTuple

import torch

from marl_zenoh import bus, codec, config_dump, control, receive, signing, tblog, wire
from marl_zenoh.compute import describe, torch_threads
from marl_zenoh.config import ConfigError, RunConfig
from marl_zenoh.learner import DIVERGED_AFTER, LearnerCore, NonFinite, Schedule
from marl_zenoh.receive import OncePerReason, Receiver, Topic
from marl_zenoh.services import reporting
from marl_zenoh.services.books import WorkerBooks, WorkerInfo
from marl_zenoh.services.claim import claim
from marl_zenoh.services.inbox import Inbox
from marl_zenoh.services.reporting import Progress
from marl_zenoh.services.runtime import StopFlag, incarnation, load_secret, log
from marl_zenoh.specs import env_spec

CREDIT_EVERY_S = 0.02
CREDIT_HEARTBEAT_S = 1.0
# The latest weights again, for a worker whose copy was dropped (DROP: see common/bus.py).
WEIGHTS_HEARTBEAT_S = 2.0
STOP_REPEATS = 5  # copies of ctl/stop at the end of a run ...
STOP_EVERY_S = 0.25  # ... this far apart, while someone may still be listening
STOP_POLL_S = 0.05
# The most time one pass of the loop spends taking in messages: updates, credit, weights and
# metrics go out on schedule under any flood.
DRAIN_S = 0.05
# Every signed transitions message refused this long (or half the stop limit), nothing
# accepted: the run says why (the progress line, the credit grant each worker logs); after
# REFUSED_STOP_S (or max_seconds, if shorter) with nothing accepted at all, it stops with
# that reason.
REFUSING_S = 60.0
REFUSED_STOP_S = 300.0


class Arrived(NamedTuple):
    """A decoded message of the transitions topic (a batch or a hello) and its size."""

    msg: wire.TransitionMsg | wire.HelloMsg
    n_bytes: int


class Learner:
    def __init__(
        self,
        cfg: RunConfig,
        keys: bus.Keys,
        run_dir: Path,
        session: Any,
        ident: str | None = None,
        token: Any = None,
        data_session: Any = None,
    ):
        """`ident`, `token`: the incarnation and liveliness token with which run() claimed the
        run (claim()); without them the learner makes its own and declares it in connect().
        `data_session`: the session transitions arrive on (default `session`): on a link of
        their own, a flood on the transitions keys queues behind itself only, never in front
        of status queries, liveliness or workers' metrics."""
        self.cfg = cfg
        self.keys = keys
        self.run_dir = run_dir
        self.session = session
        self.data_session = data_session if data_session is not None else session
        self.spec = env_spec(cfg.env)
        self.core = LearnerCore(cfg, self.spec)
        self.schedule = Schedule(self.core)
        self.incarnation = ident or incarnation()
        self.token = token
        self.inbox = Inbox()
        self.books = WorkerBooks(cfg.learner, self.incarnation, self.on_booked)
        self.max_in = wire.max_transitions_bytes(self.spec)
        self.credit_counter = 0  # +1 per credit grant: receivers take only newer ones
        self.signer = signing.Signer(load_secret())
        # The transitions topic: batches and hellos, size, header and signature checked on
        # the subscriber's thread (so a stranger's message takes no room), the rest here.
        self.transitions_in = Receiver(
            Topic("transition message", self.max_in, self.decode_data, ("transitions", "hello")),
            self.signer,
            self.take_data,
            on_refused=self.on_refused,
        )
        self.rejected = self.transitions_in.refused
        self.metrics_in = Receiver(
            Topic("worker metrics", 1 << 20, control.decode_json, signed=False),
            self.signer,
            self.take_worker_metrics,
        )
        self.refused_reports = self.metrics_in.refused
        self.non_finite = 0  # non-finite numbers in metrics, reported as null
        self.write_errors = 0  # metrics, events or checkpoints the disk refused
        self.write_refused = OncePerReason("disk write")
        self.non_finite_refused = OncePerReason("weights hand-out")
        self.messages_in = 0  # transitions messages that arrived, taken or refused
        self.arrival_lock = threading.Lock()  # messages_in grows on Zenoh's thread
        self.last_weights = 0.0
        self.teams = self.core.teams
        self.progress = Progress({t.name: t.members for t in self.teams})
        self.started = time.monotonic()
        self.elapsed_before = 0.0  # wall time of earlier runs of a resumed learner
        self.weights_bytes = b""
        self.done_reason = ""
        self.failed = False  # diverged, or nothing accepted: exit 1
        self.tb: tblog.TBLog | None = None  # <run-dir>/tb/learner, opened by run()
        # Signed messages refused since the last accepted batch, by reason (with one detail):
        # what the run says when everything it is sent is refused.
        self.accepted = 0  # batches accepted by this learner
        self.last_accept = time.monotonic()
        self.refusals: dict[str, tuple[int, str]] = {}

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

    @property
    def returns(self) -> Any:
        return self.progress.returns

    def status(self, window_end: bool = False) -> dict[str, Any]:
        return reporting.status(self, window_end)

    def record_metrics(self, metrics_file: Any) -> None:
        reporting.record_metrics(self, metrics_file)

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
                self.data_session,
                k.all_transitions,
                self.on_transitions,
                self.max_in,
                self.on_oversize,
            ),
            bus.watch_alive(s, k.alive_role("worker"), self.on_alive),
            receive.subscribe(s, k.metrics("worker/*"), self.metrics_in),
            bus.watch_alive(s, k.alive_role("learner"), self.on_learner),
            bus.serve(s, k.weights, lambda: self.weights_bytes or None, sign),
            bus.serve(s, k.status, lambda: control.encode_json(self.status()), sign),
        ]

    def on_booked(self, worker: str, booked: bool) -> None:
        """A worker id was booked (its key gets room of its own in the inbox) or forgotten."""
        (self.inbox.book if booked else self.inbox.unbook)(worker)

    def on_transitions(self, key: str, data: bytes, tag: bytes | None) -> None:
        """The subscriber's thread: size, header and signature, then into the inbox or
        dropped; decoding waits for the loop."""
        self.arrived()
        if self.transitions_in.admit(key, data, tag) and not self.inbox.offer(key, data, tag):
            self.rejected("inbox_full", f"{len(data)} bytes from {key[:120]}")

    def on_oversize(self, key: str, n: int) -> None:
        self.arrived()
        self.transitions_in.oversize(key, n)

    def arrived(self) -> None:
        with self.arrival_lock:
            self.messages_in += 1

    def take_worker_metrics(self, key: str, obj: dict[str, Any]) -> None:
        worker = key.rsplit("/", 1)[-1]
        if not codec.valid_name(worker):
            raise codec.WireError("bad_name", key[:120])
        report = {"steps_per_s": tblog.number(obj.get("steps_per_s"))}
        most = self.cfg.learner.max_workers
        reports = self.progress.reports
        with self.lock:
            if worker not in reports and len(reports) >= most:  # forget ids unbooked
                for name in [n for n in reports if n not in self.workers]:
                    del reports[name]
            if worker in reports or len(reports) < most:
                reports[worker] = report

    def on_learner(self, key: str, alive: bool) -> None:
        other = key.rsplit("/", 1)[-1]
        if alive and other != self.incarnation:
            # Workers stay with the learner they joined; this one goes on, the other is refused.
            log.warning("another learner %s joined run %r: workers ignore it", other, self.keys.run)

    def on_alive(self, key: str, alive: bool) -> None:
        worker = key.rsplit("/", 1)[-1]
        if not codec.valid_name(worker):
            self.refused_ids("bad_name", f"liveliness token {key[:120]}")
            return
        self.books.token(worker, alive)

    # --- data in ------------------------------------------------------------------------------
    def decode_data(self, data: bytes) -> Arrived:
        kind = codec.peek_header(data, self.max_in, ("transitions", "hello"))
        if kind == "hello":
            return Arrived(wire.decode_hello(data), len(data))
        return Arrived(wire.decode_transitions(data, self.spec, self.cfg.env.obs_bound), len(data))

    def take_data(self, key: str, arrived: Arrived) -> None:
        """A decoded message into the books (and replay); WireError for what they refuse."""
        worker, msg = key.rsplit("/", 1)[-1], arrived.msg
        if msg.worker != worker:
            raise codec.WireError("worker_mismatch", f"worker {msg.worker!r} published on {key}")
        if isinstance(msg, wire.HelloMsg):
            self.books.hello(worker, msg)
            return
        now_version = self.core.version
        if (msg.transitions.version > now_version).any() or (msg.transitions.version < 0).any():
            raise codec.WireError("bad_version", f"weight versions outside [0, {now_version}]")

        def insert() -> None:
            self.progress.add_episodes(msg.episodes)
            self.core.add(msg.transitions, f"{msg.worker}/{msg.incarnation}")

        self.books.transitions(msg, arrived.n_bytes, now_version, insert)
        self.accepted += 1
        self.last_accept = time.monotonic()
        self.refusals = {}

    def on_refused(self, key: str, data: bytes, e: codec.WireError, admitted: bool) -> None:
        if not admitted:
            return  # a stranger's (unsigned, malformed): says nothing about the run's workers
        count, _ = self.refusals.get(e.reason, (0, ""))
        self.refusals[e.reason] = (count + 1, e.detail[:200])
        sent = e.sent
        if sent is not None and sent.worker == key.rsplit("/", 1)[-1]:
            self.books.refused(sent)  # signed, so its sender's: it spent that credit

    def refusing(self) -> str:
        """Why every signed batch was refused for REFUSING_S (half the stop limit, if
        shorter) with none accepted ("" if not)."""
        quiet = min(REFUSING_S, self.refused_stop_s() / 2)
        if not self.refusals or time.monotonic() - self.last_accept < quiet:
            return ""
        reason, (_, detail) = max(self.refusals.items(), key=lambda r: r[1][0])
        return f"{reason}: {detail}"

    def handle(self, key: str, data: bytes, tag: bytes | None = None) -> None:
        """One message through the whole pipeline at once (what the inbox splits in two)."""
        self.arrived()
        self.transitions_in(key, data, tag)

    def drain(self, timeout: float, budget_s: float = DRAIN_S) -> int:
        """Take in what the inbox holds, for at most `budget_s` (at least one message)."""
        handled = 0
        end = time.monotonic() + budget_s
        item = self.inbox.get(timeout)
        while item is not None:
            self.transitions_in.take(item[0], item[1])
            handled += 1
            if time.monotonic() >= end:
                break
            item = self.inbox.get(0)
        return handled

    # --- flow control ---------------------------------------------------------------------
    def grant_credit(self, force: bool) -> None:
        """Share what the data source can take among live workers (WorkerBooks.grant)."""
        changed, limits = self.books.grant(lambda: self.core.insert_limit() - self.core.inserted)
        if changed or force:
            self.credit_counter += 1
            grant = control.encode_credit(
                self.incarnation, self.credit_counter, limits, self.refusing()
            )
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

    def state(self) -> str:
        if self.done_reason:
            return "done"
        return "training" if self.core.updates else "filling"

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
        stop_msg = control.encode_json({"reason": self.done_reason or "stopped",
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
        """Whether a worker's or evaluator's token is still there (True when it cannot tell).
        The query may wait as long as a repeat's interval: the router's answer, which comes at
        once on a quiet machine, can take longer than a poll on a loaded one, and a late answer
        must not read as nobody left."""
        try:
            return any(
                bus.alive_now(self.session, self.keys.alive_role(role), timeout_s=STOP_EVERY_S)
                for role in ("worker", "evaluator")
            )
        except Exception:  # a closing or cut session: repeat as if someone were there
            return True

    def refused_stop_s(self) -> float:
        return min(REFUSED_STOP_S, self.cfg.learner.max_seconds or REFUSED_STOP_S)

    def nothing_accepted(self) -> str:
        """The reason to stop a learner that has accepted nothing since it started, while
        every signed batch was refused, for REFUSED_STOP_S (or max_seconds, if shorter)."""
        limit = self.refused_stop_s()
        waited = time.monotonic() - self.started
        if self.accepted or not self.refusals or waited < limit:
            return ""
        return (
            f"nothing accepted in {waited:.0f} s: every transition message was refused "
            f"({self.refusing() or next(iter(self.refusals))}); see the learner's log"
        )

    def _loop(self, stop: StopFlag, metrics_file: Any) -> None:
        lc = self.cfg.learner
        last_credit = last_heartbeat = last_metrics = last_ckpt = time.monotonic()
        while not stop:
            failure = self.nothing_accepted()
            if self.core.bad_streak >= DIVERGED_AFTER:
                failure = (
                    f"training diverged: the actors' weights stayed non-finite for "
                    f"{self.core.bad_streak} hand-outs (update {self.core.updates}); the last "
                    "good checkpoint stays"
                )
            if failure:
                log.error("%s", failure)
                self.failed = True
            reason = failure or self.schedule.budget_reached(self.elapsed())
            if reason:
                self.done_reason = reason
                break
            # Updates first when the schedule has them due, a slice at a time so data keeps
            # flowing.
            did = 0
            slice_end = time.monotonic() + 0.02
            while self.schedule.update_due() and time.monotonic() < slice_end:
                metrics, publish = self.schedule.update()
                self.progress.add_losses(metrics)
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
        self.drain(0, budget_s=5.0)
        self.record_metrics(metrics_file)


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
    data_session = None
    try:
        data_session = bus.open_client(link)
        keys = bus.Keys(run_name)
        # The claim before anything is written: a learner that loses it leaves the run dir
        # (config, metrics, checkpoint) to the one that holds the run.
        me = incarnation()
        token = claim(session, keys, me)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(config_dump.to_dict(cfg), indent=2))
        learner = Learner(cfg, keys, run_dir, session, me, token, data_session)
        if not learner.signer.enabled:
            log.warning(
                "no run secret (%s or %s): weights and control are unsigned, so any client of "
                "the router can forge them unless its access control forbids it",
                signing.SECRET_ENV, signing.SECRET_FILE_ENV,
            )  # fmt: skip
        if resume:
            if not ckpt.exists():
                raise ConfigError(f"--resume: no checkpoint at {ckpt}")
            try:
                extra = learner.core.load(ckpt)
            except (ValueError, OSError, KeyError) as e:  # e.g. a replay file of another run
                raise ConfigError(f"--resume from {ckpt}: {e}") from None
            learner.elapsed_before = float(extra.get("elapsed_s", 0.0))
            learner.progress.counted_from(learner.core.updates, learner.core.inserted)
            log.info(
                "resumed from %s: %d transitions, %d updates, version %d",
                ckpt,
                learner.core.inserted,
                learner.core.updates,
                learner.core.version,
            )
        learner.connect()
        log.info(
            "learner for run %r on %s: env %s, %d agents, spec %s; updates on %s",
            run_name,
            link.connect,
            learner.spec.env,
            learner.spec.n_agents,
            learner.core.digest,
            describe(learner.core.device, learner.core.bf16),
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
        if data_session is not None:
            data_session.close()
        session.close()
    if stop.signal is not None:
        return 130
    return 1 if learner.failed else 0
