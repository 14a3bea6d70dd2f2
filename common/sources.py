"""Where a learner's updates draw their data from.

Every transition goes to every source. Each source says whether an update may draw now,
hands out the update's rows, and bounds how far the workers may run ahead: they are granted
credit up to the smallest such limit of the run's sources (LearnerCore.insert_limit), so no
source is flooded beyond what it can use. `ReplaySource` serves the off-policy teams: uniform
(or prioritized) replay held at a samples-per-insert rate, the way Reverb's rate limiter does.
`RolloutSource` serves one on-policy team: a queue of fresh transitions with a staleness
bound, each batch used for the team's epochs and then dropped.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from marl_zenoh.config import RunConfig
from marl_zenoh.replay import JointReplay, Prioritized, Transitions, concat, select
from marl_zenoh.specs import EnvSpec


class Draw(NamedTuple):
    """One update's rows."""

    batch: Transitions
    recent: Transitions | None
    """The latest transitions, where a team infers policies."""
    rows: Prioritized | None
    """With replay.prioritized: the batch's slots and importance weights."""


class Prefetcher:
    """Samples and prepares the next batch in a thread while an update runs. The replay is
    locked while a batch is gathered and while transitions are added, so no batch holds a
    half-written row."""

    def __init__(self, sample: Callable[[], Draw], lock: threading.Lock):
        self.sample, self.lock = sample, lock
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="prefetch")
        self.next: Future[Draw] | None = None

    def _locked(self) -> Draw:
        with self.lock:
            return self.sample()

    def take(self) -> Draw:
        batch = self.next.result() if self.next is not None else self._locked()
        self.next = self.pool.submit(self._locked)
        return batch

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class ReplaySource:
    """Uniform replay at learner.samples_per_insert: an update draws while the samples drawn
    (batch_size per update) stay within samples_per_insert times the transitions inserted past
    learning_starts, and inserts may run insert_slack ahead of what that ratio allows. With no
    team to train from it (only on-policy or fixed kinds), data is only counted, not stored,
    and workers run free of its ratio.

    replay.prioritized: batches are drawn in proportion to the rows' priorities, with
    importance weights at beta (beta_at), and `prioritize` writes the update's TD errors back.
    With prefetching the next batch is drawn while an update runs, so an update's priorities
    reach the tree after the next batch was drawn and steer the one after it: a lag of one
    update (without prefetching, none). The sum tree is locked with the replay.

    `infers`: also draw batch_size rows of the last algo.infer_window transitions, for the
    teams that infer the others' policies."""

    def __init__(self, cfg: RunConfig, spec: EnvSpec, trains: bool, infers: bool):
        self.cfg, self.trains, self.infers = cfg, trains, infers
        self.replay = JointReplay(spec, cfg.replay.capacity, trains and cfg.replay.prioritized)
        self.rng = np.random.default_rng(cfg.seed + 2)
        self.inserted = 0
        # Where the replay now held began filling: the ratio counts from here. Zero, unless a
        # checkpoint was resumed without its replay, which then refills from scratch.
        self.base_inserted = 0
        self.base_sampled = 0
        self.lock = threading.Lock()  # the replay, between a prefetching thread and add()
        self.prefetcher = Prefetcher(self.sample, self.lock) if cfg.learner.prefetch else None

    def add(self, t: Transitions) -> None:
        if self.trains:
            with self.lock:
                self.replay.add(t)
        self.inserted += len(t)

    def sample(self) -> Draw:
        n, rng = self.cfg.algo.batch_size, self.rng
        rows = None
        if self.replay.tree is not None:
            rows = self.replay.sample_prioritized(n, rng, self.beta_at(self.inserted))
            batch = self.replay.gather(rows.idx)
        else:
            batch = self.replay.sample(n, rng)
        window = self.cfg.algo.infer_window
        recent = self.replay.sample_recent(n, window, rng) if self.infers and window else None
        return Draw(batch, recent, rows)

    def beta_at(self, env_steps: int) -> float:
        """The importance weights' exponent after `env_steps` of the run: replay.beta rising
        linearly to 1 over replay.beta_steps."""
        rc = self.cfg.replay
        progress = min(env_steps / rc.beta_steps, 1.0) if rc.beta_steps else 1.0
        return rc.beta + (1.0 - rc.beta) * progress

    def prioritize(self, rows: Prioritized, td_error: np.ndarray) -> None:
        """The drawn rows' new priorities, (|TD error| + epsilon)^alpha; a row overwritten
        since it was drawn keeps its own."""
        rc = self.cfg.replay
        priorities = (np.abs(td_error.astype(np.float64)) + rc.epsilon) ** rc.alpha
        with self.lock:
            self.replay.set_priorities(rows, priorities)

    def draw(self) -> Draw:
        return self.prefetcher.take() if self.prefetcher is not None else self.sample()

    def _since_base(self, updates: int) -> tuple[int, int]:
        """(transitions inserted, samples drawn) since the ratio's base."""
        sampled = updates * self.cfg.algo.batch_size
        return self.inserted - self.base_inserted, sampled - self.base_sampled

    def ready(self, updates: int) -> bool:
        lc = self.cfg.learner
        inserted, sampled = self._since_base(updates)
        if not self.trains or inserted < max(lc.learning_starts, 1):
            return False
        return sampled <= lc.samples_per_insert * (inserted - lc.learning_starts)

    def insert_limit(self, updates: int) -> int:
        lc = self.cfg.learner
        if not self.trains:
            return self.inserted + lc.insert_slack
        _, sampled = self._since_base(updates)
        allowed = lc.learning_starts + math.floor(sampled / lc.samples_per_insert)
        return self.base_inserted + allowed + lc.insert_slack

    def achieved_ratio(self, updates: int) -> float:
        """Samples drawn per transition inserted since learning started."""
        inserted, sampled = self._since_base(updates)
        after = inserted - self.cfg.learner.learning_starts
        return sampled / after if after > 0 else 0.0

    def close(self) -> None:
        """Stop the prefetching thread (an unfinished sample is dropped)."""
        if self.prefetcher is not None:
            self.prefetcher.close()
            self.prefetcher = None

    def state(self) -> dict[str, Any]:
        """The counters a checkpoint keeps (the replay itself goes beside it, if saved)."""
        return {"inserted": self.inserted, "base_inserted": self.base_inserted,
                "base_sampled": self.base_sampled, "rng": self.rng.bit_generator.state}  # fmt: skip

    def restore(self, counters: dict[str, Any], rng: Any, replay: Path, updates: int) -> None:
        """Counters from a checkpoint; the replay from `replay` where it was saved, else it
        refills from scratch, holding the ratio from here."""
        self.inserted = counters["inserted"]
        self.rng.bit_generator.state = rng
        if replay.exists():
            self.replay.load(replay)
            self.base_inserted, self.base_sampled = (
                counters["base_inserted"],
                counters["base_sampled"],
            )
        else:
            self.base_inserted = self.inserted
            self.base_sampled = updates * self.cfg.algo.batch_size


