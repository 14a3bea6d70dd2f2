"""All seeds of a task on one figure, and a results-table row per seed, from the folders
that `benchmarks/learning.py` wrote.

    python benchmarks/seeds.py benchmarks/out/sl-s0 benchmarks/out/sl-s1 benchmarks/out/sl-s2 \
        --png docs/results/speaker-listener-seeds.png

Prints one markdown row per run: final and best return, task measure, time to -20, steps,
updates, wall time, and the command that produced it.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.learning import plot  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="folders with summary.json and curve.csv")
    ap.add_argument("--png", type=Path, required=True)
    ap.add_argument("--title", default="")
    ap.add_argument("--target", nargs=2, type=float, metavar=("RETURN", "REACH"),
                    help="add a column: the first evaluation with at least both")  # fmt: skip
    a = ap.parse_args()
    curves, envs = {}, set()
    extra = " time to target |" if a.target else ""
    print("| seed | final return | reach | distance | best eval | final - best | time to -20 |"
          f"{extra} steps | updates | wall | command |")  # fmt: skip
    print("|---" * (12 if a.target else 11) + "|")
    for run in a.runs:
        s = json.loads((run / "summary.json").read_text())
        with (run / "curve.csv").open() as f:
            curve = [{k: float(v) if v not in ("", "None") else None for k, v in row.items()}
                     for row in csv.DictReader(f)]  # fmt: skip
        curves[f"seed {s['seed']}"] = curve
        envs.add(s["env"])
        final = s["final"]
        to_20 = "never" if s["time_to_minus_20_s"] is None else f"{s['time_to_minus_20_s']:.0f} s"
        if a.target:
            hit = [c["wall_s"] for c in curve
                   if c["return"] >= a.target[0] and (c["reach"] or 0) >= a.target[1]]  # fmt: skip
            to_20 += f" | {hit[0]:.0f} s" if hit else " | never"
        print(f"| {s['seed']} | {final['return']:.2f} | {100 * final.get('reach', 0):.0f}% "
              f"| {final.get('distance', float('nan')):.3f} | {s['best_return']:.2f} "
              f"| {final['return'] - s['best_return']:.2f} | {to_20} | {s['steps']:,} "
              f"| {s['updates']:,} | {s['wall_s']:.0f} s | `{s['command']}` |")  # fmt: skip
    if len(envs) != 1:
        print(f"runs of different envs: {sorted(envs)}", file=sys.stderr)
        return 2
    env = envs.pop()
    plot(curves, env, a.title or f"{env}, {len(curves)} seeds", a.png)
    print(f"wrote {a.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
