"""What the test modules share besides fixtures (those are in conftest.py): paths, waits and
status queries, `marl` commands as processes and their arguments, and builders derived from
the transition schema (marl_zenoh.replay.FIELDS) and the roster. No test module imports
another: what two of them need is here."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from marl_zenoh import config
from marl_zenoh.algorithms.maddpg import MADDPG
from marl_zenoh.learner import joint_update
from marl_zenoh.replay import Field, Transitions, build
from marl_zenoh.roster import Team, resolve
from marl_zenoh.specs import AgentSpec, EnvSpec

ROOT = Path(__file__).resolve().parents[1]

# ---------------------------------------------------------------------------------------------
# ports, waits and the learner's status


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate: Callable[[], Any], timeout: float, what: str, every: float = 0.1) -> Any:
    """Poll `predicate` until it returns something truthy; fail with `what` after `timeout`."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(every)


def status(session: Any, run: str = "default") -> dict[str, Any] | None:
    from marl_zenoh import bus

    for _, data in bus.query(session, bus.Keys(run).status, timeout_s=1.0):
        return dict(json.loads(data))
    return None


def until(session: Any, pred: Any, what: str, timeout: float = 60) -> dict[str, Any]:
    """The learner's status once `pred` holds of it."""

    def check() -> dict[str, Any] | None:
        st = status(session)
        return st if st and pred(st) else None

    return wait_for(check, timeout, what)  # type: ignore[no-any-return]


class WorkerMetrics:
    """The latest metrics of each worker, as the test's client sees them."""

    def __init__(self, session: Any):
        from marl_zenoh import bus

        self.latest: dict[str, dict[str, Any]] = {}
        self.sub = bus.subscribe(session, "marl/default/metrics/worker/*", self.on)

    def on(self, key: str, data: bytes) -> None:
        from marl_zenoh import control

        self.latest[key.rsplit("/", 1)[-1]] = control.decode_json(data)

    def received(self, worker: str, topic: str) -> dict[str, int]:
        return dict(self.latest.get(worker, {}).get("received", {}).get(topic, {}))


# ---------------------------------------------------------------------------------------------
# `marl` as a process


def marl(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    """A `marl` command run to its end, its output captured."""
    return subprocess.run([sys.executable, "-m", "marl_zenoh.services.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


def assert_clean_error(out: subprocess.CompletedProcess[str], message: str) -> None:
    """Exit code 2, no traceback, one error line holding `message`."""
    assert out.returncode == 2, out
    assert "Traceback" not in out.stderr
    errors = [line for line in out.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and message in errors[0], out.stderr


def learner_args(cfg: Path, endpoint: str, run_dir: Path, *extra: str) -> list[str]:
    return ["learner", "--config", str(cfg), "--connect", endpoint, "--run-dir", str(run_dir),
            *extra]  # fmt: skip


def worker_args(cfg: Path, endpoint: str, ident: str) -> list[str]:
    return ["worker", "--config", str(cfg), "--connect", endpoint, "--id", ident]


# Short budgets for the fault tests: the learner marks a worker silent after 2 s (5 s by
# default), and workers publish their metrics every 0.5 s.
FAST = ["--set", "learner.worker_timeout_s=2.0", "--set", "worker.metrics_every_s=0.5"]


def fast_learner_args(cfg: Path, endpoint: str, run_dir: Path, *extra: str) -> list[str]:
    """learner_args with the FAST budgets."""
    return learner_args(cfg, endpoint, run_dir, *FAST, *extra)


def fast_worker_args(cfg: Path, endpoint: str, ident: str) -> list[str]:
    """worker_args with the FAST budgets."""
    return [*worker_args(cfg, endpoint, ident), *FAST]


# The run secret of the signed-run tests (the `secret` fixture puts it in the environment).
SECRET = "chaos-test-secret"

# ---------------------------------------------------------------------------------------------
# builders from the transition schema and the roster

# A speaker-listener-shaped spec with Box actions (speaker: 3 observations, 3 actions;
# listener: 11 and 5).
SPEC = EnvSpec(
    "test",
    25,
    (AgentSpec("speaker", 3, 3, False), AgentSpec("listener", 11, 5, False)),
)


def random_transitions(
    n: int, spec: EnvSpec, seed: int = 0, ensemble: int = 1, one_hot: bool = False
) -> Transitions:
    """n random but well-formed joint transitions: every field of the schema filled with values
    of its kind (soft actions in the simplex, 1-3 step spans, some terminations, sub-policy
    indices below `ensemble`: all 0 by default). With `one_hot`, the actions of categorical
    agents are one-hot per component, as executed actions are stored (Box ones stay soft)."""
    rng = np.random.default_rng(seed)

    def make(f: Field, agent: AgentSpec | None) -> np.ndarray:
        shape = f.shape(n, agent)
        if f.name == "act" and one_hot and agent is not None and agent.discrete:
            return np.concatenate(
                [np.eye(k, dtype=np.float32)[rng.integers(0, k, n)] for k in agent.segments],
                axis=1,
            )
        if f.name == "act":
            x = rng.random(shape).astype(np.float32)
            return x / x.sum(axis=1, keepdims=True)
        if f.name == "steps":
            return rng.integers(1, 4, n).astype(np.uint8)
        if f.name == "version":
            return np.zeros(n, np.int64)
        if f.name == "env":
            return np.zeros(n, np.uint16)
        if f.name == "policy_index":
            return (
                rng.integers(0, ensemble, n).astype(np.uint8)
                if ensemble > 1
                else np.zeros(n, np.uint8)
            )
        if f.boolean:
            return rng.random(shape) < (0.2 if f.per_agent else 0.1)
        return rng.normal(size=shape).astype(np.float32)

    return build(spec, make)


def teams(spec: EnvSpec, roster: dict[str, Any] | None = None, **algo: Any) -> list[Team]:
    """The teams of a run on `spec` with these [algo] settings (and roster, if given)."""
    cfg = config.from_dict({"algo": algo, "roster": roster or {}})
    return resolve(cfg, spec)


def maddpg(spec: EnvSpec, seed: int = 0, **algo: Any) -> MADDPG:
    """A maddpg (or algo name=...) learner of every agent of `spec`."""
    return MADDPG(spec, teams(spec, **algo)[0], seed)


def update(learner: Any, sample: Transitions) -> dict[str, float]:
    """One update of a learner that owns every agent."""
    return joint_update([learner], sample)
