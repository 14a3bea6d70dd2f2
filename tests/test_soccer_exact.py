"""The exact solution of 1 v 1 soccer (benchmarks/soccer_exact.py), the ground truth the
minimax-Q benchmark is read against: its model is the env's game, its maximin is the linear
program's, its value is the game's, and the learner's update converges to it."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest
from scipy.optimize import linprog

from marl_zenoh.algorithms import minimaxq
from marl_zenoh.envs import soccer
from tests.helpers import ROOT
from tests.test_tabular import SOCCER, learner_of

spec = importlib.util.spec_from_file_location("soccer_exact", ROOT / "benchmarks/soccer_exact.py")
assert spec is not None and spec.loader is not None
exact = importlib.util.module_from_spec(spec)
sys.modules["soccer_exact"] = exact
spec.loader.exec_module(exact)


def linprog_value(payoff: np.ndarray) -> float:
    rows, cols = payoff.shape
    c = np.zeros(rows + 1)
    c[-1] = -1.0
    res = linprog(
        c,
        A_ub=np.hstack([-payoff.T, np.ones((cols, 1))]),
        b_ub=np.zeros(cols),
        A_eq=np.append(np.ones(rows), 0.0)[None],
        b_eq=[1.0],
        bounds=[(0.0, 1.0)] * rows + [(None, None)],
        method="highs",
    )
    return float(-res.fun)


def test_the_simplex_maximin_matches_linprog_on_many_matrices() -> None:
    rng = np.random.default_rng(0)
    for k in range(400):
        rows, cols = int(rng.integers(1, 6)), int(rng.integers(1, 6))
        if k % 3 == 0:  # ties and degenerate games, as a table starting at q_init has
            payoff = rng.integers(-1, 2, size=(rows, cols)).astype(np.float64)
        else:
            payoff = rng.normal(size=(rows, cols)) * 10.0 ** rng.integers(-3, 2)
        pi = minimaxq.simplex_maximin(payoff)
        assert pi.min() >= 0 and pi.sum() == pytest.approx(1.0)
        secured = float((pi @ payoff).min())
        assert secured == pytest.approx(linprog_value(payoff), abs=1e-9 * max(1, abs(payoff).max()))


def test_the_model_is_the_env_game() -> None:
    """From random states and action pairs, the env's next states (draws off) come with the
    model's probabilities: 1/2 per execution order."""
    nxt, rew = exact.model()
    rng = np.random.default_rng(1)
    env = soccer.Soccer(draw_probability=0.0)
    env.reset(seed=2)
    states = exact.valid_states()
    for _ in range(60):
        s = int(rng.choice(states))
        a, o = (int(x) for x in rng.integers(0, 5, 2))
        want: dict[tuple[int, float], float] = {}
        for k in range(2):
            key = (int(nxt[s, a, o, k]), float(rew[s, a, o, k]))
            want[key] = want.get(key, 0.0) + 0.5
        got: dict[tuple[int, float], int] = {}
        trials = 400
        for _ in range(trials):
            c0, c1, holder = exact.decode(s)
            env.agents = list(env.possible_agents)
            env.pos[0], env.pos[1] = divmod(c0, 5), divmod(c1, 5)
            env.holder, env.t = holder, 0
            obs, r, *_ = env.step({"team1_0": a, "team2_0": o})
            key = (exact.GOAL, r["team1_0"]) if r["team1_0"] else (
                exact.index(*(int(x) for x in obs["team1_0"]))
            , 0.0)  # fmt: skip
            got[key] = got.get(key, 0) + 1
        assert set(got) <= set(want)
        for key, p in want.items():
            assert got.get(key, 0) / trials == pytest.approx(p, abs=0.1)


@pytest.fixture(scope="module")
def solved() -> dict[str, np.ndarray]:
    return exact.solve(0.9, tol=1e-7)


