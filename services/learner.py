"""`marl learner`: owns replay and critics, trains at the configured replay ratio, publishes
versioned actor weights, grants workers credit, answers status queries."""

from __future__ import annotations

import json
import queue
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import bus, wire
from common import config as config_mod
from common.config import ConfigError, RunConfig
from common.learner import LearnerCore
from common.specs import env_spec
from services.runtime import OncePerReason, StopFlag, incarnation, log

INBOX_MESSAGES = 4096  # bounded; a full inbox blocks the callback: back-pressure, not growth
CREDIT_EVERY_S = 0.02
CREDIT_HEARTBEAT_S = 1.0
PUBLIC_WORKER_FIELDS = (
    "alive", "transitions", "last_seq", "gaps", "messages", "env_steps", "version", "lag", "limit",
)  # fmt: skip


@dataclass
class WorkerInfo:
    alive: bool = True
    incarnation: str = ""
    epoch: int = 0  # bumped at each (re)join; the worker restarts its credit count with it
    transitions: int = 0  # received from this id, all incarnations
    credited: int = 0  # received in the current epoch
    limit: int = 0  # credit: transitions this epoch may reach
    last_seq: int = -1
    gaps: int = 0  # messages missing in seq order
    messages: int = 0
    env_steps: int = 0
    lag: float = 0.0  # weight versions behind, last batch
    version: int = -1  # newest weight version stamped on its transitions

    def public(self) -> dict[str, Any]:
        """What the status query shows of a worker."""
        d = asdict(self)
        return {k: d[k] for k in PUBLIC_WORKER_FIELDS}


