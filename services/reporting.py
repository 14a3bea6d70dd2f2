"""What the learner tells people and tools: the status query's answer, the metrics records
(metrics.jsonl, the metrics topic, TensorBoard), and the run's recent returns and losses they
are made from. The learner feeds `Progress`; these functions read the learner whole (typed
Any: the learner imports this module)."""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from marl_zenoh import compute, control, tblog

# What a status query's rates span: more than the launcher's progress interval (5 s), so a
# run whose counters move in bursts (on-policy: a rollout's transitions, then an iteration)
# never reads 0/s on a line whose counters rose since the last. Metrics records keep their own
# window's rates.
RATE_SPAN_S = 10.0
RATE_SAMPLE_S = 0.5  # the counters are sampled at most this often


class Progress:
    """The last 100 training episodes' returns, per team (its agents' sum) and summed over
    every agent (which means something in cooperative tasks only); the losses and rates of
    the current metrics window; each worker's own latest metrics (metrics/worker/<id>)."""

    def __init__(self, teams: dict[str, tuple[int, ...]]):
        self.teams = teams
        self.returns: deque[float] = deque(maxlen=100)
        self.team_returns = {name: deque[float](maxlen=100) for name in teams}
        self.episodes = 0
        self.loss_sums: dict[str, float] = {}
        self.loss_counts: dict[str, int] = {}
        self.rates = {"t": time.monotonic(), "inserted": 0, "updates": 0}  # window start
        self.last_rates = (0.0, 0.0)  # (updates/s, transitions/s) of the last full window
        # (time, updates, inserted) samples: the oldest at least RATE_SPAN_S old where there is
        # one, then the newer ones; taken by the status queries (Zenoh's thread) and the
        # records (the learner's loop). From the start, as the window's.
        self.samples = deque([(self.rates["t"], 0, 0)])
        self.samples_lock = threading.Lock()
        self.reports: dict[str, dict[str, Any]] = {}
        self.ingest = (time.monotonic(), 0, 0)  # (time, messages in, bytes in) at the last record

    def counted_from(self, updates: int, inserted: int) -> None:
        """Rates from these counts on (a resumed learner's, restored from its checkpoint)."""
        now = time.monotonic()
        self.rates = {"t": now, "inserted": inserted, "updates": updates}
        with self.samples_lock:
            self.samples = deque([(now, updates, inserted)])

    def add_episodes(self, episodes: list[tuple[int, tuple[float, ...]]]) -> None:
        for _, rets in episodes:
            self.returns.append(sum(rets))
            for name, members in self.teams.items():
                self.team_returns[name].append(sum(rets[i] for i in members))
        self.episodes += len(episodes)

    def add_losses(self, metrics: dict[str, float]) -> None:
        for k, v in metrics.items():
            self.loss_sums[k] = self.loss_sums.get(k, 0.0) + v
            self.loss_counts[k] = self.loss_counts.get(k, 0) + 1

    def window_rates(self, updates: int, inserted: int, window_end: bool) -> tuple[float, float]:
        """(updates/s, transitions/s): with `window_end` (a record), of the metrics window
        ending now; otherwise (a status query) over the last RATE_SPAN_S."""
        now = time.monotonic()
        since, updates_then, inserted_then = self.sample(now, updates, inserted)
        if window_end:
            since = self.rates["t"]
            updates_then, inserted_then = int(self.rates["updates"]), int(self.rates["inserted"])
        dt = now - since
        if dt < 0.1:  # a window just begun (a record right after the last)
            return self.last_rates
        return (
            round((updates - updates_then) / dt, 2),
            round((inserted - inserted_then) / dt, 1),
        )

    def sample(self, now: float, updates: int, inserted: int) -> tuple[float, int, int]:
        """Takes the counters now (at most every RATE_SAMPLE_S); the sample to measure the
        last RATE_SPAN_S from (the start, until the run is that old)."""
        with self.samples_lock:
            if now - self.samples[-1][0] >= RATE_SAMPLE_S:
                self.samples.append((now, updates, inserted))
            while len(self.samples) > 1 and now - self.samples[1][0] >= RATE_SPAN_S:
                self.samples.popleft()
            return self.samples[0]


