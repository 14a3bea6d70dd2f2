"""Repeated two-player matrix games as PettingZoo parallel envs: matching pennies,
rock-paper-scissors and the prisoner's dilemma, `env.name =
"marl_zenoh.envs.matrix:rock_paper_scissors"` (or `:matching_pennies`, `:prisoners_dilemma`).

Two players, `player_0` (the row player) and `player_1`, choose at once every round and are
paid from the game's payoff matrices. The game has one state: each player observes Discrete(1),
always 0, so a table kind keeps one row per game. Rounds never end the game; `max_cycles`
rounds make an episode (truncated, so learners bootstrap through the cut). Matching pennies and
rock-paper-scissors are zero-sum (declared for minimaxq); their one Nash equilibrium is mixed
and uniform, which `EQUILIBRIA` holds for the studies and tests. `render_mode`: "ansi" or
"rgb_array" (the payoff grid with the last round's cell lit).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_zenoh.envs import declare_zero_sum

GAMES: dict[str, tuple[tuple[str, ...], np.ndarray]] = {
    # (actions, payoffs [row action, column action, player]).
    "matching_pennies": (
        ("heads", "tails"),
        np.array([[[1, -1], [-1, 1]], [[-1, 1], [1, -1]]], np.float32),
    ),
    "rock_paper_scissors": (
        ("rock", "paper", "scissors"),
        np.array(
            [
                [[0, 0], [-1, 1], [1, -1]],
                [[1, -1], [0, 0], [-1, 1]],
                [[-1, 1], [1, -1], [0, 0]],
            ],
            np.float32,
        ),
    ),
    # Temptation 5 > reward 3 > punishment 1 > sucker 0: defecting dominates.
    "prisoners_dilemma": (
        ("cooperate", "defect"),
        np.array([[[3, 3], [0, 5]], [[5, 0], [1, 1]]], np.float32),
    ),
}

EQUILIBRIA: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "matching_pennies": (np.full(2, 0.5), np.full(2, 0.5)),
    "rock_paper_scissors": (np.full(3, 1 / 3), np.full(3, 1 / 3)),
    "prisoners_dilemma": (np.array([0.0, 1.0]), np.array([0.0, 1.0])),
}
"""Each game's Nash equilibrium: the row and column players' strategies."""

PLAYERS = ("player_0", "player_1")


class MatrixGame(ParallelEnv):
    metadata: dict[str, Any] = {  # noqa: RUF012 (each game's instance names itself)
        "name": "matrix_v0",
        "render_modes": ["ansi", "rgb_array"],
        "render_fps": 2,
    }

    def __init__(self, game: str, max_cycles: int = 25, render_mode: str | None = None):
        if game not in GAMES:
            raise ValueError(f"game must be one of {', '.join(GAMES)}, got {game!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}")
        self.game = game
        self.actions, self.payoff = GAMES[game]
        self.metadata = {**self.metadata, "name": f"{game}_v0"}
        self.possible_agents = list(PLAYERS)
        self.agents = list(self.possible_agents)
        self.max_cycles = max_cycles
        self.render_mode = render_mode
        self._obs_space = spaces.Discrete(1)
        self._act_space = spaces.Discrete(len(self.actions))
        self.t = 0
        self.last: tuple[int, int] | None = None

    def observation_space(self, agent: str) -> Any:
        return self._obs_space

    def action_space(self, agent: str) -> Any:
        return self._act_space

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        self.agents = list(self.possible_agents)
        self.t = 0
        self.last = None
        return {a: 0 for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        a, b = int(actions[PLAYERS[0]]), int(actions[PLAYERS[1]])
        n = len(self.actions)
        if not (0 <= a < n and 0 <= b < n):
            raise ValueError(f"{self.game}: actions {a}, {b} outside Discrete({n})")
        self.t += 1
        self.last = (a, b)
        pay = self.payoff[a, b]
        cut = self.t >= self.max_cycles
        if cut:
            self.agents = []
        return (
            {p: 0 for p in PLAYERS},
            {p: float(pay[i]) for i, p in enumerate(PLAYERS)},
            {p: False for p in PLAYERS},
            {p: cut for p in PLAYERS},
            {p: {} for p in PLAYERS},
        )

    def render(self) -> Any:
        if self.render_mode == "ansi":
            if self.last is None:
                return f"{self.game}: no round played yet"
            a, b = self.last
            pay = self.payoff[a, b]
            return (f"{self.game} round {self.t}: {self.actions[a]} vs {self.actions[b]} -> "
                    f"{pay[0]:g}, {pay[1]:g}")  # fmt: skip
        if self.render_mode == "rgb_array":
            return self._frame()
        return None

    def _frame(self) -> np.ndarray:
        """The payoff grid (rows: player_0's actions, columns: player_1's), each cell shaded by
        the row player's payoff (green for a gain, red for a loss), the last round's cell
        framed in black; a free band on top for the step counter."""
        cell, top = 90, 40
        n = len(self.actions)
        img = np.full((top + n * cell, n * cell, 3), 235, np.uint8)
        scale = float(np.abs(self.payoff).max()) or 1.0
        for i in range(n):
            for j in range(n):
                v = float(self.payoff[i, j, 0]) / scale
                colour = (
                    (235 - 120 * v, 235, 235 - 120 * v)
                    if v >= 0
                    else (235, 235 + 120 * v, 235 + 120 * v)
                )
                y, x = top + i * cell, j * cell
                img[y + 3 : y + cell - 3, x + 3 : x + cell - 3] = np.clip(colour, 0, 255)
        if self.last is not None:
            y, x = top + self.last[0] * cell, self.last[1] * cell
            for t in range(4):
                img[y + t, x : x + cell] = img[y + cell - 1 - t, x : x + cell] = 0
                img[y : y + cell, x + t] = img[y : y + cell, x + cell - 1 - t] = 0
        return img

    def close(self) -> None:
        pass


def _players(names: Any) -> tuple[tuple[str, ...], tuple[str, ...]]:
    return (names[0],), (names[1],)


@declare_zero_sum(_players)
def matching_pennies(max_cycles: int = 25, render_mode: str | None = None) -> MatrixGame:
    """Matching pennies: player_0 wins 1 from player_1 when the coins match, loses 1 when not."""
    return MatrixGame("matching_pennies", max_cycles, render_mode)


@declare_zero_sum(_players)
def rock_paper_scissors(max_cycles: int = 25, render_mode: str | None = None) -> MatrixGame:
    """Rock-paper-scissors: the winner takes 1 from the loser, a tie pays nothing."""
    return MatrixGame("rock_paper_scissors", max_cycles, render_mode)


def prisoners_dilemma(max_cycles: int = 25, render_mode: str | None = None) -> MatrixGame:
    """The prisoner's dilemma (not zero-sum): 3 each for mutual cooperation, 1 each for mutual
    defection, 5 to a defector against a cooperator, who gets 0."""
    return MatrixGame("prisoners_dilemma", max_cycles, render_mode)
