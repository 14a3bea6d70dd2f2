"""What every process shares: logging, a stop flag set by SIGINT/SIGTERM, the run secret,
incarnation ids."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
import uuid
from types import FrameType

log = logging.getLogger("marl")
PARENT_ENV = "MARL_PARENT_PID"  # set by `marl up` for its children


def setup_logging(component: str, level: str = "INFO") -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {component}[{os.getpid()}] %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )


class StopFlag:
    """Set by SIGINT or SIGTERM (or by code); the main loop polls or waits on it."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.reason = ""
        self.signal: int | None = None

    def install(self) -> StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        parent = os.environ.get(PARENT_ENV)
        if parent:  # started by `marl up`: do not outlive it, even if it was SIGKILLed
            threading.Thread(target=self._watch_parent, args=(int(parent),), daemon=True).start()
        return self

    def _watch_parent(self, pid: int) -> None:
        while not self.event.wait(1.0):
            if os.getppid() != pid:
                self.set(f"parent process {pid} exited")

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signum
        self.set(f"signal {signal.Signals(signum).name}")

    def set(self, reason: str) -> None:
        if not self.event.is_set():
            self.reason = reason
            self.event.set()

    def __bool__(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float) -> bool:
        return self.event.wait(timeout)


def load_secret() -> bytes | None:
    """The run secret signing weights and control (marl_zenoh.wire.Signer): MARL_RUN_SECRET, or
    the file MARL_RUN_SECRET_FILE names; None when neither is set. An unreadable or empty file
    is a one-line ConfigError."""
    from marl_zenoh.config import ConfigError
    from marl_zenoh.signing import SECRET_ENV, SECRET_FILE_ENV

    value = os.environ.get(SECRET_ENV, "")
    if value:
        return value.encode()
    path = os.environ.get(SECRET_FILE_ENV, "")
    if not path:
        return None
    try:
        with open(path, "rb") as f:
            text = f.read().strip()
    except OSError as e:
        raise ConfigError(f"{SECRET_FILE_ENV}={path}: {e.strerror}") from None
    if not text:
        raise ConfigError(f"{SECRET_FILE_ENV}={path}: the file is empty")
    return text


def incarnation() -> str:
    """Changes each time a process starts: tells a restarted peer from the one before. Its
    start time (ns since the epoch) comes first (signing.incarnation_time reads it back): which
    of two learners claimed a run first, whether a hello or a scale request is from before a
    receiver started."""
    return f"{time.time_ns()}-{uuid.uuid4().hex[:8]}"
