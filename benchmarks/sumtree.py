"""Prioritized replay's cost: the sum tree's sampling and update per row at 10k, 100k and 1M
slots, and one learner update with and without replay.prioritized.

    python benchmarks/sumtree.py --config configs/simple_spread.toml

First one line per tree size, the microseconds per row of a batch of --batch rows:
    TREE slots=<n> depth=<levels> sample_us_per_row=<x> update_us_per_row=<y>
"sample" is a prioritized draw from a full replay of that many rows (the tree's search for the
batch's stratified prefix sums, the priorities and the importance weights), "update" the
write-back of the batch's priorities (JointReplay.set_priorities: the overwrite guard, the
leaves and every parent up to the root). Both walk one node per level, so the cost per row
grows with log n (depth), not with n. Then the learner's update on the config, uniform and
prioritized taking turns round by round (benchmarks/update_speed.py's harness: a replay of 50k
random transitions), the medians, and the parts that differ measured alone: drawing a batch
(the prefetching thread's work, off the update's path when learner.prefetch is on) and writing
its priorities back (on it):
    UPDATE variant=<uniform|prioritized> ms=<x> draw_ms=<y>
    PRIORITIZE ms=<z>
    RESULT prioritized_over_uniform=<ratio>
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as `marl` sets it, before torch loads
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from update_speed import make, rate  # noqa: E402

from marl_zenoh.replay import JointReplay, empty  # noqa: E402
from marl_zenoh.specs import AgentSpec, EnvSpec  # noqa: E402

# One small agent: the replay's rows cost little memory at 1M, and the tree does not care.
TINY = EnvSpec("tiny", 25, (AgentSpec("a", 2, 2, False),))


def per_row_us(run: object, rows: int, seconds: float) -> float:
    """Median microseconds per row of `run()` (one batch of `rows`) over repeats filling
    about `seconds`."""
    times = []
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline or len(times) < 5:
        start = time.perf_counter()
        run()  # type: ignore[operator]
        times.append(time.perf_counter() - start)
    return float(np.median(times)) / rows * 1e6


def tree_costs(slots: int, batch: int, seconds: float) -> tuple[int, float, float]:
    """(depth, sample us/row, update us/row) on a full replay of `slots` rows."""
    replay = JointReplay(TINY, slots, prioritized=True)
    replay.add(empty(TINY, slots))
    rng = np.random.default_rng(0)
    assert replay.tree is not None
    replay.tree.update(np.arange(slots), rng.random(slots) + 0.01)  # a random priority each
    sample = per_row_us(lambda: replay.sample_prioritized(batch, rng, 0.4), batch, seconds)
    drawn = replay.sample_prioritized(batch, rng, 0.4)
    new = rng.random(batch) + 0.01
    update = per_row_us(lambda: replay.set_priorities(drawn, new), batch, seconds)
    return replay.tree.depth, sample, update


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "simple_spread.toml"))
    ap.add_argument("--batch", type=int, default=1024, help="rows per tree call")
    ap.add_argument("--seconds", type=float, default=2.0, help="per tree measurement")
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--updates", type=int, default=30, help="learner updates per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--set", action="append", default=[],
                    help="config override for both learner variants (repeatable)")  # fmt: skip
    a = ap.parse_args()
    for slots in (int(s) for s in a.sizes.split(",") if s.strip()):
        depth, sample, update = tree_costs(slots, a.batch, a.seconds)
        print(f"TREE slots={slots} depth={depth} sample_us_per_row={sample:.3f} "
              f"update_us_per_row={update:.3f}", flush=True)  # fmt: skip
    if a.rounds <= 0:
        return 0
    variants = {"uniform": make(a.config, a.set),
                "prioritized": make(a.config, [*a.set, "replay.prioritized=true"])}  # fmt: skip
    per_s: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(a.rounds):  # taking turns, so load changes hit both alike
        for name, (core, threads) in variants.items():
            per_s[name].append(rate(core, threads, a.updates))
    ms = {name: 1000 / float(np.median(r)) for name, r in per_s.items()}
    batch = variants["uniform"][0].cfg.algo.batch_size
    for name, (core, _) in variants.items():
        draw = per_row_us(core.source.sample, batch, a.seconds) * batch / 1000
        print(f"UPDATE variant={name} ms={ms[name]:.1f} draw_ms={draw:.2f}")
    core = variants["prioritized"][0]
    rows = core.source.sample().rows
    assert rows is not None
    errors = np.random.default_rng(0).random(batch).astype(np.float32)
    back = per_row_us(lambda: core.source.prioritize(rows, errors), batch, a.seconds)
    print(f"PRIORITIZE ms={back * batch / 1000:.2f}")
    for core, _ in variants.values():
        core.close()
    print(f"RESULT prioritized_over_uniform={ms['prioritized'] / ms['uniform']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