class Learner:
    def __init__(self, cfg: RunConfig, keys: bus.Keys, run_dir: Path, session: Any):
        self.cfg = cfg
        self.keys = keys
        self.run_dir = run_dir
        self.session = session
        self.spec = env_spec(cfg.env)
        self.core = LearnerCore(cfg, self.spec)
        self.incarnation = incarnation()
        self.workers: dict[str, WorkerInfo] = {}
        self.lock = threading.Lock()  # guards self.workers against the liveliness callback
        self.inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(INBOX_MESSAGES)
        self.rejected = OncePerReason("transition message")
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
        self.loss_count = 0
        self.rates = {"t": time.monotonic(), "inserted": 0, "updates": 0}  # window start
        self.last_rates = (0.0, 0.0)  # (updates/s, transitions/s) of the last full window
        self.done_reason = ""

    # --- bus wiring -------------------------------------------------------------------------
    def connect(self) -> None:
        s, k = self.session, self.keys
        self.weights_pub = bus.data_publisher(s, k.weights)
        self.credit_pub = bus.control_publisher(s, k.ctl("credit"))
        self.stop_pub = bus.control_publisher(s, k.ctl("stop"))
        self.metrics_pub = bus.metrics_publisher(s, k.metrics("learner"))
        self.entities = [
            bus.subscribe(s, k.all_transitions, lambda key, data: self.inbox.put((key, data))),
            bus.watch_alive(s, k.alive_role("worker"), self.on_alive),
            bus.serve(s, k.weights, lambda: self.weights_bytes or None),
            bus.serve(s, k.status, lambda: wire.encode_json(self.status())),
            bus.declare_token(s, k.alive("learner", self.incarnation)),
        ]

    def on_alive(self, key: str, alive: bool) -> None:
        worker = key.rsplit("/", 1)[-1]
        with self.lock:
            info = self.workers.get(worker)
            if alive and (info is None or not info.alive):
                # A join, or a return after the lease expired: a new credit epoch either way.
                info = info or WorkerInfo()
                info.alive, info.epoch, info.credited, info.limit = True, info.epoch + 1, 0, 0
                self.workers[worker] = info
                log.info("worker %s joined (%d alive)", worker, self.n_alive())
            elif not alive and info is not None and info.alive:
                info.alive = False
                log.info("worker %s left (%d alive)", worker, self.n_alive())

    def n_alive(self) -> int:
        return sum(w.alive for w in self.workers.values())

    # --- data in ------------------------------------------------------------------------------
    def handle(self, key: str, data: bytes) -> None:
        try:
            msg = wire.decode_transitions(data, self.spec)
        except wire.WireError as e:
            self.rejected(e.reason, f"{e.detail} (from {key})")
            return
        if key.rsplit("/", 1)[-1] != msg.worker:
            self.rejected("worker_mismatch", f"worker {msg.worker!r} published on {key}")
            return
        now_version = self.core.version
        if (msg.transitions.version > now_version).any() or (msg.transitions.version < 0).any():
            self.rejected("bad_version", f"weight versions outside [0, {now_version}] from {key}")
            return
        with self.lock:
            info = self.workers.setdefault(msg.worker, WorkerInfo(alive=False))
            if msg.incarnation != info.incarnation:
                if info.incarnation:
                    log.info("worker %s restarted (new incarnation)", msg.worker)
                info.incarnation, info.last_seq = msg.incarnation, -1
            if msg.seq <= info.last_seq:
                self.rejected("stale_seq", f"seq {msg.seq} after {info.last_seq} from {msg.worker}")
                return
            info.gaps += msg.seq - info.last_seq - 1
            info.last_seq = msg.seq
            n = len(msg.transitions)
            info.transitions += n
            info.credited += n
            info.messages += 1
            info.env_steps = msg.env_steps + n
            info.lag = float(now_version - msg.transitions.version.mean())
            info.version = int(msg.transitions.version.max())
            for _, rets in msg.episodes:
                self.returns.append(sum(rets))
                for team in self.teams:
                    self.team_returns[team.name].append(sum(rets[i] for i in team.members))
            self.episodes += len(msg.episodes)
        self.core.add(msg.transitions)

    def drain(self, timeout: float) -> int:
        handled = 0
        try:
            key, data = self.inbox.get(timeout=timeout) if timeout > 0 else self.inbox.get_nowait()
            while True:
                self.handle(key, data)
                handled += 1
                key, data = self.inbox.get_nowait()
        except queue.Empty:
            return handled

    # --- flow control ---------------------------------------------------------------------
    def grant_credit(self, force: bool) -> None:
        """Share what the replay ratio allows among live workers (Reverb-style rate limiting)."""
        with self.lock:
            alive = [w for w in self.workers.values() if w.alive]
            outstanding = sum(max(0, w.limit - w.credited) for w in alive)
            free = self.core.insert_limit() - self.core.inserted - outstanding
            changed = False
            if alive and free >= len(alive):
                share = free // len(alive)
                for w in alive:
                    w.limit = max(w.limit, w.credited) + share
                changed = True
            limits = {name: [w.epoch, w.limit] for name, w in self.workers.items() if w.alive}
        if changed or force:
            self.credit_pub.put(wire.encode_json({"learner": self.incarnation, "workers": limits}))

    # --- data out -------------------------------------------------------------------------
    def publish_weights(self) -> None:
        version, arrays = self.core.next_weights()
        msg = wire.WeightsMsg(
            version, self.core.updates, self.core.digest, self.incarnation, arrays,
            self.core.inserted,
        )  # fmt: skip
        self.weights_bytes = wire.encode_weights(msg)
        self.weights_pub.put(self.weights_bytes)

    def elapsed(self) -> float:
        return self.elapsed_before + time.monotonic() - self.started

    def status(self) -> dict[str, Any]:
        core = self.core
        dt = time.monotonic() - self.rates["t"]
        if dt < 1.0:  # a window just began: report the last full one
            updates_per_s, transitions_per_s = self.last_rates
        else:
            updates_per_s = round((core.updates - self.rates["updates"]) / dt, 2)
            transitions_per_s = round((core.inserted - self.rates["inserted"]) / dt, 1)
        with self.lock:
            workers = {name: w.public() for name, w in self.workers.items()}
            returns = list(self.returns)
            team_returns = {name: list(r) for name, r in self.team_returns.items()}
        return {
            "run": self.keys.run,
            "state": self.state(),
            "version": core.version,
            "updates": core.updates,
            "transitions": core.inserted,
            "replay_size": len(core.replay),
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
            "rejected": self.rejected.snapshot(),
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
        st = self.status()
        losses = (
            {k: v / self.loss_count for k, v in self.loss_sums.items()} if self.loss_count else {}
        )
        record = {**{k: v for k, v in st.items() if k != "workers"}, "losses": losses}
        record["workers_alive"] = sum(w["alive"] for w in st["workers"].values())
        record["gaps"] = sum(w["gaps"] for w in st["workers"].values())
        metrics_file.write(json.dumps(record) + "\n")
        metrics_file.flush()
        self.metrics_pub.put(wire.encode_json(record))
        self.loss_sums, self.loss_count = {}, 0
        self.last_rates = (st["updates_per_s"], st["transitions_per_s"])
        self.rates = {
            "t": time.monotonic(),
            "inserted": self.core.inserted,
            "updates": self.core.updates,
        }

    def checkpoint(self) -> None:
        self.core.save(self.run_dir / "checkpoint.pt", {"elapsed_s": self.elapsed()})

    # --- the loop -------------------------------------------------------------------------
    def budget_reached(self) -> str:
        lc = self.cfg.learner
        if lc.max_env_steps and self.core.inserted >= lc.max_env_steps:
            return f"step budget of {lc.max_env_steps} transitions reached"
        if lc.max_seconds and self.elapsed() >= lc.max_seconds:
            return f"time budget of {lc.max_seconds:.0f} s reached"
        return ""

    def run(self, stop: StopFlag) -> str:
        lc = self.cfg.learner
        self.publish_weights()
        last_credit = last_heartbeat = last_metrics = last_ckpt = time.monotonic()
        metrics_path = self.run_dir / "metrics.jsonl"
        with metrics_path.open("a") as metrics_file:
            while not stop:
                reason = self.budget_reached()
                if reason:
                    self.done_reason = reason
                    break
                # Updates first when the ratio allows, a slice at a time so data keeps flowing.
                did = 0
                slice_end = time.monotonic() + 0.02
                while self.core.ready() and time.monotonic() < slice_end:
                    for k, v in self.core.update().items():
                        self.loss_sums[k] = self.loss_sums.get(k, 0.0) + v
                    self.loss_count += 1
                    did += 1
                    if self.core.updates % lc.publish_every == 0:
                        self.publish_weights()
                self.drain(0 if did else 0.01)
                now = time.monotonic()
                if now - last_credit >= CREDIT_EVERY_S or not did:
                    force = now - last_heartbeat >= CREDIT_HEARTBEAT_S
                    self.grant_credit(force)
                    last_credit = now
                    if force:
                        last_heartbeat = now
                if now - last_metrics >= lc.metrics_every_s:
                    self.record_metrics(metrics_file)
                    last_metrics = now
                if lc.checkpoint_every_s and now - last_ckpt >= lc.checkpoint_every_s:
                    self.checkpoint()
                    last_ckpt = now
            self.done_reason = self.done_reason or stop.reason or "stopped"
            self.drain(0)
            self.record_metrics(metrics_file)
        self.checkpoint()
        self.stop_pub.put(wire.encode_json({"reason": self.done_reason}))
        return self.done_reason


def run(
    cfg: RunConfig,
    link: bus.Link,
    run_name: str,
    run_dir: Path,
    resume: bool,
) -> int:
    torch.set_num_threads(cfg.learner.threads)
    stop = StopFlag().install()
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt = run_dir / "checkpoint.pt"
    if not resume and ckpt.exists():
        raise ConfigError(
            f"{run_dir} already holds a run: pass --resume to continue it, or "
            "choose another --run-dir"
        )
    (run_dir / "config.json").write_text(json.dumps(config_mod.to_dict(cfg), indent=2))
    session = bus.open_client(link)
    try:
        learner = Learner(cfg, bus.Keys(run_name), run_dir, session)
        if resume:
            if not ckpt.exists():
                raise ConfigError(f"--resume: no checkpoint at {ckpt}")
            extra = learner.core.load(ckpt)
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
    return 130 if stop.signal is not None else 0
