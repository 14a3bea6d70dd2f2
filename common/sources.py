"""Where a learner's updates draw their data from, behind one interface.

A DataSource takes in transitions, says whether an update may draw now, hands out the
update's rows, and says how many transitions may have been inserted in all so far: workers
are granted credit up to the smallest such limit of the run's sources, so no source is
flooded beyond what it can use. `ReplaySource` is the off-policy one: uniform replay held at
a samples-per-insert rate, the way Reverb's rate limiter does. An on-policy source (a rollout
queue with a staleness bound, used for a few epochs and dropped) implements the same calls.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from marl_zenoh.config import RunConfig
from marl_zenoh.replay import JointReplay, Transitions
from marl_zenoh.specs import EnvSpec

Draw = tuple[Transitions, Transitions | None]
"""One update's rows: the batch, and the latest transitions where a team infers policies."""


class DataSource(Protocol):
    inserted: int
    """Transitions taken in so far, in all."""

    def add(self, t: Transitions) -> None: ...

    def ready(self, updates: int) -> bool:
        """Whether the next update may draw, after `updates` updates in all."""
        ...

    def draw(self) -> Draw: ...

    def insert_limit(self, updates: int) -> int:
        """How many transitions may have been inserted in all, after `updates` updates."""
        ...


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
    team to train, data is only counted and workers run free.

    `infers`: also draw batch_size rows of the last algo.infer_window transitions, for the
    teams that infer the others' policies."""

    def __init__(self, cfg: RunConfig, spec: EnvSpec, trains: bool, infers: bool):
        self.cfg, self.trains, self.infers = cfg, trains, infers
        self.replay = JointReplay(spec, cfg.replay.capacity)
        self.rng = np.random.default_rng(cfg.seed + 2)
        self.inserted = 0
        # Where the replay now held began filling: the ratio counts from here. Zero, unless a
        # checkpoint was resumed without its replay, which then refills from scratch.
        self.base_inserted = 0
        self.base_sampled = 0
        self.lock = threading.Lock()  # the replay, between a prefetching thread and add()
        self.prefetcher = Prefetcher(self.sample, self.lock) if cfg.learner.prefetch else None

    def add(self, t: Transitions) -> None:
        with self.lock:
            self.replay.add(t)
        self.inserted += len(t)

    def sample(self) -> Draw:
        n, rng = self.cfg.algo.batch_size, self.rng
        batch = self.replay.sample(n, rng)
        window = self.cfg.algo.infer_window
        return batch, self.replay.sample_recent(n, window, rng) if self.infers and window else None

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
