"""What every process shares: logging, a stop flag set by SIGINT/SIGTERM, incarnation ids."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
import uuid
from collections import Counter
from types import FrameType

log = logging.getLogger("marl")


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
        return self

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


def incarnation() -> str:
    """Changes each time a process starts: tells a restarted peer from the one before."""
    return f"{int(time.time())}-{uuid.uuid4().hex[:8]}"


class OncePerReason:
    """Count events by reason and log the first of each reason only."""

    def __init__(self, what: str):
        self.what = what
        self.counts: Counter[str] = Counter()

    def __call__(self, reason: str, detail: str) -> None:
        self.counts[reason] += 1
        if self.counts[reason] == 1:
            log.warning(
                "%s refused (%s): %s; further ones are only counted", self.what, reason, detail
            )
