"""Shared fixtures: free loopback ports, real `marl` processes that are always cleaned up, a
client session to watch a run, the run secret of signed runs. Every test that uses the
process fixtures is marked `process` (pyproject.toml's tiers). Plain helpers are in
tests/helpers.py."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from marl_zenoh import signing
from tests.helpers import ROOT, SECRET, free_port, wait_for
from tests.helpers import status as status  # re-exported: modules that import it from here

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

# A test that uses any of these (directly or through another fixture) starts a router or
# `marl` processes.
PROCESS_FIXTURES = frozenset({"procs", "router", "client"})


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if PROCESS_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.process)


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


@pytest.fixture
def secret(monkeypatch: pytest.MonkeyPatch) -> signing.Signer:
    """Every process this test starts holds the run secret (the procs inherit os.environ)."""
    monkeypatch.setenv(signing.SECRET_ENV, SECRET)
    return signing.Signer(SECRET.encode())
