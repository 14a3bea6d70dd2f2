"""`marl worker`: steps K envs in lockstep with the latest actors, publishes stamped transition
batches within the credit the learner grants; `marl eval`: the same actors without noise.

What it takes in from the learner (weights, credit, stop) is services/worker_inbox.py's.
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marl_zenoh import bus, codec, control, plausible, signing, tblog, wire
from marl_zenoh.algorithms import registry
from marl_zenoh.config import ConfigError, RunConfig
from marl_zenoh.evaluation import evaluate
from marl_zenoh.receive import Receiver
from marl_zenoh.replay import Transitions, concat, select
from marl_zenoh.report import summary
from marl_zenoh.rollout import EVALUATE, JointPolicy, Rollout, env_seeds, joint_policy, open_envs
from marl_zenoh.roster import Team, resolve
from marl_zenoh.services.runtime import StopFlag, incarnation, load_secret, log
from marl_zenoh.services.worker_inbox import Credit, StopInbox, Trust, WeightsInbox, listen
from marl_zenoh.specs import EnvSpec, env_spec

WAIT_LOG_S = 5.0
HELLO_EVERY_S = 1.0  # while waiting for credit: the learner credits only ids it heard from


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
                reason,
                n,
            )
        self.counts[reason] = self.counts.get(reason, 0) + n

    def snapshot(self) -> dict[str, int]:
        return dict(self.counts)


class Reports:
    """A worker's metrics records: published on its metrics key, and the latest one answered
    to a get on that key, so a viewer that looks for less than worker.metrics_every_s
    (`marl monitor --once`) still sees it."""

    def __init__(self, session: Any, key: str):
        self.pub = bus.metrics_publisher(session, key)
        self.latest: bytes | None = None
        self.queryable = bus.serve(session, key, lambda: self.latest)

    def put(self, data: bytes) -> None:
        self.latest = data
        self.pub.put(data)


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


def run(
    cfg: RunConfig,
    link: bus.Link,
    run_name: str,
    worker: str,
    envs: int,
) -> int:
    if not codec.valid_name(worker):
        raise ConfigError(f"--id {worker!r}: use 1-64 of A-Z a-z 0-9 _ . -")
    torch.set_num_threads(1)
    stop = StopFlag().install()
    keys = bus.Keys(run_name)
    policy = acting_policy(cfg, worker)
    spec = policy.spec
    trust = Trust(signing.Signer(load_secret()))
    weights = WeightsInbox(spec, policy, trust)
    credit = Credit(worker, trust)
    stop_inbox = StopInbox(stop, trust)
    session = bus.open_client(link)
    me = incarnation()
    try:
        entities = [
            *listen(session, keys, trust, weights, stop_inbox),
            bus.subscribe_bounded(
                session,
                keys.ctl("credit"),
                credit.offer,
                credit.received.max_bytes,
                credit.received.oversize,
            ),
            bus.declare_token(session, keys.alive("worker", worker)),
        ]
        received: dict[str, Receiver[Any]] = {
            "weights": weights.received,
            "credit": credit.received,
            "stop": stop_inbox.received,
        }
        pub = bus.data_publisher(session, keys.transitions(worker))
        metrics_pub = Reports(session, keys.metrics(f"worker/{worker}"))
        log.info(
            "worker %s: %d x %s, waiting for weights on %s", worker, envs, spec.env, link.connect
        )
        if _await_weights(session, keys, weights, policy, stop) is None:
            return 130 if stop.signal is not None else 1
        log.info("got weights version %d", policy.version)
        venv = open_envs(cfg.env, spec, env_seeds(cfg.seed, worker, envs))
        rollout = Rollout(venv, policy, cfg.algo.n_step, cfg.algo.gamma)
        try:
            sent = _loop(
                cfg, worker, me, rollout, weights, credit, pub, metrics_pub, stop, received
            )
            # The last batch is still queued in the session, which closing would drop.
            flushed = bus.flush(session, keys.status)
            log.info(
                "stopped (%s): %d batches sent%s",
                stop.reason or "stopped",
                sent,
                "" if flushed or not sent else ", the last ones perhaps not delivered",
            )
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
    received: dict[str, Receiver[Any]],
) -> int:
    """Steps, sends and reports until stopped; the number of batches sent."""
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
        good, defects = plausible.row_defects(t, cfg.env.obs_bound)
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
            "secret": "missing"
            if credit.no_secret_for_signed_run
            else "held"
            if signer.enabled
            else "none",
        }
        metrics_pub.put(control.encode_json(record))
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
                        why = (
                            "(the learner signs its messages and this worker has no run "
                            "secret: its transitions are refused)"
                        )
                    log.info(
                        "no credit from the learner for %.0f s: waiting %s",
                        time.monotonic() - since,
                        why,
                    )
                    last_log = time.monotonic()
            continue
        if not pending_n:
            pending_credit = epoch
        t, done = rollout.step()
        pending.append(t)
        pending_n += len(t)
        for e in done:
            if not all(
                math.isfinite(r) and abs(r) <= plausible.MAX_ABS_RETURN for r in e.agent_returns
            ):
                bad_data.count("bad_return", 1)
                continue
            episodes.append((e.length, e.agent_returns))
            for team in teams:
                recent[team.name].append(sum(e.agent_returns[i] for i in team.members))
        if pending_n >= batch_n:
            flush()
        report()
    flush()
    return seq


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
    trust = Trust(signing.Signer(load_secret()))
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
                "steps": msg.steps,
                "time": time.time(),
                "wall_s": round(time.monotonic() - started, 1),
                **result,
            }
            pub.put(control.encode_json(record))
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
