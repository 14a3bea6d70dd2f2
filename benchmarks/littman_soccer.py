"""Littman's soccer table (Littman, 1994, Table 1), reproduced in direction: minimax-Q and
Q-learning players trained against a random opponent (MR, QR) and in self-play (MM, QQ), each
then scored against a random player, the hand-written player, and a challenger: a Q-learner
trained to beat that player's fixed policy.

    nice -n 10 .venv/bin/python benchmarks/littman_soccer.py --seeds 0 1 2 \
        [--steps 300000] [--challenger-steps 100000] [--games 2000] [--out results.json]

Everything runs in this process through the library API (marl_zenoh.MARL): each player is
trained as team1_0 (self-play: both sides learn, team1_0 is kept), saved, and played as a
frozen team (kind frozen, its policy sampled as in training, without exploration) against
team2_0: Random, the scripted `marl_zenoh.envs.soccer:hand_built_team2`, or a QLearning
challenger trained against the frozen player for --challenger-steps and then played greedily.
`--players exact` scores the game's exact minimax policy (benchmarks/soccer_exact.py) the same
way, untrained: what the challenger bar allows.
"won" is the share of decided games the player won (Littman's measure: a game also ends as a
draw with probability 0.1 per step, and draws are counted apart); each figure is over --games
games on fixed seeds. Littman trained 10^6 steps, with alpha decaying from 1 to 0.01 over them
and exploration 0.2; the defaults are shorter, with the same schedules scaled to the budget,
and far from converged: minimax-Q needs about 10^6 steps here (19,000 entries of Q(s, a, o)),
and a challenger as many to find a player's exploits (docs/results.md runs 10^6 for both).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from marl_zenoh import MARL, Frozen, MinimaxQ, QLearning, Random, Scripted, config
from marl_zenoh.rollout import VectorEnv

# Games end by a goal or the draw (0.1 per step); the cut at 100 steps almost never comes.
BASE = config.from_dict({"env": {"name": "marl_zenoh.envs.soccer:parallel_env", "max_cycles": 100}})
HAND_BUILT = "marl_zenoh.envs.soccer:hand_built_team2"
EXACT = "soccer_exact:exact_team1"  # the exact minimax policy (benchmarks/soccer_exact.py)
ALGO = {"gamma": 0.9}


def learner(kind: type, steps: int) -> Any:
    """Littman's schedule over `steps`: alpha 1 -> 0.01 exponentially, exploration 0.2, Q
    starting at 1."""
    return kind(alpha=1.0, alpha_final=0.01, alpha_decay_steps=steps, q_init=1.0,
                epsilon_start=0.2, epsilon_final=0.2)  # fmt: skip


def train(first: Any, second: Any, steps: int, seed: int, path: Path) -> tuple[Path, float]:
    started = time.perf_counter()
    with MARL(
        config=BASE, agents={"team1_0": first, "team2_0": second}, seed=seed, algo=ALGO
    ) as run:
        run.learn(steps, progress=False)
        run.save(path)
    return path, time.perf_counter() - started


def play(first: Any, second: Any, games: int, seed: int) -> dict[str, float]:
    """team1_0's wins, losses and draws over `games` games on seeds seed, seed + 1, ...,
    neither side exploring."""
    with MARL(
        config=BASE, agents={"team1_0": first, "team2_0": second}, seed=seed, algo=ALGO
    ) as run:
        venv = VectorEnv(run.config.env, run.spec, [seed + i for i in range(games)])
        try:
            venv.reset()
            ends: dict[int, float] = {}
            while len(ends) < games:
                _, finished = venv.step(run.policy.act(venv.obs, explore=False))
                for e in finished:
                    ends.setdefault(e.env, e.agent_returns[0])
        finally:
            venv.close()
    r = np.array(list(ends.values()))
    wins, losses = int((r > 0).sum()), int((r < 0).sum())
    return {"won": wins / max(wins + losses, 1), "wins": wins, "losses": losses,
            "draws": int((r == 0).sum())}  # fmt: skip


PLAYERS = {
    "MR": (MinimaxQ, False),
    "MM": (MinimaxQ, True),
    "QR": (QLearning, False),
    "QQ": (QLearning, True),
    "exact": (None, False),  # not trained: the game's exact minimax policy, for the bar
}


def one_seed(seed: int, args: argparse.Namespace, folder: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in args.players:
        kind, self_play = PLAYERS[name]
        if kind is None:
            player: Any = Scripted(EXACT)
            train_s = 0.0
        else:
            second = learner(kind, args.steps) if self_play else Random()
            path, train_s = train(learner(kind, args.steps), second, args.steps, seed,
                                  folder / f"{name}_{seed}.pt")  # fmt: skip
            player = Frozen(path, source="team1_0")
        row: dict[str, Any] = {"train_s": train_s}
        row["random"] = play(player, Random(), args.games, 10_000 + seed)
        row["hand_built"] = play(player, Scripted(HAND_BUILT), args.games, 20_000 + seed)
        challenger, challenge_s = train(player, learner(QLearning, args.challenger_steps),
                                        args.challenger_steps, seed + 100,
                                        folder / f"{name}_{seed}_challenger.pt")  # fmt: skip
        row["challenge_s"] = challenge_s
        row["challenger"] = play(player, Frozen(challenger, source="team2_0"), args.games,
                                 30_000 + seed)  # fmt: skip
        out[name] = row
        print(f"seed {seed} {name}: trained {train_s:.0f} s; won vs random "
              f"{row['random']['won']:.1%}, hand-built {row['hand_built']['won']:.1%}, "
              f"challenger {row['challenger']['won']:.1%}", flush=True)  # fmt: skip
    return out


def table(results: dict[int, dict[str, Any]]) -> str:
    lines = ["player | vs random | vs hand-built | vs challenger | draws (random/hand/chall.)",
             "---|---|---|---|---"]  # fmt: skip
    for name in next(iter(results.values())):
        cells = []
        for opponent in ("random", "hand_built", "challenger"):
            won = [results[s][name][opponent]["won"] for s in results]
            cells.append(" ".join(f"{w:.1%}" for w in won) + f" (mean {np.mean(won):.1%})")
        draws = []
        for opponent in ("random", "hand_built", "challenger"):
            d = [results[s][name][opponent]["draws"] / args_games(results, s, name, opponent)
                 for s in results]  # fmt: skip
            draws.append(f"{np.mean(d):.0%}")
        lines.append(f"{name} | " + " | ".join(cells) + " | " + "/".join(draws))
    return "\n".join(lines)


def args_games(results: dict[int, dict[str, Any]], seed: int, name: str, opponent: str) -> int:
    r = results[seed][name][opponent]
    return int(r["wins"] + r["losses"] + r["draws"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--steps", type=int, default=300_000, help="training steps per player")
    p.add_argument("--challenger-steps", type=int, default=100_000)
    p.add_argument("--games", type=int, default=2000, help="games per score")
    p.add_argument("--players", nargs="+", choices=list(PLAYERS), default=list(PLAYERS)[:4])
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = p.parse_args()
    results: dict[int, dict[str, Any]] = {}

    def write() -> None:
        if args.out:
            args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                            "results": results}, indent=1))  # fmt: skip

    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            results[seed] = one_seed(seed, args, Path(tmp))
            write()  # each seed as it ends
    print(
        f"\nseeds {args.seeds}, {args.steps} training steps, {args.challenger_steps} "
        f"challenger steps, {args.games} games per score; won: share of decided games\n"
    )
    print(table(results))


if __name__ == "__main__":
    main()