def test_the_exact_solution_is_the_games_value(solved) -> None:
    """V* is the maximin of its own backup (a fixed point), the game is symmetric (whoever
    starts with the ball is ahead by as much), and the minimax policy keeps half its decided
    games against itself and nearly half against its exact best response, far above the
    benchmark's 30% bar."""
    states = exact.valid_states()
    q = exact.backup(solved["v"], 0.9)
    for s in states[::7]:
        assert minimaxq.maximin(q[s])[1] == pytest.approx(solved["v"][s], abs=1e-6)
    first, second = solved["v"][exact.start_states()]
    assert first == pytest.approx(-second, abs=1e-6) and first > 0.1
    pi, pi2 = solved["pi"], solved["pi2"]
    assert exact.outcome(pi, pi2)["won"] == pytest.approx(0.5, abs=1e-6)
    assert exact.outcome(pi, exact.best_response(pi, 0.9))["won"] > 0.45
    # The hand-built player is fully exploitable, and the minimax policy does not lose to it.
    hand = exact.hand_built_table(1)
    assert exact.outcome(hand, exact.best_response(hand, 0.9))["won"] == 0.0
    assert exact.outcome(pi, exact.hand_built_table(2))["won"] > 0.5


def test_the_minimaxq_update_converges_to_the_exact_q(solved) -> None:
    """The learner's own path (learn(): state indexing, the opponent's action, the
    termination) fed 8 sweeps of soccer's transitions from every state and action pair moves
    its table toward Q* (alpha 0.4 held: within its noise)."""
    learner = learner_of(
        SOCCER,
        {
            "a": {"kind": "minimaxq", "agents": "team1_0"},
            "b": {"kind": "random", "agents": "team2_0"},
        },
        gamma=0.9,
        alpha=0.4,
        q_init=1.0,
    )
    nxt, rew = exact.model()
    states = exact.valid_states()
    obs_of = np.zeros((exact.STATES, 42), np.float32)
    for s in states:
        c0, c1, holder = exact.decode(s)
        obs_of[s, [c0, 20 + c1, 40 + holder]] = 1.0
    eye = np.eye(5, dtype=np.float32)
    rng = np.random.default_rng(0)
    s = np.repeat(states, 25)
    a, o = np.tile(np.repeat(np.arange(5), 5), len(states)), np.tile(np.arange(5), 5 * len(states))
    start = np.abs(learner.q[0][states] - solved["q"][states]).mean()
    for _ in range(8):
        order = rng.integers(0, 2, len(s))
        to, r = nxt[s, a, o, order], rew[s, a, o, order].astype(np.float32)
        term = ((to == exact.GOAL) | (rng.random(len(s)) < 0.1)).astype(np.float32)
        s2 = np.where(to == exact.GOAL, s, to)
        learner.learn([obs_of[s]] * 2, [eye[a], eye[o]], [r, -r], [obs_of[s2]] * 2,
                      [term, term], np.ones(len(s)))  # fmt: skip
    error = np.abs(learner.q[0][states] - solved["q"][states]).mean()
    assert start > 0.9 and error < 0.45
    # Where the game is clearly won or lost, the learned value says so.
    clear = states[np.abs(solved["v"][states]) > 0.3]
    agree = np.sign(learner.values(0)[clear]) == np.sign(solved["v"][clear])
    assert agree.mean() > 0.8  # 0.87 here; a value of the wrong side's perspective, 0.13


@pytest.mark.parametrize("bad", [np.full(5, np.nan), np.eye(5)[0]])
def test_maximin_falls_back_to_linprog_when_the_simplex_answer_is_unusable(
    monkeypatch, bad
) -> None:
    """A tableau lost in rounding (NaN, or a strategy worse than the best pure action) must not
    reach the table: maximin then takes HiGHS's answer."""
    rng = np.random.default_rng(3)
    payoff = rng.normal(size=(5, 5))
    payoff[0] = -10.0  # the first action is the worst: the bad answer above plays it
    monkeypatch.setattr(minimaxq, "simplex_maximin", lambda _p: bad.copy())
    pi, value, solved = minimaxq.maximin(payoff)
    assert solved and np.isfinite(pi).all() and pi.sum() == pytest.approx(1.0)
    assert value == pytest.approx(linprog_value(payoff), abs=1e-7)
