"""Learning check through the real processes: `marl up` for a wall budget, then the final
actors evaluated without noise on fixed seeds.

    python benchmarks/learning.py --config configs/simple_speaker_listener.toml --minutes 30

Prints progress while it trains, writes the learning curve (CSV and PNG), a GIF of the final
policy playing the episode on the first evaluation seed (curve.gif) and a JSON summary under
--out, and ends with one line:
    RESULT return=<x> reach=<y> distance=<z> steps=<n> wall_s=<t>
Returns are summed over agents, 25-step episodes, 100 episodes on seeds eval.seed + i.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cpu_steal  # noqa: E402  (benchmarks/, beside this script)

from marl_zenoh import config as config_mod  # noqa: E402
from marl_zenoh.config import ConfigError  # noqa: E402
from marl_zenoh.evaluation import evaluate  # noqa: E402
from marl_zenoh.learner import policy_from_checkpoint  # noqa: E402
from marl_zenoh.render import render_episode  # noqa: E402

# Summed-return levels (measured over 1000 episodes; simple_v3 here on the evaluation seeds).
LEVELS: dict[str, dict[str, float]] = {
    "simple_speaker_listener": {"random": -74.2, "no communication": -29.6, "oracle": -11.8},
    "simple_spread": {"random": -77.0, "oracle": -17.6},
    "simple_v": {"random": -36.5, "oracle": -6.2},
}


def levels_for(env: str) -> dict[str, float]:
    return next((v for k, v in LEVELS.items() if env.startswith(k)), {})


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def plot(curves: dict[str, list[dict[str, Any]]], env: str, title: str, path: Path) -> bool:
    """Return (and, where the task has one, reach) against wall time: one line per curve,
    the task's reference levels as dashed lines."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no PNG (pip install -e '.[dev]')")
        return False
    has_reach = all(c.get("reach") is not None for curve in curves.values() for c in curve)
    rows = 2 if has_reach else 1
    fig, axes = plt.subplots(
        rows, 1, figsize=(8, 2.2 + 2.2 * rows), sharex=True, squeeze=False,
        gridspec_kw={"height_ratios": [3, 1][:rows]},
    )  # fmt: skip
    ax = axes[0][0]
    for i, (label, curve) in enumerate(curves.items()):
        minutes = [c["wall_s"] / 60 for c in curve]
        ax.plot(minutes, [c["return"] for c in curve], marker=".", color=f"C{i}", label=label)
        if has_reach:
            reach = [100 * c["reach"] for c in curve]
            axes[1][0].plot(minutes, reach, marker=".", color=f"C{i}")
    for j, (name, y) in enumerate(levels_for(env).items()):
        ax.axhline(y, linestyle="--", color=f"C{len(curves) + j}", label=f"{name} {y}")
    ax.set_ylabel("episode return, summed over agents")
    random = levels_for(env).get("random")
    lowest = min(c["return"] for curve in curves.values() for c in curve)
    if random is not None and lowest < 1.5 * random:  # untrained first points squash the rest
        ax.set_ylim(bottom=1.5 * random)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    if has_reach:
        axes[1][0].set_ylabel("reach (%)")
        axes[1][0].set_ylim(0, 100)
        axes[1][0].grid(alpha=0.3)
    axes[-1][0].set_xlabel("wall time (minutes)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--minutes", type=float, required=True, help="training wall budget")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--eval-every", type=float, default=15.0, help="seconds between evaluations")
    ap.add_argument("--out", help="results folder (default benchmarks/out/<config>-s<seed>)")
    ap.add_argument("--set", action="append", default=[], help="config override (repeatable)")
    ap.add_argument("--report", action="store_true",
                    help="do not train: evaluate and write up the run in --out")  # fmt: skip
    a = ap.parse_args()

    name = Path(a.config).stem
    out = Path(a.out or ROOT / "benchmarks" / "out" / f"{name}-s{a.seed}")
    run_dir = out / "run"
    if run_dir.exists() and not a.report:
        print(f"{run_dir} exists: pass another --out (or --report to write it up)", file=sys.stderr)
        return 2
    overrides = [f"seed={a.seed}", f"learner.max_seconds={a.minutes * 60}",
                 f"eval.every_s={a.eval_every}", "learner.max_env_steps=0", *a.set]  # fmt: skip
    cfg = config_mod.load(a.config, overrides)
    cmd = [sys.executable, "-m", "marl_zenoh.services.cli", "up", "--config", a.config, "--workers",
           str(a.workers), "--eval", "--run", f"bench-{name}-s{a.seed}", "--run-dir", str(run_dir),
           "--every", "15"]  # fmt: skip
    for o in overrides:
        cmd += ["--set", o]
    started = time.time()
    if a.report:  # the run started when its first evaluation's wall clock says
        first = read_jsonl(run_dir / "eval.jsonl")[0]
        started = first["time"] - first["wall_s"]
    else:
        print("$", " ".join(cmd), flush=True)
        code = cpu_steal.call(cmd, out / "host.json", cwd=ROOT)
        if code != 0:
            print(f"marl up exited with {code}", file=sys.stderr)
            return code

    metrics = read_jsonl(run_dir / "metrics.jsonl")
    last = metrics[-1]
    evals = read_jsonl(run_dir / "eval.jsonl")

    def point(e: dict[str, Any], wall_s: float, version: int, updates: int) -> dict[str, Any]:
        teams = {f"team_{k}": v for k, v in e.get("teams", {}).items()} if multi else {}
        return {"wall_s": round(wall_s, 1), "version": version, "updates": updates,
                "steps": e.get("steps"),
                "return": e["return"], "reach": e.get("reach"), "distance": e.get("distance"),
                **teams, **{k: e[k] for k in measures if k in e}}  # fmt: skip

    measures = ("good_success", "adversary_success", "touches", "bob_success", "eve_success")
    multi = len(cfg.roster) > 1
    curve = [point(e, e["time"] - started, e["version"], e["updates"]) for e in evals]

    _, spec, policy = policy_from_checkpoint(run_dir / "checkpoint.pt")
    final = evaluate(policy, cfg.env, spec, cfg.eval.episodes, cfg.eval.seed)
    curve.append(point(final, last["elapsed_s"], policy.version, last["updates"]))
    curve[-1]["steps"] = last["transitions"]

    with (out / "curve.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(curve[0]))
        writer.writeheader()
        writer.writerows(curve)
    title = f"{cfg.env.name}, seed {a.seed}, {a.workers} workers, {a.minutes:g} min"
    plot({"evaluation (no noise, 100 seeds)": curve}, cfg.env.name, title, out / "curve.png")
    try:  # the final policy at work, beside its curve: the episode on the first eval seed
        frames = render_episode(cfg, spec, policy, out / "curve.gif", seed=cfg.eval.seed)
        print(f"wrote {out / 'curve.gif'} ({frames} frames)")
    except ConfigError as e:  # an env that cannot draw: the numbers still stand
        print(f"no GIF: {e}")
    best = max(curve, key=lambda c: c["return"])
    to_20 = next((c["wall_s"] for c in curve if c["return"] >= -20), None)
    summary = {
        "command": " ".join(sys.argv), "env": cfg.env.name, "seed": a.seed,
        "workers": a.workers, "final": final, "best_return": best["return"],
        "best_at_s": best["wall_s"], "time_to_minus_20_s": to_20,
        "steps": last["transitions"], "updates": last["updates"],
        "samples_per_insert": last["samples_per_insert"], "wall_s": last["elapsed_s"],
        "gaps": last["gaps"], "rejected": last["rejected"], "rollouts": last.get("rollouts", {}),
        "versions": cpu_steal.versions(),
        "cpu_steal": cpu_steal.recorded(out / "host.json"),
    }  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    reached = "never" if to_20 is None else f"{to_20:.0f}s"
    print(f"final: return {final['return']:.2f}  best {best['return']:.2f} at {best['wall_s']:.0f}s"
          f"  time to -20: {reached}  updates {last['updates']}  spi {last['samples_per_insert']}"
          f"  gaps {last['gaps']}  results in {out}")  # fmt: skip
    extra = "".join(f" {k}={v:.3f}" for k, v in curve[-1].items()
                    if k.startswith("team_") or k in measures)  # fmt: skip
    print(f"RESULT return={final['return']:.3f} reach={final.get('reach', float('nan')):.3f} "
          f"distance={final.get('distance', float('nan')):.4f} steps={last['transitions']} "
          f"wall_s={last['elapsed_s']:.0f}{extra}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
