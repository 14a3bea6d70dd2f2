"""The 1 v 1 soccer game (marl_zenoh.envs.soccer) solved exactly: its transition model built
from the env's own move rule, Shapley's value iteration with each state's maximin solved
exactly, and exact scores of stationary policies against each other and against a best
response.

    nice -n 19 .venv/bin/python benchmarks/soccer_exact.py [--gamma 0.9] [--out exact.json]

A state is the env's observation index (tabular.state_index): (cell of team1_0 * 20 + cell
of team2_0) * 2 + holder, cells row * 5 + column; 800 indices, of which the 760 with the two
players apart are states. A step draws one of the two execution orders with probability 1/2
each and applies the two moves in it (Soccer._move; a goal stops the step), and a step that
ends without a goal ends the game as a draw (value 0) with probability `draw_probability`.
So, from team1_0's side, with d the draw probability:

    Q*(s, a, o) = sum over the two orders (1/2) [ +-1 at a goal, else (1 - d) gamma V*(s') ]
    V*(s) = max_pi min_o sum_a pi(a) Q*(s, a, o)

`exact_team1` / `exact_team2` play the exact minimax policy (gamma 0.9) as a scripted team
(`Scripted("soccer_exact:exact_team1")`, benchmarks/ on the path), sampling it.
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path
from typing import Any

import numpy as np

from marl_zenoh.algorithms.minimaxq import maximin
from marl_zenoh.envs import soccer

CELLS = soccer.ROWS * soccer.COLS
STATES = CELLS * CELLS * 2
A = len(soccer.ACTIONS)
ORDERS = ((0, 1), (1, 0))
START_CELLS = tuple(r * soccer.COLS + c for r, c in (soccer.START[1][0], soccer.START[2][0]))
GOAL = -1  # next state of a step that scored


def index(c0: int, c1: int, holder: int) -> int:
    return (c0 * CELLS + c1) * 2 + holder


def decode(s: int) -> tuple[int, int, int]:
    cells, holder = divmod(s, 2)
    c0, c1 = divmod(cells, CELLS)
    return c0, c1, holder


def valid_states() -> np.ndarray:
    return np.array([s for s in range(STATES) if decode(s)[0] != decode(s)[1]])


def start_states() -> np.ndarray:
    """The two states a game starts in (possession drawn at random), each with probability
    1/2."""
    return np.array([index(*START_CELLS, h) for h in (0, 1)])


@functools.cache
def model() -> tuple[np.ndarray, np.ndarray]:
    """(nxt, rew), both [STATES, A, A, 2] over (state, team1_0's action, team2_0's action,
    execution order): the state after the two moves (GOAL if one scored) and team1_0's reward
    (+1, -1 at a goal, else 0). Impossible states (both in one cell) lead to themselves."""
    env = soccer.Soccer(draw_probability=0.0)
    env.reset(seed=0)
    nxt = np.zeros((STATES, A, A, 2), np.int64)
    rew = np.zeros((STATES, A, A, 2))
    for s in range(STATES):
        c0, c1, holder = decode(s)
        if c0 == c1:
            nxt[s] = s
            continue
        for a in range(A):
            for o in range(A):
                for k, order in enumerate(ORDERS):
                    env.pos[0] = divmod(c0, soccer.COLS)
                    env.pos[1] = divmod(c1, soccer.COLS)
                    env.holder = holder
                    scored = 0
                    for i in order:
                        scored = env._move(i, (a, o)[i])
                        if scored:
                            break
                    if scored:
                        nxt[s, a, o, k] = GOAL
                        rew[s, a, o, k] = 1.0 if scored == 1 else -1.0
                    else:
                        p = env.pos
                        nxt[s, a, o, k] = index(
                            int(p[0, 0] * soccer.COLS + p[0, 1]),
                            int(p[1, 0] * soccer.COLS + p[1, 1]),
                            env.holder,
                        )
    return nxt, rew


def backup(v: np.ndarray, gamma: float, draw: float = 0.1) -> np.ndarray:
    """Q(s, a, o) [STATES, A, A] of team1_0 given the state values v (team1_0's)."""
    nxt, rew = model()
    cont = np.where(nxt == GOAL, 0.0, (1.0 - draw) * gamma * v[np.maximum(nxt, 0)])
    return (rew + cont).mean(axis=-1)


def solve(gamma: float = 0.9, draw: float = 0.1, tol: float = 1e-10) -> dict[str, np.ndarray]:
    """Shapley's value iteration to `tol`: Q* [STATES, A, A], V* [STATES] and team1_0's maximin
    policy [STATES, A], all from team1_0's side (team2_0's are the negated, transposed game's);
    impossible states keep value 0 and the uniform policy."""
    states = valid_states()
    v = np.zeros(STATES)
    pi = np.full((STATES, A), 1.0 / A)
    pi2 = np.full((STATES, A), 1.0 / A)
    for _ in range(10_000):
        q = backup(v, gamma, draw)
        new = v.copy()
        for s in states:
            pi[s], new[s], _ = maximin(q[s])
        change = float(np.abs(new - v).max())
        v = new
        if change < tol:
            break
    q = backup(v, gamma, draw)
    for s in states:
        pi[s], v[s], _ = maximin(q[s])
        pi2[s], _, _ = maximin(-q[s].T)
    return {"q": q, "v": v, "pi": pi, "pi2": pi2}


def outcome(pi1: np.ndarray, pi2: np.ndarray, draw: float = 0.1) -> dict[str, float]:
    """Exact probabilities that team1_0 wins, loses, or the game is drawn, from the start
    (possession at random), with team1_0 playing pi1 and team2_0 pi2 ([STATES, A] each), games
    uncut (the benchmark cuts at 100 steps, which a game outlives with probability 0.9^100)."""
    nxt, rew = model()
    states = valid_states()
    where = {s: k for k, s in enumerate(states)}
    n = len(states)
    p = np.zeros((n, n))
    win, loss = np.zeros(n), np.zeros(n)
    for k, s in enumerate(states):
        joint = np.outer(pi1[s], pi2[s])
        for order in range(2):
            for a in range(A):
                for o in range(A):
                    w = 0.5 * joint[a, o]
                    if not w:
                        continue
                    t = nxt[s, a, o, order]
                    if t == GOAL:
                        if rew[s, a, o, order] > 0:
                            win[k] += w
                        else:
                            loss[k] += w
                    else:
                        p[k, where[t]] += (1.0 - draw) * w
    lhs = np.eye(n) - p
    w_s, l_s = np.linalg.solve(lhs, win), np.linalg.solve(lhs, loss)
    starts = [where[s] for s in start_states()]
    wins, losses = float(w_s[starts].mean()), float(l_s[starts].mean())
    return {"win": wins, "loss": losses, "draw": 1.0 - wins - losses,
            "won": wins / (wins + losses)}  # fmt: skip


def best_response(pi1: np.ndarray, gamma: float, draw: float = 0.1) -> np.ndarray:
    """team2_0's deterministic best response [STATES, A] (one-hot) to team1_0's fixed pi1,
    maximising team2_0's return discounted by gamma (gamma 1: its expected goal difference)."""
    states = valid_states()
    v = np.zeros(STATES)  # team1_0's value under pi1 against the best response
    for _ in range(10_000):
        q = backup(v, gamma, draw)  # [S, a, o], team1_0's side
        against = np.einsum("sa,sao->so", pi1, q)  # team1_0's value per reply o
        new = np.zeros(STATES)
        new[states] = against[states].min(axis=-1)
        change = float(np.abs(new - v).max())
        v = new
        if change < 1e-12:
            break
    reply = np.einsum("sa,sao->so", pi1, backup(v, gamma, draw)).argmin(axis=-1)
    return np.eye(A)[reply]


@functools.cache
def exact_policy() -> tuple[np.ndarray, np.ndarray]:
    solved = solve(0.9)
    return solved["pi"], solved["pi2"]


RNG = np.random.default_rng(0)


def _play(obs: np.ndarray, side: int) -> int:
    obs = np.asarray(obs)
    s = index(int(np.argmax(obs[:CELLS])), int(np.argmax(obs[CELLS : 2 * CELLS])),
              int(np.argmax(obs[2 * CELLS :])))  # fmt: skip
    pi = exact_policy()[side - 1][s]
    return int(RNG.choice(A, p=pi / pi.sum()))


def exact_team1(obs: np.ndarray) -> int:
    """The exact minimax policy (gamma 0.9) as team1_0, sampled, from a flattened observation."""
    return _play(obs, 1)


def exact_team2(obs: np.ndarray) -> int:
    """The exact minimax policy (gamma 0.9) as team2_0, sampled."""
    return _play(obs, 2)


def hand_built_table(side: int) -> np.ndarray:
    """soccer.hand_built as a one-hot policy table [STATES, A] for team `side`."""
    out = np.full((STATES, A), 1.0 / A)
    for s in valid_states():
        c0, c1, holder = decode(s)
        obs = np.zeros(2 * CELLS + 2)
        obs[c0], obs[CELLS + c1], obs[2 * CELLS + holder] = 1.0, 1.0, 1.0
        out[s] = np.eye(A)[soccer.hand_built(obs, side)]
    return out


def report(gamma: float) -> dict[str, Any]:
    solved = solve(gamma)
    pi, pi2 = solved["pi"], solved["pi2"]
    uniform = np.full((STATES, A), 1.0 / A)
    hand2 = hand_built_table(2)
    starts = start_states()
    out: dict[str, Any] = {
        "gamma": gamma,
        "v_start": [float(solved["v"][s]) for s in starts],
        "mixed_states": int((pi[valid_states()].max(axis=-1) < 1 - 1e-6).sum()),
        "vs_random": outcome(pi, uniform),
        "vs_hand_built": outcome(pi, hand2),
        "vs_self": outcome(pi, pi2),
        "hand_built_vs_random": outcome(hand_built_table(1), uniform),
        "hand_built_vs_hand_built": outcome(hand_built_table(1), hand2),
    }
    for g in (0.9, 1.0):
        out[f"vs_best_response_gamma_{g}"] = outcome(pi, best_response(pi, g))
        out[f"hand_built_vs_its_best_response_gamma_{g}"] = outcome(
            hand_built_table(1), best_response(hand_built_table(1), g)
        )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--gamma", type=float, nargs="+", default=[0.9, 1.0])
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    results = [report(g) for g in args.gamma]
    for r in results:
        print(json.dumps(r, indent=1))
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