def status(learner: Any, window_end: bool = False) -> dict[str, Any]:
    """What the status query answers; `window_end`: the rates of the metrics window ending
    now (a query mid-window may get the last full window's)."""
    core, progress = learner.core, learner.progress
    updates_per_s, transitions_per_s = progress.window_rates(
        core.updates, core.inserted, window_end
    )
    with learner.lock:
        workers = {name: w.public() for name, w in learner.workers.items()}
        returns = list(progress.returns)
        team_returns = {name: list(r) for name, r in progress.team_returns.items()}
        inserted, replay_size = core.inserted, len(core.replay)
    out = {
        "run": learner.keys.run,
        "state": learner.state(),
        "version": core.version,
        "updates": core.updates,
        "transitions": inserted,
        "replay_size": replay_size,
        "replay_trains": core.source.trains,  # false: only on-policy or fixed teams
        "samples_per_insert": round(core.achieved_ratio(), 3),
        "target_samples_per_insert": learner.cfg.learner.samples_per_insert,
        "learning_starts": learner.cfg.learner.learning_starts,
        "updates_per_s": updates_per_s,
        "transitions_per_s": transitions_per_s,
        "episodes": progress.episodes,
        "return_recent": {
            name: round(float(np.mean(r)), 3) if r else None for name, r in team_returns.items()
        },
        "return_recent_total": round(float(np.mean(returns)), 3) if returns else None,
        "teams": {
            t.name: {"kind": t.kind, "agents": [learner.spec.names[i] for i in t.members]}
            for t in learner.teams
        },
        "workers": workers,
        "rejected": {**learner.rejected.snapshot(), **learner.refused_ids.snapshot()},
        "non_finite_metrics": learner.non_finite,
        "non_finite_weights": core.non_finite_weights,
        "rollouts": core.rollout_stats(),
        # Those dropped on arrival (too large, no room) included: every message counts.
        "messages_in": learner.messages_in,
        "unverified_tokens": len(learner.tokens),
        "elapsed_s": round(learner.elapsed(), 1),
        "env": learner.spec.env,
        "device": compute.describe(core.device, core.bf16),
        "spec": core.digest,
        "learner": learner.incarnation,
    }
    refusing = learner.refusing()
    if refusing:
        out["refusing"] = refusing
    return out


def record_metrics(learner: Any, metrics_file: Any) -> None:
    progress = learner.progress
    # Its own window's rates: with metrics_every_s under 1 s every window "just began", and
    # the rates stayed at the first window's (0) for the whole run.
    st = status(learner, window_end=True)
    # Each key's mean over the updates that reported it: replay updates and on-policy
    # iterations report different keys.
    losses = {k: v / progress.loss_counts[k] for k, v in progress.loss_sums.items()}
    record = {**{k: v for k, v in st.items() if k != "workers"}, "losses": losses}
    record["workers_alive"] = sum(w["alive"] for w in st["workers"].values())
    record["gaps"] = sum(w["gaps"] for w in st["workers"].values())
    record, bad = control.sanitize(record)  # a NaN loss is reported as null and counted
    learner.non_finite += bad
    record["non_finite_metrics"] = learner.non_finite
    record["write_errors"] = learner.write_errors
    try:  # a full disk costs the record on disk, not the run
        metrics_file.write(json.dumps(record, allow_nan=False) + "\n")
        metrics_file.flush()
    except OSError as e:
        learner.write_failed("metrics.jsonl", e)
    learner.metrics_pub.put(control.encode_json(record))
    try:
        record_tensorboard(learner, record, st)
    except OSError as e:
        learner.write_failed("TensorBoard events", e)
    progress.loss_sums, progress.loss_counts = {}, {}
    progress.last_rates = (st["updates_per_s"], st["transitions_per_s"])
    progress.rates = {
        "t": time.monotonic(),
        "inserted": learner.core.inserted,
        "updates": learner.core.updates,
    }


def record_tensorboard(learner: Any, record: dict[str, Any], st: dict[str, Any]) -> None:
    """The record's numbers, each worker's books and own metrics, and the ingest rates as
    TensorBoard scalars at the run's env-step clock."""
    progress = learner.progress
    now = time.monotonic()
    nbytes = sum(int(w["bytes"]) for w in st["workers"].values())
    then, messages, before = progress.ingest
    dt = max(now - then, 1e-9)
    rates = {
        "messages_per_s": max(0, learner.messages_in - messages) / dt,
        "bytes_per_s": max(0, nbytes - before) / dt,
    }
    progress.ingest = (now, learner.messages_in, nbytes)
    if learner.tb is None:
        return
    with learner.lock:
        reports = {name: dict(r) for name, r in progress.reports.items()}
    scalars = tblog.learner_scalars(record, st["workers"], reports, rates)
    learner.tb.scalars(scalars, st["transitions"])
