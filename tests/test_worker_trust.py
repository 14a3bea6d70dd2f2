"""What a worker makes of the learner's control: credit before its first weights, credit from
another learner, and a signed run it holds no secret for."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from marl_zenoh import control, signing
from marl_zenoh.services.worker_inbox import Credit, Trust
from tests.helpers import wait_for

KEY = "marl/default/ctl/credit"


COUNTER = iter(range(1, 1 << 30))


def grant(learner: str, epoch: int = 1, limit: int = 500) -> bytes:
    """A grant as the learner sends it, each with the next counter."""
    return control.encode_credit(learner, next(COUNTER), {"w": [epoch, limit]})


def test_credit_before_weights_is_harmless(caplog: pytest.LogCaptureFixture) -> None:
    """A worker joining a running run hears credit before it has loaded any weights: nothing
    to refuse, nothing to warn about, and no credit taken from a learner it does not follow."""
    credit = Credit("w", Trust(signing.Signer(None)))
    with caplog.at_level(logging.WARNING, logger="marl"):
        credit.offer(KEY, grant("L1"))
        credit.offer(KEY, grant("L1"))
    assert credit.received.snapshot() == {"before_weights": 2}
    assert credit.refused.snapshot() == {}
    assert [r for r in caplog.records if r.levelno >= logging.WARNING] == []
    assert credit.state() == (("", 0), 0)


def test_credit_of_another_learner_is_refused_once_one_is_followed() -> None:
    trust = Trust(signing.Signer(None))
    credit = Credit("w", trust)
    credit.offer(KEY, grant("L1"))
    trust.learner = "L1"  # its weights were loaded
    credit.offer(KEY, grant("L1", 3, 800))
    credit.offer(KEY, grant("L2"))
    assert credit.refused.snapshot() == {"other_learner": 1}
    assert credit.received.snapshot() == {"before_weights": 1, "accepted": 1, "other_learner": 1}
    assert credit.state() == (("L1", 3), 800)


def test_worker_without_the_run_secret_says_its_transitions_are_refused(
    procs, router, endpoint: str, small_config: Path, tmp_path: Path, monkeypatch
) -> None:
    monkeypatch.delenv(signing.SECRET_FILE_ENV, raising=False)
    monkeypatch.setenv(signing.SECRET_ENV, "worker-trust-test-secret")
    procs("learner", ["learner", "--config", str(small_config), "--connect", endpoint,
                      "--run-dir", str(tmp_path / "run")])  # fmt: skip
    monkeypatch.delenv(signing.SECRET_ENV)
    w = procs("w0", ["worker", "--config", str(small_config), "--connect", endpoint, "--id", "w0"])
    wait_for(lambda: "has no run secret" in w.output(), 60, "the worker to say it has no secret")
    # Said once; the worker's wait for credit then names the cause instead of a dead learner.
    waiting = wait_for(
        lambda: [line for line in w.output().splitlines() if "no credit from the learner" in line],
        60,
        "the worker to wait for credit",
    )
    assert "is it running?" not in waiting[0] and "no run secret" in waiting[0], waiting[0]
    lines = [line for line in w.output().splitlines() if "ERROR" in line]
    assert len(lines) == 1, lines
    assert "bad_signature" in lines[0] and signing.SECRET_FILE_ENV in lines[0], lines[0]
    assert f"or {signing.SECRET_ENV})" in lines[0], lines[0]
