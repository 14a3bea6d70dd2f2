"""`marl worker`: steps K envs in lockstep with the latest actors, publishes stamped transition
batches within the credit the learner grants; `marl eval`: the same actors without noise.

Long because a worker's inboxes (weights, credit, stop) and its loop share its trust and
credit state, and the evaluator reuses them; they read best side by side.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marl_zenoh import bus, tblog, wire
from marl_zenoh.algorithms import registry
from marl_zenoh.config import ConfigError, RunConfig
from marl_zenoh.evaluation import evaluate
from marl_zenoh.replay import Transitions, concat, select
from marl_zenoh.report import summary
from marl_zenoh.rollout import EVALUATE, JointPolicy, Rollout, VectorEnv, env_seeds, joint_policy
from marl_zenoh.roster import Team, digest, resolve
from marl_zenoh.services.runtime import OncePerReason, StopFlag, incarnation, load_secret, log
from marl_zenoh.specs import EnvSpec, env_spec

WAIT_LOG_S = 5.0
HELLO_EVERY_S = 1.0  # while waiting for credit: the learner credits only ids it heard from


class Received:
    """What came in on one topic: accepted (or otherwise harmless) by outcome, refused by
    reason, the first refusal of each reason logged. Reported in the worker's metrics."""

    def __init__(self, what: str):
        self.refused = OncePerReason(what)
        self.lock = threading.Lock()
        self.outcomes: dict[str, int] = {}

    def count(self, outcome: str) -> None:
        with self.lock:
            self.outcomes[outcome] = self.outcomes.get(outcome, 0) + 1

    def snapshot(self) -> dict[str, int]:
        with self.lock:
            return {**self.outcomes, **self.refused.snapshot()}


class Trust:
    """Which learner this process follows: the one whose weights it loaded. Another learner's
    weights are taken only once that one's liveliness token is gone (a restart), never while it
    lives (a second learner, or a forger). With a run secret every message must be signed."""

    def __init__(self, signer: wire.Signer):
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
    """Holds the newest weights message seen (subscription or query), decoded on take()."""

    def __init__(self, spec: EnvSpec, policy: JointPolicy, trust: Trust):
        self.digest = digest(spec, policy.teams)
        self.shapes = policy.shapes()
        self.trust = trust
        self.lock = threading.Lock()
        self.latest: tuple[str, bytes, bytes | None] | None = None
        self.arrived = threading.Event()
        self.received = Received("weights message")
        self.refused = self.received.refused
        self.mismatch = ""

    @property
    def learner(self) -> str:
        return self.trust.learner

    def offer(self, key: str, data: bytes, tag: bytes | None = None) -> None:
        with self.lock:
            if self.latest is not None:
                self.received.count("superseded")  # latest wins; never decoded
            self.latest = (key, data, tag)
        self.arrived.set()

    def take(self, current: int) -> wire.WeightsMsg | None:
        """The newest weights if they are news: a higher version, or a new learner."""
        with self.lock:
            item, self.latest = self.latest, None
            self.arrived.clear()
        if item is None:
            return None
        key, data, tag = item
        try:
            # Size and leading fields before the signature, which costs ~1 ms per MB.
            wire.peek_header(data, wire.MAX_MESSAGE_BYTES, ("weights",))
            self.trust.signer.check(key, data, tag)
            msg = wire.decode_weights(data, self.digest, self.shapes)
        except wire.WireError as e:
            if e.reason == "spec_mismatch":
                self.mismatch = e.detail
            self.refused(e.reason, e.detail)
            return None
        if msg.learner == self.learner and msg.version <= current:
            self.received.count("duplicate")  # the periodic re-send of what we hold
            return None
        if not self.trust.may_switch_to(msg.learner):
            self.refused("other_learner", f"weights of {msg.learner} while {self.learner} lives")
            return None
        if msg.learner != self.learner and self.learner:
            log.info("learner %s replaces %s (gone)", msg.learner, self.learner)
        self.received.count("accepted")
        with self.trust.lock:
            self.trust.learner = msg.learner
        return msg


