"""Matches: MADDPG against DDPG on a competitive scenario, as in the paper's comparison (Lowe
et al., 2017, section 5), through the real processes; or any two kinds (--kinds).

    python benchmarks/matches.py --scenario simple_adversary --minutes 30 --seed 0
    python benchmarks/matches.py --scenario simple_tag --kinds mappo,maddpg --minutes 10

Four runs of `marl up`, each for --minutes, one after the other: the scenario's two sides
trained as (A maddpg, B ddpg), (A ddpg, B maddpg), (both maddpg) and (both ddpg), or likewise
with the two --kinds (each side of the scenario's config given that kind). Then every
side A of one run plays every side B of another (16 pairings), without noise, each side's
actors loaded from its run's checkpoint as a `frozen` team, over eval.episodes fixed seeds.
One line per pairing:
    RESULT <side A>=<kind>@<run> <side B>=<kind>@<run> <side>_return=<x> ... <measure>=<y> ...
with each side's return (its agents' summed) and the task measures (common/evaluation.py), and
matches.json / matches.csv under --out, with curve-<side>.png: each run's training return of
that side (the learner's mean of its last 100 episodes, with exploration) against wall time.
--runs trains (and plays) only some of the four, e.g. --runs ddpg-vs-maddpg,ddpg-vs-ddpg for
a longer look at one role assignment and its baseline.
Each side's own measure is named in SIDES (for the prey of simple_tag, fewer touches is
better).

--ensemble K gives every trained team K sub-policies (algo.ensemble; evaluation draws one per
episode, or --sub-policy k plays sub-policy k); --infer turns on algo.infer_policies for the
maddpg teams (ddpg's critic sees no one to infer). --kind-set mappo.epochs=10 sets a roster
key on every side of that kind (a kind's own settings, which the other kind may not have).
--set passes any other override to the training runs, e.g. --set learner.learning_starts=2000
for a short check.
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
from marl_zenoh import config_dump  # noqa: E402
from marl_zenoh.config import ConfigError  # noqa: E402
from marl_zenoh.evaluation import evaluate  # noqa: E402
from marl_zenoh.rollout import EVALUATE, joint_policy  # noqa: E402
from marl_zenoh.roster import resolve  # noqa: E402
from marl_zenoh.specs import env_spec  # noqa: E402

# Per scenario: its config and its two sides, each a roster team of that config with the task
# measure that says how well the side did.
SIDES: dict[str, tuple[tuple[str, str], tuple[str, str]]] = {
    "simple_adversary": (("adversary", "adversary_success"), ("good", "good_success")),
    "simple_push": (("adversary", "adversary_success"), ("good", "good_success")),
    "simple_tag": (("predators", "touches"), ("prey", "touches")),
    "simple_crypto": (("eve", "eve_success"), ("alice_bob", "bob_success")),
}
# Sides whose task measure is better when lower (the prey is touched less).
LOWER_IS_BETTER = {("simple_tag", "prey")}


def assignments(kinds: tuple[str, str]) -> list[tuple[str, str]]:
    """(side A's kind, side B's kind) of the four runs: each way round, then each alone."""
    x, y = kinds
    return [(x, y), (y, x), (x, x), (y, y)]


ASSIGNMENTS = assignments(("maddpg", "ddpg"))


def run_label(kinds: tuple[str, str]) -> str:
    return f"{kinds[0]}-vs-{kinds[1]}"


def train(a: argparse.Namespace, sides: tuple[str, str], kinds: tuple[str, str], out: Path) -> int:
    """One `marl up` run with side A of kinds[0] and side B of kinds[1]."""
    label = run_label(kinds)
    run_dir = out / label / "run"
    overrides = [f"seed={a.seed}", f"learner.max_seconds={a.minutes * 60}",
                 "learner.max_env_steps=0"]  # fmt: skip
    for side, kind in zip(sides, kinds, strict=True):
        overrides.append(f"roster.{side}.kind={kind}")
        if a.infer and kind == "maddpg":
            overrides.append(f"roster.{side}.infer_policies=true")
        overrides += [f"roster.{side}.{kv}" for k, kv in a.kind_set if k == kind]
    if a.ensemble > 1:
        overrides.append(f"algo.ensemble={a.ensemble}")
    overrides += a.set
    config = str(ROOT / "configs" / f"{a.scenario}.toml")
    config_mod.load(config, overrides)  # a bad override is one line here, before any process
    cmd = [sys.executable, "-m", "marl_zenoh.services.cli", "up", "--config", config,
           "--workers", str(a.workers), "--run", f"match-{a.scenario}-{label}-s{a.seed}",
           "--run-dir", str(run_dir), "--every", "15"]  # fmt: skip
    for o in overrides:
        cmd += ["--set", o]
    print("$", " ".join(cmd), flush=True)
    return cpu_steal.call(cmd, out / label / "host.json", cwd=ROOT)


def plot_curves(out: Path, sides: tuple[str, str], runs: dict[tuple[str, str], Path]) -> None:
    """curve-<side>.png under out: that side's training return in each run, one line per run."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no curves (pip install -e '.[dev]')")
        return
    for s, side in enumerate(sides):
        fig, ax = plt.subplots(figsize=(8, 4.4))
        for i, (kinds, run) in enumerate(runs.items()):
            path = run / "metrics.jsonl"
            lines = path.read_text().splitlines() if path.exists() else []
            records = [json.loads(x) for x in lines]
            points = [(r["elapsed_s"] / 60, r["return_recent"].get(side)) for r in records]
            points = [(t, y) for t, y in points if y is not None]
            if points:
                label = f"{side} {kinds[s]} (against {kinds[1 - s]})"
                ax.plot(*zip(*points, strict=True), color=f"C{i}", label=label)
        ax.set_xlabel("wall time (minutes)")
        ax.set_ylabel(f"{side}'s return (last 100 training episodes)")
        ax.set_title(f"{out.name}: {side}")
        ax.grid(alpha=0.3)
        ax.legend(loc="best")
        fig.tight_layout()
        fig.savefig(out / f"curve-{side}.png", dpi=110)
        plt.close(fig)


