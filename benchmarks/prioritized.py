"""Prioritized replay against uniform replay at equal wall time, through the real processes:
each config and seed trained twice by benchmarks/learning.py (`marl up`, then the final actors
evaluated without noise on the config's evaluation seeds), once with
`replay.prioritized = true` and once without, the two arms taking turns (which goes first
alternates from seed to seed), so a change in the machine's load hits both alike.

    python benchmarks/prioritized.py --minutes 30 --seeds 0,1,2 \\
        --configs configs/simple_speaker_listener.toml,configs/simple_spread.toml

Each arm's folder is --out/<config>-<arm>-s<seed> (learning.py's curve, GIF and summary.json);
an arm whose summary.json exists is read, not trained again, so an interrupted study resumes.
Prints one line per arm as it ends, then a Markdown table of every arm's final evaluation
(return, reach, distance, env steps, updates, wall time, the host's CPU steal) and one of the
means per config and arm with the seeds' standard deviation; writes the rows to
--out/prioritized.json and every arm's curve to --out/prioritized.png, and ends with one line
per config:
    RESULT config=<name> uniform=<mean return> prioritized=<mean return> seeds=<n>
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path
from statistics import mean, pstdev
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
ARMS: dict[str, list[str]] = {"uniform": [], "prioritized": ["replay.prioritized=true"]}


def arm(a: argparse.Namespace, config: str, name: str, seed: int) -> dict[str, Any] | None:
    """One arm's summary.json, trained first where it is not there yet; None if it failed."""
    out = Path(a.out) / f"{Path(config).stem}-{name}-s{seed}"
    summary = out / "summary.json"
    if not summary.exists():
        cmd = [sys.executable, str(ROOT / "benchmarks" / "learning.py"), "--config", config,
               "--minutes", str(a.minutes), "--seed", str(seed), "--workers", str(a.workers),
               "--out", str(out)]  # fmt: skip
        for override in [*ARMS[name], *a.set]:
            cmd += ["--set", override]
        print("$", " ".join(cmd), flush=True)
        code = subprocess.call(cmd, cwd=ROOT)
        if code != 0 or not summary.exists():
            print(f"{out}: learning.py exited with {code}", file=sys.stderr, flush=True)
            return None
    s: dict[str, Any] = json.loads(summary.read_text())
    return s


def curve(folder: Path) -> tuple[list[float], list[float]]:
    """learning.py's curve.csv: evaluation returns against wall seconds."""
    with (folder / "curve.csv").open() as f:
        rows = list(csv.DictReader(f))
    return [float(r["wall_s"]) for r in rows], [float(r["return"]) for r in rows]


def plot(a: argparse.Namespace, rows: list[dict[str, Any]]) -> None:
    """--out/prioritized.png: one panel per config, every arm's curve (the periodic evaluations
    as a line, the final one as a dot), the arms in two colours."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    configs = list(dict.fromkeys(r["config"] for r in rows))
    fig, axes = plt.subplots(1, len(configs), figsize=(6 * len(configs), 4), squeeze=False)
    for ax, config in zip(axes[0], configs, strict=True):
        for r in (r for r in rows if r["config"] == config):
            x, y = curve(Path(a.out) / f"{config}-{r['arm']}-s{r['seed']}")
            colour = "tab:blue" if r["arm"] == "uniform" else "tab:orange"
            # The last row is the final evaluation, timed by the learner's own clock.
            ax.plot(x[:-1], y[:-1], color=colour, alpha=0.8, label=f"{r['arm']} s{r['seed']}")
            ax.plot(x[-1:], y[-1:], "o", color=colour)
        ax.set(title=config, xlabel="wall seconds", ylabel="evaluation return (summed)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(Path(a.out) / "prioritized.png", dpi=90)
    print(f"curves: {Path(a.out) / 'prioritized.png'}")


def fmt(x: Any, spec: str) -> str:
    return "" if x is None else format(x, spec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, required=True, help="training wall budget per arm")
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated")
    ap.add_argument("--configs", default="configs/simple_speaker_listener.toml,"
                    "configs/simple_spread.toml", help="comma-separated")  # fmt: skip
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "prioritized"))
    ap.add_argument("--set", action="append", default=[],
                    help="config override for both arms (repeatable)")  # fmt: skip
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    configs = [c.strip() for c in a.configs.split(",") if c.strip()]
    if a.minutes <= 0 or not seeds or not configs:
        print("--minutes must be positive; --seeds and --configs must name some", file=sys.stderr)
        return 2
    missing = [c for c in configs if not (ROOT / c).exists() and not Path(c).exists()]
    if missing:
        print(f"no such config: {', '.join(missing)}", file=sys.stderr)
        return 2
    rows: list[dict[str, Any]] = []
    failed = 0
    for k, seed in enumerate(seeds):
        order = list(ARMS) if k % 2 == 0 else list(ARMS)[::-1]
        for config in configs:
            for name in order:
                s = arm(a, config, name, seed)
                if s is None:
                    failed += 1
                    continue
                final = s["final"]
                row = {"config": Path(config).stem, "arm": name, "seed": seed,
                       "return": final["return"], "reach": final.get("reach"),
                       "distance": final.get("distance"), "steps": s["steps"],
                       "updates": s["updates"], "wall_s": s["wall_s"],
                       "cpu_steal": s.get("cpu_steal")}  # fmt: skip
                rows.append(row)
                print(f"ARM config={row['config']} arm={name} seed={seed} "
                      f"return={row['return']:.3f} steps={row['steps']} "
                      f"updates={row['updates']}", flush=True)  # fmt: skip
    print("\n| config | arm | seed | final return | reach | distance | env steps | updates | "
          "wall | cpu steal |")  # fmt: skip
    print("|---" * 10 + "|")
    for r in rows:
        reach = "" if r["reach"] is None else f"{100 * r['reach']:.0f}%"
        steal = "" if r["cpu_steal"] is None else f"{100 * r['cpu_steal']:.0f}%"
        print(f"| {r['config']} | {r['arm']} | {r['seed']} | {r['return']:.2f} | {reach} "
              f"| {fmt(r['distance'], '.3f')} | {r['steps']:,} | {r['updates']:,} "
              f"| {r['wall_s']:.0f} s | {steal} |")  # fmt: skip
    print("\n| config | arm | seeds | mean return | std | mean reach | mean updates |")
    print("|---" * 7 + "|")
    means: dict[str, dict[str, float]] = {}
    for config in dict.fromkeys(r["config"] for r in rows):
        for name in ARMS:
            mine = [r for r in rows if r["config"] == config and r["arm"] == name]
            if not mine:
                continue
            returns = [r["return"] for r in mine]
            reach = [r["reach"] for r in mine if r["reach"] is not None]
            means.setdefault(config, {})[name] = mean(returns)
            shown = f"{100 * mean(reach):.0f}%" if reach else ""
            print(
                f"| {config} | {name} | {len(mine)} | {mean(returns):.2f} | "
                f"{pstdev(returns):.2f} | {shown} | {mean(r['updates'] for r in mine):,.0f} |"
            )
    (Path(a.out) / "prioritized.json").write_text(json.dumps({"rows": rows}, indent=1))
    if rows:
        plot(a, rows)
    print()
    for config, by_arm in means.items():
        n = sum(1 for r in rows if r["config"] == config and r["arm"] == "prioritized")
        print(
            f"RESULT config={config} uniform={fmt(by_arm.get('uniform'), '.3f')} "
            f"prioritized={fmt(by_arm.get('prioritized'), '.3f')} seeds={n}"
        )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