class Credit:
    """This worker's credit from the learner: how many transitions it may have sent."""

    def __init__(self, worker: str, trust: Trust):
        self.worker = worker
        self.trust = trust
        self.cond = threading.Condition()
        self.epoch: tuple[str, int] = ("", 0)
        self.limit = 0
        self.sent = 0  # in the current epoch
        self.received = Received("credit message")
        self.refused = self.received.refused
        self.fresh = wire.Freshness()  # per learner, the last grant counter taken
        # Credit came signed while this worker has no secret: the learner refuses everything it
        # sends (bad_signature), so waiting for credit waits forever.
        self.no_secret_for_signed_run = False
        trust.on_gone.append(self.void)

    def _signed_run(self) -> None:
        with self.cond:
            first, self.no_secret_for_signed_run = not self.no_secret_for_signed_run, True
        if first:
            log.error(
                "the learner signs its messages but this worker has no run secret: its "
                "transitions are refused (bad_signature); give it the run's secret (%s=FILE as "
                "`marl up` printed, <run-dir>/run.secret, or %s)",
                wire.SECRET_FILE_ENV,
                wire.SECRET_ENV,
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
        try:
            too_large(data, wire.MAX_CREDIT_BYTES)  # before the signature is computed
            self.trust.signer.check(key, data, tag)
            learner, counter, mine = wire.decode_credit_grant(data, self.worker)
        except wire.WireError as e:
            self.refused(e.reason, e.detail)
            return
        if not self.trust.learner:
            # Not yet acting with any learner's weights (a worker joining a running run hears
            # credit first): nothing to spend it on, nor anyone to prefer; the learner re-sends.
            self.received.count("before_weights")
            return
        if learner != self.trust.learner:  # only the learner whose weights we act with
            self.refused("other_learner", f"credit from {learner}")
            return
        why = self.fresh.admit(learner, counter)
        if why:  # a captured grant sent again: its limit is an old one
            self.refused(why, f"credit {counter} of {learner}, not newer than the last taken")
            return
        if mine is None:
            self.received.count("not_named")
            return
        self.received.count("accepted")
        epoch, limit = (learner, mine[0]), mine[1]
        with self.cond:
            if epoch != self.epoch:  # a new learner, or it saw us (re)join: count afresh
                self.epoch, self.sent = epoch, 0
            self.limit = limit
            self.cond.notify_all()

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


class BadData:
    """Transitions the env produced that a learner would refuse, dropped before sending and
    counted by reason; the first of each reason is logged."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def count(self, reason: str, n: int) -> None:
        if reason not in self.counts:
            log.warning(
                "the env produced bad data (%s): %d transition(s) dropped before sending; "
                "further ones are only counted (worker metrics: bad_data)",
                reason, n,
            )  # fmt: skip
        self.counts[reason] = self.counts.get(reason, 0) + n

    def snapshot(self) -> dict[str, int]:
        return dict(self.counts)


def too_large(data: bytes, most: int) -> None:
    if len(data) > most:
        raise wire.WireError("too_large", f"{len(data)} bytes > {most}")


def acting_teams(cfg: RunConfig, spec: EnvSpec) -> list[Team]:
    """The run's teams, for a process that acts without a person at the keyboard."""
    teams = resolve(cfg, spec)
    for team in teams:
        if registry.get(team.kind).interactive:
            raise ConfigError(
                f"team {team.name} is {team.kind}: a person plays through `marl play --human "
                "AGENT`, not in a worker or evaluator"
            )
    return teams


def acting_policy(cfg: RunConfig, role: str) -> JointPolicy:
    """Every team's policy for a worker (role: its id) or evaluator (EVALUATE): builds (so
    checks) the env, the roster, scripted functions and frozen checkpoints, each failure a
    one-line ConfigError."""
    spec = env_spec(cfg.env)
    return joint_policy(cfg.seed, spec, acting_teams(cfg, spec), role)


def load_weights(policy: JointPolicy, msg: wire.WeightsMsg) -> None:
    policy.load(msg.teams, msg.version)
    policy.set_progress(msg.steps)


class StopInbox:
    """ctl/stop, checked: signed (with a secret) and from the learner this process follows."""

    def __init__(self, stop: StopFlag, trust: Trust):
        self.stop = stop
        self.trust = trust
        self.received = Received("stop message")

    def offer(self, key: str, data: bytes, tag: bytes | None = None) -> None:
        try:
            too_large(data, wire.MAX_CTL_BYTES)  # before the signature is computed
            self.trust.signer.check(key, data, tag)
            learner, reason = wire.decode_stop(data)
        except wire.WireError as e:
            self.received.refused(e.reason, e.detail)
            return
        if not self.trust.follows(learner):
            self.received.refused("other_learner", f"stop from {learner}")
            return
        self.received.count("accepted")
        self.stop.set(f"learner stopped: {reason}")


def listen(session: Any, keys: bus.Keys, trust: Trust, weights: WeightsInbox,
           stop_inbox: StopInbox) -> list[Any]:  # fmt: skip
    """What workers and the evaluator read: weights, ctl/stop and the learners' tokens. A
    message over its topic's size limit is refused before its payload is even copied."""
    return [
        bus.watch_alive(session, keys.alive_role("learner"), trust.on_alive),
        bounded(session, keys.weights, weights.offer, wire.MAX_MESSAGE_BYTES, weights.refused),
        bounded(
            session,
            keys.ctl("stop"),
            stop_inbox.offer,
            wire.MAX_CTL_BYTES,
            stop_inbox.received.refused,
        ),
    ]


def bounded(session: Any, key: str, offer: Callable[[str, bytes, bytes | None], None],
            most: int, refused: OncePerReason) -> Any:  # fmt: skip
    """A signed subscription whose messages over `most` bytes are counted too_large."""

    def oversize(k: str, n: int) -> None:
        refused("too_large", f"{n} bytes > {most} on {k[:120]}")

    return bus.subscribe_bounded(session, key, offer, most, oversize)


def run(
    cfg: RunConfig,
    link: bus.Link,
    run_name: str,
    worker: str,
    envs: int,
) -> int:
    if not wire.valid_name(worker):
        raise ConfigError(f"--id {worker!r}: use 1-64 of A-Z a-z 0-9 _ . -")
    torch.set_num_threads(1)
    stop = StopFlag().install()
    keys = bus.Keys(run_name)
    policy = acting_policy(cfg, worker)
    spec = policy.spec
    trust = Trust(wire.Signer(load_secret()))
    weights = WeightsInbox(spec, policy, trust)
    credit = Credit(worker, trust)
    stop_inbox = StopInbox(stop, trust)
    session = bus.open_client(link)
    me = incarnation()
    try:
        entities = [
            *listen(session, keys, trust, weights, stop_inbox),
            bounded(
                session, keys.ctl("credit"), credit.offer, wire.MAX_CREDIT_BYTES, credit.refused
            ),
            bus.declare_token(session, keys.alive("worker", worker)),
        ]
        received = {"weights": weights.received, "credit": credit.received,
                    "stop": stop_inbox.received}  # fmt: skip
        pub = bus.data_publisher(session, keys.transitions(worker))
        metrics_pub = bus.metrics_publisher(session, keys.metrics(f"worker/{worker}"))
        log.info(
            "worker %s: %d x %s, waiting for weights on %s", worker, envs, spec.env, link.connect
        )
        if _await_weights(session, keys, weights, policy, stop) is None:
            return 130 if stop.signal is not None else 1
        log.info("got weights version %d", policy.version)
        venv = VectorEnv(cfg.env, spec, env_seeds(cfg.seed, worker, envs))
        rollout = Rollout(venv, policy, cfg.algo.n_step, cfg.algo.gamma)
        try:
            _loop(cfg, worker, me, rollout, weights, credit, pub, metrics_pub, stop, received)
        finally:
            venv.close()
        del entities
    finally:
        session.close()
    log.info("worker %s stopped: %s", worker, stop.reason)
    return 130 if stop.signal is not None else 0


def _await_weights(
    session: Any, keys: bus.Keys, weights: WeightsInbox, policy: JointPolicy, stop: StopFlag
) -> wire.WeightsMsg | None:
    """Loads weights newer than the policy's, by query (a late joiner gets the latest at once)
    or by the subscription; None when stopped or the learner trains another spec."""
    next_query = time.monotonic()
    last_log = time.monotonic()
    while not stop:
        if time.monotonic() >= next_query:
            for key, data, tag in bus.query_signed(session, keys.weights, timeout_s=1.0):
                weights.offer(key, data, tag)
            next_query = time.monotonic() + 1.0
        weights.arrived.wait(0.2)
        msg = weights.take(policy.version)
        if msg is not None:
            load_weights(policy, msg)
            return msg
        if weights.mismatch:
            log.error(
                "the learner of run %r trains another env spec or roster (%s): check --config",
                keys.run,
                weights.mismatch,
            )
            return None
        if time.monotonic() - last_log > WAIT_LOG_S:
            log.info("still waiting for the learner of run %r", keys.run)
            last_log = time.monotonic()
    return None


def _loop(
    cfg: RunConfig,
    worker: str,
    me: str,
    rollout: Rollout,
    weights: WeightsInbox,
    credit: Credit,
    pub: Any,
    metrics_pub: Any,
    stop: StopFlag,
    received: dict[str, Received],
) -> None:
    k = rollout.most  # one step yields at most this many transitions
    signer = weights.trust.signer
    key = str(pub.key_expr)
    batch_n = cfg.worker.batch_transitions
    pending: list[Transitions] = []
    pending_n = 0
    pending_credit = credit.state()[0]  # the epoch whose credit the pending batch spends
    episodes: list[tuple[int, tuple[float, ...]]] = []
    teams = rollout.policy.teams
    recent = {t.name: deque[float](maxlen=100) for t in teams}
    seq = 0
    last_report = time.monotonic()
    steps_at_report = 0

    bad_data = BadData()
    hello_at, hellos = -HELLO_EVERY_S, 0

    def hello() -> None:
        """Tell the learner this worker waits for credit (at most every HELLO_EVERY_S): it books
        and credits only ids a valid signed message came from, never a bare token."""
        nonlocal hello_at, hellos
        learner = weights.trust.live_learner()
        if not learner or time.monotonic() - hello_at < HELLO_EVERY_S:
            return
        hellos += 1
        data = wire.encode_hello(wire.HelloMsg(worker, me, learner, hellos, k))
        bus.put(pub, data, signer.tag(key, data))
        hello_at = time.monotonic()

    def flush() -> None:
        nonlocal pending, pending_n, episodes, seq
        if not pending_n:
            return
        t = concat(pending)
        # The env's own bad data, checked once per batch: dropped here, so no credit is spent
        # on what the learner would refuse.
        good, defects = wire.row_defects(t, cfg.env.obs_bound)
        for reason, count in defects.items():
            bad_data.count(reason, count)
        if defects:
            t = select(t, good)
        if len(t):
            msg = wire.TransitionMsg(
                worker, me, seq, rollout.steps - pending_n, t, episodes, k, pending_credit
            )
            data = wire.encode_transitions(msg)
            bus.put(pub, data, signer.tag(key, data))
            credit.spend(len(t), pending_credit)
            seq += 1
            episodes = []
        pending, pending_n = [], 0

    def report() -> None:
        """Metrics every worker.metrics_every_s, waiting for credit or not."""
        nonlocal last_report, steps_at_report
        now = time.monotonic()
        if now - last_report < cfg.worker.metrics_every_s:
            return
        rate = (rollout.steps - steps_at_report) / (now - last_report)
        rets = {name: round(float(np.mean(r)), 3) if r else None for name, r in recent.items()}
        log.info(
            "%d steps (%.0f/s), weights v%d, return(100) %s",
            rollout.steps,
            rate,
            rollout.policy.version,
            "  ".join(f"{name} {r}" for name, r in rets.items()),
        )
        record = {
            "steps": rollout.steps,
            "steps_per_s": round(rate, 1),
            "version": rollout.policy.version,
            "seq": seq,
            "return_recent": rets,
            "exploration": rollout.policy.exploration(),
            "received": {name: r.snapshot() for name, r in received.items()},
            "bad_data": bad_data.snapshot(),
            # "missing": the learner signs, this worker cannot, so all it sends is refused
            "secret": "missing" if credit.no_secret_for_signed_run else
                      "held" if signer.enabled else "none",
        }  # fmt: skip
        metrics_pub.put(wire.encode_json(record))
        last_report, steps_at_report = now, rollout.steps

    while not stop:
        msg = weights.take(rollout.policy.version)  # swap weights only between steps
        if msg is not None:
            load_weights(rollout.policy, msg)
        epoch, room = credit.state()
        if pending_n and epoch != pending_credit:
            flush()  # collected under the previous epoch's credit: sent as such
        if room - pending_n < k:
            flush()  # send what credit covers, then wait for more
            since = time.monotonic()
            last_log = since - WAIT_LOG_S  # the first line after WAIT_LOG_S, then every 2x
            hello()
            while not stop and not credit.wait(k, 0.5):
                hello()
                # A restarted learner's credit counts only once its weights are loaded.
                msg = weights.take(rollout.policy.version)
                if msg is not None:
                    load_weights(rollout.policy, msg)
                report()
                if time.monotonic() - last_log > 2 * WAIT_LOG_S:
                    why = "(is it running?)"
                    if credit.no_secret_for_signed_run:
                        why = ("(the learner signs its messages and this worker has no run "
                               "secret: its transitions are refused)")  # fmt: skip
                    log.info("no credit from the learner for %.0f s: waiting %s",
                             time.monotonic() - since, why)  # fmt: skip
                    last_log = time.monotonic()
            continue
        if not pending_n:
            pending_credit = epoch
        t, done = rollout.step()
        pending.append(t)
        pending_n += len(t)
        for e in done:
            if not all(math.isfinite(r) and abs(r) <= wire.MAX_ABS_RETURN for r in e.agent_returns):
                bad_data.count("bad_return", 1)
                continue
            episodes.append((e.length, e.agent_returns))
            for team in teams:
                recent[team.name].append(sum(e.agent_returns[i] for i in team.members))
        if pending_n >= batch_n:
            flush()
        report()
    flush()


def run_evaluator(
    cfg: RunConfig,
    link: bus.Link,
    run_name: str,
    out: Path | None,
) -> int:
    """Evaluate each new weight version (at most every eval.every_s) and publish the result;
    with `out`, also append it there and write it as TensorBoard scalars to tb/eval beside it."""
    torch.set_num_threads(1)
    stop = StopFlag().install()
    keys = bus.Keys(run_name)
    policy = acting_policy(cfg, EVALUATE)
    spec = policy.spec
    trust = Trust(wire.Signer(load_secret()))
    weights = WeightsInbox(spec, policy, trust)
    session = bus.open_client(link)
    started = time.monotonic()
    board = None
    if out is not None:
        board = tblog.TBLog(out.parent / "tb" / "eval", "evaluator TensorBoard")
    try:
        entities = [
            *listen(session, keys, trust, weights, StopInbox(stop, trust)),
            bus.declare_token(session, keys.alive("evaluator", incarnation())),
        ]
        pub = bus.metrics_publisher(session, keys.metrics("eval"))
        while not stop:
            msg = _await_weights(session, keys, weights, policy, stop)
            if msg is None:
                break
            result = evaluate(policy, cfg.env, spec, cfg.eval.episodes, cfg.eval.seed)
            record = {
                "version": msg.version,
                "updates": msg.updates,
                "time": time.time(),
                "wall_s": round(time.monotonic() - started, 1),
                **result,
            }
            pub.put(wire.encode_json(record))
            if out is not None:
                with out.open("a") as f:
                    f.write(json.dumps(record) + "\n")
            if board is not None:  # at the run's env-step clock, as the learner's scalars
                board.scalars(tblog.eval_scalars(record), msg.steps, record["time"])
                board.flush()  # one record per evaluation: on disk at once
            log.info("eval v%d: %s", policy.version, summary(result))
            stop.wait(cfg.eval.every_s)
        del entities
    finally:
        if board is not None:
            board.close()
        session.close()
    return 130 if stop.signal is not None else 0
