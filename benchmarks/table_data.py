"""Which data path the table kinds learn faster from: each transition once, in the order it
arrived (`learn_from = "rollout"`, the default), or batches drawn from replay
(`learn_from = "replay"`), at equal env steps and with the seconds each took.

    nice .venv/bin/python benchmarks/table_data.py --seeds 0 1 2 [--soccer-steps 200000] \\
        [--matrix-steps 100000] [--out table-data.json]

Soccer: two minimax-Q players in self-play (Littman's schedule over --soccer-steps: alpha
1 -> 0.01, exploration 0.2, Q starting at 1, gamma 0.9), read every --soccer-steps / 4 steps:
team1_0's mean |Q - Q*| over the game's states and action pairs, and the share of decided
games its policy keeps against its exact best response (benchmarks/soccer_exact.py; a
converged player keeps 48.8%). Matrix games: WoLF-PHC self-play from
configs/<game>_wolf_phc.toml, read as benchmarks/wolf_phc.py does (each player's L1 distance
from the uniform equilibrium, averaged over the last 1,000 steps).

Arms: "rollout"; "replay x1", replay batches of the rollout queue's size at one sample per
transition (as many row updates as rollout's); on soccer also "replay x4", four samples per
transition with alpha's decay stretched four times so that alpha is the same at equal env
steps, and (--arms) "rollout 4x", rollout over four times the env steps: as many row updates
as replay x4, so about its wall time. Replay arms start learning after one batch. Everything
runs in this process through the library API (marl_zenoh.MARL), one torch thread.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from marl_zenoh import MARL, MinimaxQ, config

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import soccer_exact as exact  # noqa: E402
import wolf_phc  # noqa: E402

SOCCER = {"env": {"name": "marl_zenoh.envs.soccer:parallel_env", "max_cycles": 100}}
BATCH = 256  # the table kinds' rollout_rows default


def replay_keys(ratio: float, batch: int) -> dict[str, Any]:
    return {"learner": {"samples_per_insert": ratio, "learning_starts": batch}}


# Soccer's arms: replay's samples per transition (0: rollout), and the env steps as a multiple
# of --soccer-steps. "rollout 4x" makes as many row updates as "replay x4" from four times the
# env steps: the two compared at about equal wall time, learning being most of soccer's cost.
ARMS = {"rollout": (0.0, 1), "replay x1": (1.0, 1), "replay x4": (4.0, 1), "rollout 4x": (0.0, 4)}


def soccer(arm: str, seed: int, steps: int, solved: dict[str, np.ndarray]) -> dict[str, Any]:
    ratio, multiple = ARMS[arm]
    steps *= multiple
    keys: dict[str, Any] = dict(alpha=1.0, alpha_final=0.01, q_init=1.0, epsilon_start=0.2,
                                epsilon_final=0.2,
                                alpha_decay_steps=int(steps * max(ratio, 1)))  # fmt: skip
    cfg: dict[str, Any] = dict(SOCCER)
    if ratio:
        keys["learn_from"] = "replay"
        cfg |= replay_keys(ratio, BATCH)
    states = exact.valid_states()
    readings = []
    seconds = 0.0  # training's, the readings' own time left out
    with MARL(
        config=config.from_dict(cfg),
        agents={"team1_0": MinimaxQ(**keys), "team2_0": MinimaxQ(**keys)},
        seed=seed,
        algo={"gamma": 0.9, "batch_size": BATCH},
    ) as run:
        first = next(lr for lr in run.run.core.learners if lr.team.name == "team1_0")
        for t in np.linspace(0, steps, 5)[1:].astype(int):
            started = time.perf_counter()
            run.learn(int(t), progress=False)
            seconds += time.perf_counter() - started
            q_err = float(np.abs(first.q[0][states] - solved["q"][states]).mean())
            pi = first.policy_table(0)
            kept = exact.outcome(pi, exact.best_response(pi, 0.9))["won"]
            readings.append({"steps": int(t), "seconds": round(seconds, 1),
                             "q_error": round(q_err, 4), "kept": round(kept, 4),
                             "rows_learned": int(first.seen)})  # fmt: skip
    return {"readings": readings}


def matrix_game(game: str, arm: str, seed: int, steps: int) -> dict[str, Any]:
    keys, run_keys = [], ()
    if arm != "rollout":
        rows = 16  # the config's rollout_rows
        keys = ["learn_from=replay"]
        run_keys = ("learner.samples_per_insert=1", f"learner.learning_starts={rows}",
                    f"algo.batch_size={rows}")  # fmt: skip
    r = wolf_phc.run(game, True, seed, steps, 50, keys, run_keys)
    return {"last_1000": r["last_1000"], "seconds": round(r["seconds"], 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--soccer-steps", type=int, default=200_000)
    p.add_argument("--matrix-steps", type=int, default=100_000)
    p.add_argument("--only", choices=("soccer", "matrix"), default=None)
    p.add_argument("--arms", nargs="+", choices=list(ARMS), default=list(ARMS)[:3],
                   help="soccer's arms")  # fmt: skip
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    results: dict[str, Any] = {"soccer": {}, "matrix": {}}
    if args.only != "matrix":
        solved = exact.solve(0.9)
        for seed in args.seeds:
            for arm in args.arms:
                r = soccer(arm, seed, args.soccer_steps, solved)
                results["soccer"].setdefault(arm, []).append(r)
                last = r["readings"][-1]
                print(f"soccer {arm} seed {seed}: " + "; ".join(
                    f"{x['steps']}: |Q-Q*| {x['q_error']:.3f} kept {x['kept']:.1%} "
                    f"{x['seconds']:.0f} s" for x in r["readings"]) +
                    f" (final |Q-Q*| {last['q_error']:.3f})", flush=True)  # fmt: skip
    if args.only != "soccer":
        for game in ("matching_pennies", "rock_paper_scissors"):
            for arm in ("rollout", "replay x1"):
                for seed in args.seeds:
                    r = matrix_game(game, arm, seed, args.matrix_steps)
                    results["matrix"].setdefault(game, {}).setdefault(arm, []).append(r)
                    print(f"{game} WoLF-PHC {arm} seed {seed}: L1 over the last 1000 steps "
                          f"{r['last_1000']:.3f}, {r['seconds']:.0f} s", flush=True)  # fmt: skip
    print("\narm | " + " | ".join(["soccer |Q-Q*|", "soccer kept vs best response", "seconds"]))
    print("---|---|---|---")
    for arm, runs in results["soccer"].items():
        last = [r["readings"][-1] for r in runs]
        print(f"{arm} | " + " | ".join(" ".join(f"{x[k]:.3g}" for x in last)
                                       for k in ("q_error", "kept", "seconds")))  # fmt: skip
    for game, arms in results["matrix"].items():
        for arm, runs in arms.items():
            print(f"{game} {arm} | L1 " + " ".join(f"{r['last_1000']:.3f}" for r in runs)
                  + " | " + " ".join(f"{r['seconds']:.0f}" for r in runs))  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                        "results": results}, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
