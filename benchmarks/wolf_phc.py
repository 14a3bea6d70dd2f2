"""WoLF-PHC against plain PHC (Bowling & Veloso, 2002) in self-play on matching pennies and
rock-paper-scissors: how far each player's policy ends from the mixed equilibrium (uniform).

    nice -n 10 .venv/bin/python benchmarks/wolf_phc.py --seeds 0 1 2 [--steps 100000] \
        [--out results.json]

Each run is the game's shipped config (configs/<game>_wolf_phc.toml) through the library API,
with wolf on or off for both players, and both policies started away from the equilibrium
(matching pennies (0.9, 0.1), rock-paper-scissors (0.8, 0.1, 0.1); a policy started at the
equilibrium would only have to stay there). Every `--every` steps it reads both learners'
policies; the figure is the L1 distance to the equilibrium, averaged over both players and
over the readings of the last 1,000 steps.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from marl_zenoh import MARL, config
from marl_zenoh.envs import matrix

ROOT = Path(__file__).resolve().parents[1]
GAMES = ("matching_pennies", "rock_paper_scissors")
START = {"matching_pennies": [0.9, 0.1], "rock_paper_scissors": [0.8, 0.1, 0.1]}


def run(
    game: str,
    wolf: bool,
    seed: int,
    steps: int,
    every: int,
    keys: list[str],
    run_keys: tuple[str, ...] = (),
) -> dict[str, Any]:
    """`keys`: settings of both players; `run_keys`: overrides of the rest of the config."""
    both = [f"wolf={str(wolf).lower()}", *keys]
    sets = [f"roster.{p}.{k}" for k in both for p in matrix.PLAYERS]
    cfg = config.load(ROOT / f"configs/{game}_wolf_phc.toml", [f"seed={seed}", *sets, *run_keys])
    eq = matrix.EQUILIBRIA[game][0]
    started = time.perf_counter()
    distances = []
    with MARL(config=cfg) as system:
        learners = system.run.core.learners
        for learner in learners:
            learner.pi[0][0] = START[game]
        for t in range(every, steps + 1, every):
            system.learn(t, progress=False)
            distances.append(np.mean([np.abs(lr.pi[0][0] - eq).sum() for lr in learners]))
        final = [lr.pi[0][0].round(3).tolist() for lr in learners]
    d = np.array(distances)
    tail = max(1, 1000 // every)
    return {"last_1000": float(d[-tail:].mean()), "max_last_1000": float(d[-tail:].max()),
            "trace": d[:: max(1, len(d) // 20)].round(3).tolist(), "policies": final,
            "seconds": time.perf_counter() - started}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--every", type=int, default=50, help="steps between readings")
    p.add_argument("--games", nargs="+", default=list(GAMES), choices=GAMES)
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="a phc setting for both players, e.g. delta_win=0.001")  # fmt: skip
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    results: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for game in args.games:
        for wolf in (True, False):
            name = "WoLF-PHC" if wolf else "PHC"
            rows = results.setdefault(game, {}).setdefault(name, [])
            for seed in args.seeds:
                r = run(game, wolf, seed, args.steps, args.every, args.set)
                rows.append(r)
                print(f"{game} {name} seed {seed}: L1 over the last 1000 steps "
                      f"{r['last_1000']:.3f} (max {r['max_last_1000']:.3f}), policies "
                      f"{r['policies']}, {r['seconds']:.0f} s", flush=True)  # fmt: skip
    print(f"\n{args.steps} steps, seeds {args.seeds}: L1 distance to the equilibrium\n")
    print("game | WoLF-PHC | PHC\n---|---|---")
    for game, by in results.items():
        cells = [" ".join(f"{r['last_1000']:.3f}" for r in by[n])
                 + f" (mean {np.mean([r['last_1000'] for r in by[n]]):.3f})"
                 for n in ("WoLF-PHC", "PHC")]  # fmt: skip
        print(f"{game} | " + " | ".join(cells))
    if args.out:
        args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                        "results": results}, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