def pairing(
    a: argparse.Namespace, base: dict[str, Any], sides: tuple[str, str], runs: tuple[Path, Path]
) -> dict[str, Any]:
    """Side A from runs[0]'s checkpoint against side B from runs[1]'s, without noise."""
    data = json.loads(json.dumps(base))  # a deep copy of plain data
    for side, run in zip(sides, runs, strict=True):
        agents = base["roster"][side]["agents"]
        data["roster"][side] = {"agents": agents, "kind": "frozen",
                                "checkpoint": str(run / "checkpoint.pt")}  # fmt: skip
    cfg = config_mod.from_dict(data)
    spec = env_spec(cfg.env)
    policy = joint_policy(cfg.seed, spec, resolve(cfg, spec), EVALUATE, a.sub_policy)
    episodes = a.episodes or cfg.eval.episodes
    return evaluate(policy, cfg.env, spec, episodes, cfg.eval.seed)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", required=True, choices=sorted(SIDES))
    ap.add_argument("--minutes", type=float, required=True, help="training wall budget per run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--ensemble", type=int, default=1, help="sub-policies per agent (K)")
    ap.add_argument("--infer", action="store_true", help="maddpg teams infer the others' policies")
    ap.add_argument("--sub-policy", type=int, help="evaluate with this sub-policy only")
    ap.add_argument("--episodes", type=int, default=0, help="per pairing (default eval.episodes)")
    ap.add_argument(
        "--out", help="results folder (default benchmarks/out/matches-<scenario>-s<seed>)"
    )
    ap.add_argument("--set", action="append", default=[], help="config override (repeatable)")
    ap.add_argument("--kinds", default="maddpg,ddpg", help="the two kinds compared")
    ap.add_argument(
        "--kind-set", action="append", default=[], metavar="KIND.KEY=VALUE",
        help="a roster setting for every side of KIND, e.g. mappo.epochs=10",
    )  # fmt: skip
    ap.add_argument(
        "--runs", default="", help="role assignments, e.g. ddpg-vs-maddpg (default all)"
    )
    ap.add_argument("--evaluate-only", action="store_true",
                    help="do not train: play the pairings of the runs in --out")  # fmt: skip
    a = ap.parse_args()
    pair = tuple(k.strip() for k in a.kinds.split(","))
    if len(pair) != 2 or pair[0] == pair[1]:
        print(f"--kinds: two different kinds, not {a.kinds!r}", file=sys.stderr)
        return 2
    kind_set = [tuple(x.split(".", 1)) for x in a.kind_set]
    wrong = [x for x, k in zip(a.kind_set, kind_set, strict=True)
             if len(k) != 2 or k[0] not in pair or "=" not in k[1]]  # fmt: skip
    if wrong:
        print(f"--kind-set: {', '.join(wrong)}: give KIND.KEY=VALUE with KIND one of --kinds",
              file=sys.stderr)  # fmt: skip
        return 2
    a.kind_set = kind_set
    if a.minutes <= 0 or a.ensemble < 1 or a.workers < 1:
        print("--minutes, --ensemble and --workers must be positive", file=sys.stderr)
        return 2
    roles = assignments((pair[0], pair[1]))
    labels = [run_label(k) for k in roles]
    wanted = [x.strip() for x in (a.runs or ",".join(labels)).split(",") if x.strip()]
    unknown = [x for x in wanted if x not in labels]
    if unknown or not wanted:
        print(f"--runs: {', '.join(unknown) or 'none given'}; choose from {', '.join(labels)}",
              file=sys.stderr)  # fmt: skip
        return 2
    chosen = [k for k in roles if run_label(k) in wanted]
    which = "" if pair == ("maddpg", "ddpg") else f"-{pair[0]}-{pair[1]}"
    out = Path(a.out or ROOT / "benchmarks" / "out" / f"matches-{a.scenario}{which}-s{a.seed}")
    (side_a, measure_a), (side_b, measure_b) = SIDES[a.scenario]
    sides = (side_a, side_b)
    runs = {kinds: out / run_label(kinds) / "run" for kinds in chosen}
    try:
        base = config_dump.to_dict(config_mod.load(ROOT / "configs" / f"{a.scenario}.toml"))
        if not a.evaluate_only:
            taken = [str(r) for r in runs.values() if r.exists()]
            if taken:
                print(f"{', '.join(taken)} exist: pass another --out (or --evaluate-only)",
                      file=sys.stderr)  # fmt: skip
                return 2
            for kinds in chosen:
                started = time.time()
                code = train(a, sides, kinds, out)
                if code != 0:
                    print(f"marl up ({run_label(kinds)}) exited with {code}", file=sys.stderr)
                    return code
                print(f"trained {run_label(kinds)} in {time.time() - started:.0f}s", flush=True)
        missing = [str(r) for r in runs.values() if not (r / "checkpoint.pt").exists()]
        if missing:
            print(f"no checkpoint in {', '.join(missing)}: train first (without --evaluate-only)",
                  file=sys.stderr)  # fmt: skip
            return 2
        rows = []
        for kinds_x, run_x in runs.items():
            for kinds_y, run_y in runs.items():
                result = pairing(a, base, sides, (run_x, run_y))
                row: dict[str, Any] = {
                    side_a: f"{kinds_x[0]}@{run_label(kinds_x)}",
                    side_b: f"{kinds_y[1]}@{run_label(kinds_y)}",
                    f"{side_a}_kind": kinds_x[0], f"{side_b}_kind": kinds_y[1],
                    f"{side_a}_return": result["teams"][side_a],
                    f"{side_b}_return": result["teams"][side_b],
                    f"{side_a}_measure": measure_a, f"{side_b}_measure": measure_b,
                    **{k: v for k, v in result.items() if isinstance(v, float) and k != "return"},
                    "episodes": result["episodes"],
                }  # fmt: skip
                rows.append(row)
                numbers = " ".join(f"{k}={v:.3f}" for k, v in row.items() if isinstance(v, float))
                print(f"RESULT {side_a}={row[side_a]} {side_b}={row[side_b]} {numbers}", flush=True)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    summary = {"command": " ".join(sys.argv), "scenario": a.scenario, "seed": a.seed,
               "minutes": a.minutes, "ensemble": a.ensemble, "infer": a.infer,
               "sub_policy": a.sub_policy, "runs": [run_label(k) for k in runs],
               "sides": {side_a: measure_a, side_b: measure_b},
               "cpu_steal": {run_label(k): cpu_steal.recorded(out / run_label(k) / "host.json")
                             for k in runs},
               "versions": cpu_steal.versions(), "pairings": rows}  # fmt: skip
    (out / "matches.json").write_text(json.dumps(summary, indent=2))
    with (out / "matches.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"\n{side_a} {measure_a} (rows: {side_a}'s run; columns: {side_b}'s run)")
    trained = [run_label(k) for k in runs]
    print(" " * 18 + "".join(f"{label:>18}" for label in trained))
    for i, label in enumerate(trained):
        cells = rows[len(runs) * i : len(runs) * (i + 1)]
        print(f"{label:>18}" + "".join(f"{c[measure_a]:>18.3f}" for c in cells))
    plot_curves(out, sides, runs)
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