class RolloutSource:
    """The rollout queue of one on-policy team. Transitions acted with a policy more than
    `max_lag` of the team's iterations old are dropped and counted (by reason: "stale", or
    "unknown_version" for a version this learner never handed out, e.g. from before a
    restart), on arrival and again when a batch is drawn. A batch is ready at `rows`
    transitions and takes all queued ones; the queue holds at most twice `rows`, and workers
    are granted credit for its free room only: more workers fill bigger batches, never staler
    ones."""

    def __init__(self, rows: int, max_lag: int):
        self.rows, self.capacity, self.max_lag = rows, 2 * rows, max_lag
        self.parts: list[tuple[str, Transitions]] = []
        self.queued = 0
        self.used = 0  # ... trained on
        self.dropped: dict[str, int] = {}
        self.iterations = 0  # of the team, as last told
        self.iteration_of: dict[int, int] = {}  # weights version -> iterations when handed out
        self.first = -1  # the first version handed out here; -1 before any

    def published(self, version: int, iterations: int) -> None:
        """Weights `version` hold the team's policy after `iterations` iterations."""
        self.iterations = iterations
        self.iteration_of[version] = iterations
        if self.first < 0:
            self.first = version
        for v in [v for v, it in self.iteration_of.items() if it < iterations - self.max_lag]:
            del self.iteration_of[v]

    def _keep(self, t: Transitions) -> Transitions:
        """`t` less (and counting) its rows acted too long ago, or with a version this learner
        never handed out (from before it started, or not yet made)."""
        latest = max(self.iteration_of, default=-1)
        fresh = np.isin(t.version, np.fromiter(self.iteration_of, np.int64))
        unknown = (t.version < self.first) | (t.version > latest)
        self._count("unknown_version", int(unknown.sum()))
        self._count("stale", int((~fresh & ~unknown).sum()))
        return t if fresh.all() else select(t, np.flatnonzero(fresh))

    def _count(self, reason: str, n: int) -> None:
        if n:
            self.dropped[reason] = self.dropped.get(reason, 0) + n

    def add(self, t: Transitions, sender: str = "") -> None:
        t = self._keep(t)
        room = self.capacity - self.queued
        if len(t) > room:  # beyond the credit granted: only a misbehaving sender
            self._count("full", len(t) - room)
            t = select(t, slice(0, room))
        if len(t):
            self.parts.append((sender, t))
            self.queued += len(t)

    def ready(self) -> bool:
        return self.queued >= self.rows

    def draw(self) -> tuple[Transitions, np.ndarray] | None:
        """Every queued transition still fresh enough, and each one's successor (chains), or
        None where too few are left; the queue is emptied either way only in the first case."""
        parts = [(sender, self._keep(t)) for sender, t in self.parts]
        parts = [(sender, t) for sender, t in parts if len(t)]
        self.parts, self.queued = parts, sum(len(t) for _, t in parts)
        if self.queued < self.rows:
            return None
        self.parts, self.queued = [], 0
        t = concat([t for _, t in parts])
        senders = [sender for sender, part in parts for _ in range(len(part))]
        self.used += len(t)
        return t, chains(t, senders)

    def room(self) -> int:
        """Transitions the queue can take now: what workers may be granted beyond the
        transitions inserted so far."""
        return self.capacity - self.queued

    def state(self) -> dict[str, Any]:
        return {"queued": self.queued, "used": self.used, "dropped": dict(self.dropped)}


def chains(t: Transitions, senders: list[str]) -> np.ndarray:
    """For each row, the row that follows it in its episode (-1: none here): the next row of
    the same sender and env, where the episode did not end there and that row starts from the
    observation this one ended in (anything lost in between breaks the chain)."""
    out = np.full(len(t), -1, np.int64)
    last: dict[tuple[str, int], int] = {}
    before, after = [], []
    for r, (sender, env) in enumerate(zip(senders, t.env.tolist(), strict=True)):
        p = last.get((sender, env))
        if p is not None:
            before.append(p)
            after.append(r)
        last[(sender, env)] = r
    if not before:
        return out
    prev, succ = np.array(before), np.array(after)
    ok = ~(np.all(np.stack(t.term)[:, prev], axis=0) | t.trunc[prev])
    for obs, next_obs in zip(t.obs, t.next_obs, strict=True):
        ok &= np.all(next_obs[prev] == obs[succ], axis=1)
    out[prev[ok]] = succ[ok]
    return out
