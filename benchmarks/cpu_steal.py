"""The share of this machine's CPU time that its host took (steal) while a benchmark ran.

On a virtual machine the hypervisor may run other guests on our cores; Linux counts the time a
vCPU wanted to run and could not as steal, in /proc/stat. A run made while the host took a
large share makes fewer env steps and updates in its wall budget than its peers, so its
figures are not comparable with theirs: the benchmarks record the share beside their results
and warn when it is above WARN.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

WARN = 0.05


def cpu_times() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs since boot; None without a Linux /proc/stat."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    if fields[:1] != ["cpu"] or len(fields) < 9:
        return None
    values = [int(x) for x in fields[1:9]]  # user nice system idle iowait irq softirq steal
    return values[7], sum(values)


def call(cmd: list[str], record: Path, **kwargs: Any) -> int:
    """subprocess.call(cmd, **kwargs); the share of CPU time the host stole meanwhile goes to
    the JSON file `record` (read back by `recorded`), with a warning above WARN."""
    before = cpu_times()
    code = subprocess.call(cmd, **kwargs)
    after = cpu_times()
    share = None
    if before is not None and after is not None and after[1] > before[1]:
        share = (after[0] - before[0]) / (after[1] - before[1])
        if share > WARN:
            print(f"warning: the host took {share:.0%} of this machine's CPU time during the "
                  "run (steal): its figures are not comparable with runs made without",
                  file=sys.stderr, flush=True)  # fmt: skip
    record.parent.mkdir(parents=True, exist_ok=True)
    record.write_text(json.dumps({"cpu_steal": share}))
    return code


def recorded(record: Path) -> float | None:
    """The share `call` recorded in `record`; None when not known (or never recorded)."""
    try:
        return json.loads(record.read_text())["cpu_steal"]
    except (OSError, ValueError, KeyError):
        return None


def versions() -> dict[str, str]:
    """The releases a result depends on (the env package's above all: mpe2 renames and
    changes scenarios between releases), recorded beside every benchmark's figures."""
    from importlib import metadata

    out = {}
    for name in ("mpe2", "vmas", "pettingzoo", "torch", "numpy", "eclipse-zenoh"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out
