"""Shared fixtures: free loopback ports, real `marl` processes that are always cleaned up, a
client session to watch a run."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]

# A tiny but real speaker-listener run: trains in seconds on 2 cores.
SMALL_RUN = """
seed = 0
[env]
name = "simple_speaker_listener_v4"
[algo]
hidden = 32
batch_size = 64
n_step = 2  # the workers fold 2-step transitions: exercised through the wire and the learner
[replay]
capacity = 50000
[learner]
samples_per_insert = 4.0
learning_starts = 500
insert_slack = 2000
publish_every = 5
metrics_every_s = 0.5
checkpoint_every_s = 0.0
[worker]
envs = 2
batch_transitions = 50
[eval]
episodes = 10
every_s = 1.0
"""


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


class Proc:
    """A `marl` subcommand as a real OS process with its output in a log file."""

    def __init__(self, name: str, args: list[str], log_dir: Path):
        self.name = name
        self.log = log_dir / f"{name}.log"
        self._file = self.log.open("wb")
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "marl_zenoh.services.cli", *args],
            cwd=ROOT,
            stdout=self._file,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            start_new_session=True,
        )

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} did not exit:\n{self.output()[-2000:]}") from None

    def signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)

    def kill(self) -> None:
        if self.popen.poll() is None:
            os.killpg(self.popen.pid, signal.SIGKILL)
            self.popen.wait(10)
        self._file.close()


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Callable[[str, list[str]], Proc]]:
    started: list[Proc] = []
    log_dir = tmp_path / "logs"
    log_dir.mkdir()

    def start(name: str, args: list[str]) -> Proc:
        p = Proc(name, args, log_dir)
        started.append(p)
        return p

    yield start
    for p in reversed(started):
        p.kill()


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """Small networks on shared cores: a second torch thread only contends (30x slower)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def small_config(tmp_path: Path) -> Path:
    path = tmp_path / "small.toml"
    path.write_text(SMALL_RUN)
    return path


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def router(procs: Callable[[str, list[str]], Proc], endpoint: str) -> Proc:
    p = procs("router", ["router", "--listen", endpoint])
    wait_for(lambda: "router ready" in p.output(), 30, "the router to listen")
    return p


@pytest.fixture
def client(router: Proc, endpoint: str) -> Iterator[Any]:
    from marl_zenoh import bus

    session = bus.open_client(bus.Link((endpoint,), wait_s=10))
    yield session
    session.close()


def status(session: Any, run: str = "default") -> dict[str, Any] | None:
    from marl_zenoh import bus

    for _, data in bus.query(session, bus.Keys(run).status, timeout_s=1.0):
        return dict(json.loads(data))
    return None
