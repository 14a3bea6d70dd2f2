"""TensorBoard event files: the writer's rules in process, then a short real run (router, learner,
worker and evaluator as OS processes) whose files TensorBoard's own reader reads back."""

from __future__ import annotations

import json
import logging
import math
import signal
import threading
from pathlib import Path

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from marl_zenoh import bus, tblog
from tests.helpers import learner_args, worker_args


def read_scalars(logdir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar under `logdir` as TensorBoard reads it: tag -> [(step, value)]."""
    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0})  # 0: keep every event
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_only_finite_numbers_are_written(tmp_path: Path) -> None:
    board = tblog.TBLog(tmp_path / "tb")
    values = {"a": math.nan, "b": 1, "c": None, "d": "3.0", "e": True, "f": math.inf,
              "g": np.float32(2.5), "h": 10**400, "": 1.0, "x" * 300: 1.0}  # fmt: skip
    assert board.scalars(values, step=7) == 2
    board.close()
    assert read_scalars(tmp_path / "tb") == {"b": [(7, 1.0)], "g": [(7, 2.5)]}
    assert board.skipped == len(values) - 2


def test_a_writer_that_fails_warns_and_goes_quiet(tmp_path: Path, caplog) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with caplog.at_level(logging.WARNING, "marl"):
        board = tblog.TBLog(blocker / "tb", "test board")  # cannot make a directory in a file
        assert not board.enabled and board.scalars({"a": 1.0}, 0) == 0
        board.close()
    assert "test board: cannot open" in caplog.text
    caplog.clear()

    board = tblog.TBLog(tmp_path / "tb")

    def broken(*args: object, **kwargs: object) -> None:
        raise OSError(28, "No space left on device")

    board.writer.add_scalar = broken
    with caplog.at_level(logging.WARNING, "marl"):
        assert board.scalars({"a": 1.0}, 0) == 0  # no exception reaches the caller
        assert board.scalars({"a": 1.0}, 1) == 0
    assert not board.enabled
    assert caplog.text.count("No space left on device") == 1
    board.close()


GROUPS = {
    "loss": ["speaker_0/critic_loss", "speaker_0/critic_loss2", "listener_0/actor_loss",
             "a/q_loss"],
    "q": ["speaker_0/q", "speaker_0/q2", "speaker_0/target", "a/q_pi"],
    "grad_norm": ["speaker_0/critic_grad", "speaker_0/actor_grad", "a/q_grad"],
    "train": ["all/lr_scale", "a/entropy", "a/alpha", "a+b/sub1/logits_sq"],
}  # fmt: skip


def test_metric_groups() -> None:
    for group, keys in GROUPS.items():
        assert [tblog.metric_group(k) for k in keys] == [group] * len(keys)


LEARNER_TAGS = {
    "loss/speaker_0/critic_loss", "loss/listener_0/critic_loss", "loss/speaker_0/actor_loss",
    "loss/listener_0/actor_loss", "q/speaker_0/q", "q/listener_0/q", "q/speaker_0/target",
    "grad_norm/speaker_0/critic_grad", "grad_norm/listener_0/actor_grad", "train/all/lr_scale",
    "rate/updates_per_s", "rate/transitions_per_s", "rate/messages_per_s", "rate/bytes_per_s",
    "replay/samples_per_insert", "replay/target_samples_per_insert", "replay/size",
    "return/all", "return/total", "learner/updates", "learner/version", "learner/episodes",
    "learner/workers_alive", "learner/gaps", "learner/rejected",
    "worker/w0/steps_per_s", "worker/w0/lag", "worker/w0/gaps", "worker/w0/alive",
}  # fmt: skip
EVAL_TAGS = {
    "eval/return", "eval/return_std", "eval/reach", "eval/distance", "eval/version",
    "eval/teams/all", "eval/agents/speaker_0", "eval/agents/listener_0",
}  # fmt: skip


def test_a_run_writes_event_files(procs, router, client, endpoint, small_config, tmp_path):
    run_dir = tmp_path / "run"
    keys = bus.Keys("default")
    heard = {name: threading.Event() for name in ("worker", "learner", "eval")}

    def on_learner(_key: str, data: bytes) -> None:
        # A learner record after the worker's metrics arrived: the learner had them as well.
        if heard["worker"].is_set() and json.loads(data)["updates"] > 0:
            heard["learner"].set()

    subs = [
        bus.subscribe(client, keys.metrics("worker/w0"), lambda k, d: heard["worker"].set()),
        bus.subscribe(client, keys.metrics("learner"), on_learner),
        bus.subscribe(client, keys.metrics("eval"), lambda k, d: heard["eval"].set()),
    ]
    learner = procs("learner", learner_args(small_config, endpoint, run_dir))
    worker = procs("w0", [*worker_args(small_config, endpoint, "w0"),
                          "--set", "worker.metrics_every_s=0.5"])  # fmt: skip
    evaluator = procs("eval", ["eval", "--config", str(small_config), "--connect", endpoint,
                               "--out", str(run_dir / "eval.jsonl")])  # fmt: skip
    for name, event in heard.items():
        assert event.wait(60), f"no {name} metrics:\n{learner.output()[-2000:]}"
    del subs

    learner.signal(signal.SIGINT)  # the learner's final record, then its stop reaches the rest
    assert learner.wait(30) == 130
    assert worker.wait(30) == 0 and evaluator.wait(30) == 0

    got = read_scalars(run_dir / "tb" / "learner")
    assert got.keys() >= LEARNER_TAGS, sorted(LEARNER_TAGS - got.keys())
    for tag, points in got.items():
        assert all(math.isfinite(v) for _, v in points), tag
    steps = [s for s, _ in got["learner/updates"]]
    assert steps == sorted(steps) and steps[-1] > 0  # the env-step clock
    assert got["learner/updates"][-1][1] > 0 and got["worker/w0/steps_per_s"][-1][1] > 0

    evals = read_scalars(run_dir / "tb" / "eval")
    assert evals.keys() >= EVAL_TAGS, sorted(EVAL_TAGS - evals.keys())
    assert all(math.isfinite(v) for points in evals.values() for _, v in points)
    # The JSONL files are as before, beside the event files.
    records = [json.loads(line) for line in (run_dir / "eval.jsonl").read_text().splitlines()]
    assert len(evals["eval/return"]) == len(records)
    assert [v for _, v in evals["eval/return"]] == pytest.approx([r["return"] for r in records])
    metrics = (run_dir / "metrics.jsonl").read_text().splitlines()
    assert json.loads(metrics[-1])["state"] == "done"
    assert len(got["learner/updates"]) == len(metrics)


def test_an_on_policy_teams_queue_and_metrics_have_their_tags() -> None:
    queue = {"queued": 5, "used": 3200, "dropped": {"stale": 7}}
    record = {"losses": {"speaker_0/clip_fraction": 0.1, "speaker_0/value_loss": 0.2,
                         "speaker_0/actor_grad": 0.3, "all/batch_rows": 3200.0},
              "rollouts": {"all": queue}}  # fmt: skip
    tags = tblog.learner_scalars(record, {}, {})
    assert tags["rollout/all/dropped_stale"] == 7 and tags["rollout/all/used"] == 3200
    assert {"train/speaker_0/clip_fraction", "loss/speaker_0/value_loss",
            "grad_norm/speaker_0/actor_grad", "train/all/batch_rows"} <= set(tags)  # fmt: skip
