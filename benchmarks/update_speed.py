"""Learner update speed alone: LearnerCore.update on a replay of random transitions, no env, no
bus. Two modes.

    python benchmarks/update_speed.py --config configs/simple_spread.toml --compare
        today's plain path (fp32, 1 torch thread, no prefetching, one critic at a time) against
        the default path (learner.threads, learner.precision, learner.prefetch and
        algo.batch_critics as configured: by default every free core, bf16 autocast where the
        CPU has bf16 units, the next batch prepared in a thread), alternating rounds on the
        same batches in one run, and prints
        RESULT config=<name> baseline_per_s=<x> new_per_s=<y> ratio=<y/x>

    python benchmarks/update_speed.py --config configs/simple_spread.toml \\
        --variant shared algo.share_params=true --variant plain algo.share_params=false
        one line per variant: UPDATES variant=<name> per_s=<x> (the default path with the
        overrides; the variants take turns, round by round, and the medians are printed)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as `marl` sets it, before torch loads
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_zenoh import config as config_mod  # noqa: E402
from marl_zenoh.compute import torch_threads  # noqa: E402
from marl_zenoh.learner import LearnerCore  # noqa: E402
from marl_zenoh.specs import env_spec  # noqa: E402
from tests.helpers import random_transitions  # noqa: E402

BASELINE = ["learner.precision=fp32", "learner.threads=1", "learner.prefetch=false",
            "algo.batch_critics=false"]  # fmt: skip


def make(path: str, sets: list[str]) -> tuple[LearnerCore, int]:
    cfg = config_mod.load(path, sets)
    spec = env_spec(cfg.env)
    core = LearnerCore(cfg, spec)
    core.add(random_transitions(50_000, spec, seed=0))
    return core, torch_threads(cfg.learner)


def rate(core: LearnerCore, threads: int, updates: int) -> float:
    if core.tuner is None:
        torch.set_num_threads(threads)
    else:
        torch.set_num_threads(core.tuner.current)
    for _ in range(3):  # warm-up
        core.update()
    start = time.perf_counter()
    for _ in range(updates):
        core.update()
    return updates / (time.perf_counter() - start)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--compare", action="store_true")
    ap.add_argument("--variant", nargs="+", action="append", default=[],
                    help="a name, then --set style overrides")  # fmt: skip
    ap.add_argument("--updates", type=int, default=30, help="per round")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    if a.compare:
        base, base_threads = make(a.config, BASELINE)
        new, new_threads = make(a.config, [])
        rates: dict[str, list[float]] = {"base": [], "new": []}
        for _ in range(a.rounds):  # alternate, so load changes hit both alike
            rates["base"].append(rate(base, base_threads, a.updates))
            rates["new"].append(rate(new, new_threads, a.updates))
        b, n = float(np.median(rates["base"])), float(np.median(rates["new"]))
        now = new.tuner.current if new.tuner else new_threads
        print(f"new path: up to {new_threads} threads ({now} at the end), bf16 {new.bf16}, "
              f"prefetch {new.source.prefetcher is not None}, device {new.device}")  # fmt: skip
        print(
            f"RESULT config={Path(a.config).stem} baseline_per_s={b:.1f} new_per_s={n:.1f} "
            f"ratio={n / b:.2f}"
        )
        new.close()
    variants = {name: make(a.config, sets) for name, *sets in a.variant}
    per_s: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(a.rounds if variants else 0):  # taking turns, as --compare does
        for name, (core, threads) in variants.items():
            per_s[name].append(rate(core, threads, a.updates))
    for name, (core, _) in variants.items():
        print(f"UPDATES variant={name} per_s={float(np.median(per_s[name])):.1f}")
        core.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
