"""TensorBoard event files for a run, beside its JSONL records: `tensorboard --logdir runs`
reads them without any of this project's code.

The learner writes `<run-dir>/tb/learner`, the evaluator `tb/eval` beside its `--out` file.
Every scalar's step is the run's clock, the joint transitions inserted into replay (env steps),
so curves of the learner, the evaluator and a resumed learner line up. Writing is best effort:
the first failure is logged and turns the writer off; training goes on. A value that is not a
finite number (a NaN loss, a rate not known yet) is skipped, never written.
"""

from __future__ import annotations

import contextlib
import logging
import math
import numbers
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

log = logging.getLogger("marl")

FLUSH_SECS = 10  # how stale the files may get while a process runs; close() flushes the rest
MAX_TAG = 200  # characters; longer tags (odd worker ids, odd metrics) are skipped

# What a learner metric is, by its name without the agent label and a twin's digit suffix
# (MATD3's second critic reports critic_loss2, q2, ...).
_Q_NAMES = {"q", "q_pi", "target"}


def number(value: Any) -> float | None:
    """`value` as a float if it is a finite real number (numpy's too; bools are not), else
    None."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):  # an int too large for a float
        return None
    return x if math.isfinite(x) else None


class TBLog:
    """One event-file directory. `scalars` writes a step's values; nothing it does raises."""

    def __init__(self, logdir: Path, what: str = "TensorBoard"):
        self.logdir = logdir
        self.what = what
        self.written = 0
        self.skipped = 0  # values that were not finite numbers, or had unusable tags
        self.writer: Any = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            logdir.mkdir(parents=True, exist_ok=True)
            self.writer = SummaryWriter(str(logdir), flush_secs=FLUSH_SECS)
        except Exception as e:  # no tensorboard package, a read-only disk, a file in the way
            self._fail("cannot open", e)

    @property
    def enabled(self) -> bool:
        return self.writer is not None

    def _fail(self, doing: str, e: BaseException) -> None:
        log.warning(
            "%s: %s %s (%s: %s); event files are off for the rest of this process",
            self.what, doing, self.logdir, type(e).__name__, e,
        )  # fmt: skip
        writer, self.writer = self.writer, None
        if writer is not None:  # already failing: the first error is the one reported
            with contextlib.suppress(Exception):
                writer.close()

    def scalars(self, values: Mapping[str, Any], step: int, wall_time: float | None = None) -> int:
        """Write every finite number of `values` at `step`; how many were written."""
        if self.writer is None:
            return 0
        n = 0
        try:
            for tag, value in values.items():
                x = number(value)
                if x is None or not tag or len(tag) > MAX_TAG:
                    self.skipped += 1
                    continue
                self.writer.add_scalar(tag, x, global_step=int(step), walltime=wall_time)
                n += 1
        except Exception as e:  # the writer thread's error (disk full) surfaces here
            self._fail("cannot write to", e)
        self.written += n
        return n

    def flush(self) -> None:
        if self.writer is not None:
            try:
                self.writer.flush()
            except Exception as e:
                self._fail("cannot flush", e)

    def close(self) -> None:
        if self.writer is not None:
            try:
                self.writer.close()
            except Exception as e:
                self._fail("cannot close", e)
            self.writer = None


def _clean(part: str) -> str:
    """A name as one tag component: '/' would nest it deeper, spaces read badly."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", part) or "_"


def metric_group(key: str) -> str:
    """The TensorBoard section of one of the learner's update metrics ("speaker_0/critic_loss",
    "all/lr_scale"): loss, q, grad_norm, or train for the rest (lr scale, entropy, ...)."""
    name = key.rsplit("/", 1)[-1].rstrip("0123456789")
    if name == "loss" or name.endswith("_loss"):
        return "loss"
    if name.endswith("_grad") or name == "grad":
        return "grad_norm"
    if name in _Q_NAMES:
        return "q"
    return "train"


def learner_scalars(
    record: Mapping[str, Any],
    workers: Mapping[str, Mapping[str, Any]],
    reports: Mapping[str, Mapping[str, Any]],
    rates: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Tags and values of one learner metrics record (what metrics.jsonl holds), its per-worker
    books (`workers`, the status' workers) and the workers' own latest metrics (`reports`)."""
    out: dict[str, Any] = {}
    losses = record.get("losses")
    for key, v in losses.items() if isinstance(losses, Mapping) else ():
        out[f"{metric_group(key)}/{key}"] = v
    returns = record.get("return_recent")
    for team, v in returns.items() if isinstance(returns, Mapping) else ():
        out[f"return/{_clean(str(team))}"] = v
    out["return/total"] = record.get("return_recent_total")
    for field in ("updates_per_s", "transitions_per_s"):
        out[f"rate/{field}"] = record.get(field)
    for field, v in (rates or {}).items():
        out[f"rate/{field}"] = v
    out["replay/samples_per_insert"] = record.get("samples_per_insert")
    out["replay/target_samples_per_insert"] = record.get("target_samples_per_insert")
    out["replay/size"] = record.get("replay_size")
    for field in ("updates", "version", "episodes", "workers_alive", "gaps",
                  "non_finite_metrics"):  # fmt: skip
        out[f"learner/{field}"] = record.get(field)
    rollouts = record.get("rollouts")
    for team, q in rollouts.items() if isinstance(rollouts, Mapping) else ():
        if isinstance(q, Mapping):
            prefix = f"rollout/{_clean(str(team))}"
            out[f"{prefix}/queued"] = q.get("queued")
            out[f"{prefix}/used"] = q.get("used")
            dropped = q.get("dropped")
            for reason, n in dropped.items() if isinstance(dropped, Mapping) else ():
                out[f"{prefix}/dropped_{_clean(str(reason))}"] = n
    rejected = record.get("rejected")
    if isinstance(rejected, Mapping):
        out["learner/rejected"] = sum(v for v in rejected.values() if number(v) is not None)
    for name, w in workers.items():
        prefix = f"worker/{_clean(name)}"
        out[f"{prefix}/alive"] = 1.0 if w.get("alive") else 0.0
        out[f"{prefix}/lag"] = w.get("lag")
        out[f"{prefix}/gaps"] = w.get("gaps")
        report = reports.get(name)
        if report is not None and w.get("alive"):  # a gone worker's last report is stale
            out[f"{prefix}/steps_per_s"] = report.get("steps_per_s")
    return out


EVAL_SKIP = {"version", "updates", "time", "wall_s", "episodes", "steps"}


def eval_scalars(record: Mapping[str, Any]) -> dict[str, Any]:
    """Tags and values of one evaluation record: the summed return and its spread, the task's
    measures (reach, distance, ...) and the weight version; each per-team or per-agent table
    (teams, agents, teams_std, ...) as eval/<table>/<name>."""
    out: dict[str, Any] = {"eval/version": record.get("version")}
    for key, value in record.items():
        if key in EVAL_SKIP:
            continue
        if isinstance(value, Mapping):
            for name, v in value.items():
                out[f"eval/{_clean(str(key))}/{_clean(str(name))}"] = v
        else:
            out[f"eval/{_clean(str(key))}"] = value
    return out
