"""Where and how fast a learner computes: its device, its torch threads (measured while it
trains) and bf16 autocast on hardware whose matrix units pay for it."""

from __future__ import annotations

import contextlib
import os
import time

import torch

from marl_zenoh.config import ConfigError, LearnerConfig


def torch_threads(lc: LearnerConfig) -> int:
    """The learner's most torch threads: as configured, or every core this process may use, up
    to 8 (beyond that small MLPs gain little)."""
    if lc.threads:
        return lc.threads
    return max(1, min(8, len(os.sched_getaffinity(0))))


class ThreadTuner:
    """Chooses the learner's torch threads from what is free now, by measuring: more threads
    pay on idle cores and lose badly on busy ones (2 threads ran 15 updates/s where 1 ran 20
    with the cores shared). Every `every_s` it times `probe` updates with the other choice
    and keeps whichever ran faster. Only the time inside updates counts, not the waits for
    data between them."""

    def __init__(self, most: int, every_s: float = 30.0, probe: int = 10):
        self.choices = sorted({1, most})
        self.current = self.choices[-1]
        self.every_s, self.probe = every_s, probe
        self.rates: dict[int, float] = {}
        self.busy = 0.0  # seconds inside updates in this window
        self.count = 0
        self.trying: int | None = None  # the choice being probed
        self.last_probe = time.perf_counter()
        torch.set_num_threads(self.current)

    def after_update(self, seconds: float) -> None:
        """One update took `seconds`."""
        if len(self.choices) == 1:
            return
        self.count += 1
        self.busy += seconds
        if self.count < self.probe:
            return
        now = time.perf_counter()
        measured = self.trying if self.trying is not None else self.current
        self.rates[measured] = self.count / max(self.busy, 1e-9)
        if self.trying is not None:  # a probe ended: keep the faster
            self.current = max(self.rates, key=lambda c: self.rates[c])
            self.trying = None
            self.last_probe = now
        elif now - self.last_probe >= self.every_s or len(self.rates) < len(self.choices):
            self.trying = next(c for c in self.choices if c != self.current)
        torch.set_num_threads(self.trying if self.trying is not None else self.current)
        self.count, self.busy = 0, 0.0


def learner_device(lc: LearnerConfig) -> torch.device:
    if lc.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("learner.device = 'cuda' but torch sees no CUDA device")
    if lc.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(lc.device)


def describe(device: torch.device, bf16: bool) -> str:
    """Where the updates run, for the learner's log and status: "cpu, fp32", "cuda (NVIDIA
    H100 80GB HBM3), bf16 autocast"."""
    where = str(device)
    if device.type == "cuda":
        where += f" ({torch.cuda.get_device_name(device)})"
    return f"{where}, {'bf16 autocast' if bf16 else 'fp32'}"


def bf16_hardware(device: torch.device) -> bool:
    """Whether `device` has bf16 matrix units that make autocast pay."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    cpu = torch.cpu
    return bool(cpu._is_amx_tile_supported() or cpu._is_avx512_bf16_supported())


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager[object]:
    """bf16 autocast for one update's forward and backward passes (entered anew each update:
    autocast caches casts of the weights, which the optimiser then changes in place)."""
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)
