"""Policy ensembles against opponents they never met (Lowe et al., 2017, section 4.3 and
Figure 6), through the real processes.

    python benchmarks/matches.py --scenario simple_push --minutes 5 --seed 0 --out M
    python benchmarks/ensembles.py --scenario simple_push --minutes 5 --seed 0 --singles M

Trains one `marl up` run in which both sides are MADDPG teams of K sub-policies per agent
(--ensemble, default 3): the worker draws each agent's sub-policy per episode, so each side
trains against an opponent that changes from episode to episode. --singles is a matches.py
output of the same scenario, seed and minutes: four runs of single policies. Its
maddpg-vs-maddpg run is the single-policy counterpart; the sides of its other three runs are
held-out opponents, met by neither in training. Each side of both runs then plays every
held-out opponent without noise, over eval.episodes fixed seeds (the ensemble drawing one
sub-policy per episode). One RESULT line per pairing, then one SUMMARY line per side: its task
measure and return, averaged over the held-out opponents, as an ensemble and as a single
policy. results.json and results.csv under --out.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from statistics import mean
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cpu_steal
from matches import ASSIGNMENTS, LOWER_IS_BETTER, ROOT, SIDES, pairing, run_label, train

from marl_zenoh import config as config_mod
from marl_zenoh import config_dump
from marl_zenoh.config import ConfigError

BOTH = ("maddpg", "maddpg")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", required=True, choices=sorted(SIDES))
    ap.add_argument("--minutes", type=float, required=True, help="training wall budget")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--singles", required=True, help="a matches.py --out of single policies")
    ap.add_argument("--ensemble", type=int, default=3, help="sub-policies per agent (K)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=0, help="per pairing (default eval.episodes)")
    ap.add_argument("--out", help="default benchmarks/out/ensembles-<scenario>-s<seed>")
    ap.add_argument("--set", action="append", default=[], help="config override (repeatable)")
    ap.add_argument("--evaluate-only", action="store_true",
                    help="do not train: play the ensemble run already in --out")  # fmt: skip
    a = ap.parse_args()
    if a.minutes <= 0 or a.ensemble < 2 or a.workers < 1:
        print("--minutes and --workers must be positive, --ensemble at least 2", file=sys.stderr)
        return 2
    a.infer, a.sub_policy = False, None  # what matches.train and matches.pairing read
    out = Path(a.out or ROOT / "benchmarks" / "out" / f"ensembles-{a.scenario}-s{a.seed}")
    singles = Path(a.singles)
    single = singles / run_label(BOTH) / "run"
    held = {run_label(k): singles / run_label(k) / "run" for k in ASSIGNMENTS if k != BOTH}
    missing = [str(r) for r in [single, *held.values()] if not (r / "checkpoint.pt").exists()]
    if missing:
        print(f"--singles: no checkpoint in {', '.join(missing)}: run matches.py first",
              file=sys.stderr)  # fmt: skip
        return 2
    made = singles / "matches.json"
    if made.exists():
        info = json.loads(made.read_text())
        if info.get("scenario") != a.scenario:
            print(f"--singles holds {info.get('scenario')}'s matches, not {a.scenario}'s",
                  file=sys.stderr)  # fmt: skip
            return 2
        if (info.get("seed"), info.get("minutes")) != (a.seed, a.minutes):
            print(f"note: the singles trained on seed {info.get('seed')} for "
                  f"{info.get('minutes')} minutes a run", flush=True)  # fmt: skip
    ensemble = out / run_label(BOTH) / "run"
    (side_a, _), (side_b, _) = SIDES[a.scenario]
    sides = (side_a, side_b)
    try:
        base = config_dump.to_dict(config_mod.load(ROOT / "configs" / f"{a.scenario}.toml"))
        if not a.evaluate_only:
            if ensemble.exists():
                print(f"{ensemble} exists: pass another --out (or --evaluate-only)",
                      file=sys.stderr)  # fmt: skip
                return 2
            started = time.time()
            code = train(a, sides, BOTH, out)
            if code != 0:
                print(f"marl up exited with {code}", file=sys.stderr)
                return code
            print(f"trained the ensemble run in {time.time() - started:.0f}s", flush=True)
        rows: list[dict[str, Any]] = []
        for s, (side, measure) in enumerate(SIDES[a.scenario]):
            other = sides[1 - s]
            for player, run in (("ensemble", ensemble), ("single", single)):
                for label, opponent in held.items():
                    pair = (run, opponent) if s == 0 else (opponent, run)
                    result = pairing(a, base, sides, pair)
                    row = {"side": side, "player": player, "opponent": f"{other}@{label}",
                           "measure": measure, "value": result[measure],
                           "return": result["teams"][side],
                           "opponent_return": result["teams"][other]}  # fmt: skip
                    rows.append(row)
                    print(f"RESULT {side}={player} {other}={label} {measure}={row['value']:.3f} "
                          f"{side}_return={row['return']:.3f} "
                          f"{other}_return={row['opponent_return']:.3f}", flush=True)  # fmt: skip
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary = []
    for side, measure in SIDES[a.scenario]:
        means = {p: {k: mean(r[k] for r in rows if r["side"] == side and r["player"] == p)
                     for k in ("value", "return")} for p in ("ensemble", "single")}  # fmt: skip
        sign = -1 if (a.scenario, side) in LOWER_IS_BETTER else 1
        better = sign * (means["ensemble"]["value"] - means["single"]["value"]) > 0
        summary.append({"side": side, "measure": measure, **means, "ensemble_better": better})
        print(f"SUMMARY {side} {measure}: ensemble={means['ensemble']['value']:.3f} "
              f"single={means['single']['value']:.3f} return: "
              f"ensemble={means['ensemble']['return']:.3f} "
              f"single={means['single']['return']:.3f} "
              f"({'ensemble' if better else 'single'} better, over {len(held)} held-out "
              f"opponents)")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(
        {"command": " ".join(sys.argv), "scenario": a.scenario, "seed": a.seed,
         "minutes": a.minutes, "ensemble": a.ensemble, "singles": str(singles),
         "cpu_steal": cpu_steal.recorded(out / run_label(BOTH) / "host.json"),
         "versions": cpu_steal.versions(), "pairings": rows, "summary": summary},
        indent=2))  # fmt: skip
    with (out / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
