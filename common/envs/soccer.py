"""Littman's soccer (Littman, 1994, "Markov games as a framework for multi-agent reinforcement
learning"), as a PettingZoo parallel env: `env.name = "marl_zenoh.envs.soccer:parallel_env"`.

A 4 x 5 grid, two teams (one player each by default; `nb_pl_team1`, `nb_pl_team2` as in the
`marl` package's DiscreteSoccerEnv) and one ball, held by a player. Team 1 starts on the left
and attacks the goal right of the last column, team 2 starts on the right and attacks the left
one; a goal is the two middle rows of an end. Actions: 0 N, 1 S, 2 E, 3 W, 4 stand, executed
one player at a time in a random order each step. A player moving into another's cell does
not move, and if it held the ball the ball passes to the one standing there. Carrying the ball
into a goal scores for the side that attacks that goal: +1 to each of its players, -1 to each
of the other's, and the game ends (terminated). A step that ends without a goal ends the game
as a draw with probability `draw_probability` (0.1; terminated, rewards 0); `max_cycles` cuts
a game by truncation (100 by default, which a game outlives with probability 0.9^100).

Every player observes the whole state, MultiDiscrete([20] * players + [players]): each
player's cell (row * 5 + column; team 1's players first, then team 2's) and which player holds
the ball. The ball starts with a player drawn at random. `render_mode`: "ansi" (text) or
"rgb_array" (frames for `marl eval --render`).

`hand_built_team1` / `hand_built_team2` are a hand-written player of the 1 v 1 game for a
scripted team (`function = "marl_zenoh.envs.soccer:hand_built_team1"`): with the ball it runs
for the goal, stepping around the other player in its way; without it, it stands in front of
the carrier on the carrier's way to the goal it defends.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marl_zenoh.envs import declare_zero_sum

ROWS, COLS = 4, 5
GOAL_ROWS = (1, 2)
ACTIONS = ("N", "S", "E", "W", "stand")
MOVES = ((-1, 0), (1, 0), (0, 1), (0, -1), (0, 0))
N, S, E, W, STAND = range(5)
MAX_TEAM = 4
# Starting cells, in the order a team's players take them: team 1 on the left, team 2 on the
# right (Littman's figure: the two players apart on different rows).
START = {
    1: ((2, 1), (1, 1), (3, 1), (0, 1)),
    2: ((1, 3), (2, 3), (0, 3), (3, 3)),
}


def _sides(names: Sequence[str]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    return (tuple(n for n in names if n.startswith("team1")),
            tuple(n for n in names if n.startswith("team2")))  # fmt: skip


class Soccer(ParallelEnv):
    metadata: ClassVar[dict[str, Any]] = {
        "name": "soccer_v0",
        "render_modes": ["ansi", "rgb_array"],
        "render_fps": 2,
    }

    def __init__(
        self,
        nb_pl_team1: int = 1,
        nb_pl_team2: int = 1,
        max_cycles: int = 100,
        draw_probability: float = 0.1,
        render_mode: str | None = None,
    ):
        for name, n in (("nb_pl_team1", nb_pl_team1), ("nb_pl_team2", nb_pl_team2)):
            if not isinstance(n, int) or not 1 <= n <= MAX_TEAM:
                raise ValueError(f"{name} must be a whole number from 1 to {MAX_TEAM}, got {n!r}")
        if not 0.0 <= draw_probability < 1.0:
            raise ValueError(f"draw_probability must be in [0, 1), got {draw_probability!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}")
        self.sizes = (nb_pl_team1, nb_pl_team2)
        self.possible_agents = [f"team1_{i}" for i in range(nb_pl_team1)] + [
            f"team2_{i}" for i in range(nb_pl_team2)
        ]
        self.agents = list(self.possible_agents)
        self.side = [1] * nb_pl_team1 + [2] * nb_pl_team2  # per player
        self.max_cycles = max_cycles
        self.draw_probability = draw_probability
        self.render_mode = render_mode
        n = len(self.possible_agents)
        self._obs_space = spaces.MultiDiscrete([ROWS * COLS] * n + [n])
        self._act_space = spaces.Discrete(len(ACTIONS))
        self.rng = np.random.default_rng()
        self.pos = np.zeros((n, 2), np.int64)
        self.holder = 0
        self.t = 0
        self.last: tuple[int, ...] = ()  # the last step's actions, for rendering
        self.score = (0, 0)  # goals of team 1 and team 2 in the game shown (0 or 1)

    def observation_space(self, agent: str) -> Any:
        return self._obs_space

    def action_space(self, agent: str) -> Any:
        return self._act_space

    def state(self) -> np.ndarray:
        cells = self.pos[:, 0] * COLS + self.pos[:, 1]
        return np.append(cells, self.holder).astype(np.int64)

    def _obs(self) -> dict[str, Any]:
        s = self.state()
        return {a: s.copy() for a in self.possible_agents}

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        counts = {1: 0, 2: 0}
        for i, side in enumerate(self.side):
            self.pos[i] = START[side][counts[side]]
            counts[side] += 1
        self.holder = int(self.rng.integers(len(self.possible_agents)))
        self.t = 0
        self.last = ()
        self.score = (0, 0)
        return self._obs(), {a: {} for a in self.agents}

    def _move(self, i: int, action: int) -> int:
        """Player i's action applied; the side that scored (1 or 2), or 0."""
        dr, dc = MOVES[action]
        if (dr, dc) == (0, 0):
            return 0
        r, c = int(self.pos[i, 0]) + dr, int(self.pos[i, 1]) + dc
        if not 0 <= c < COLS:
            # Off an end: into the goal there (scored for the side attacking it) with the
            # ball in a goal row; else the edge stops the move.
            if self.holder == i and r in GOAL_ROWS:
                return 1 if c >= COLS else 2
            return 0
        if not 0 <= r < ROWS:
            return 0
        occupant = np.flatnonzero((self.pos[:, 0] == r) & (self.pos[:, 1] == c))
        if occupant.size:  # the move fails; the ball goes to the one standing there
            if self.holder == i:
                self.holder = int(occupant[0])
            return 0
        self.pos[i] = (r, c)
        return 0

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        acts = tuple(int(actions[a]) for a in self.possible_agents)
        for a in acts:
            if not 0 <= a < len(ACTIONS):
                raise ValueError(f"soccer: action {a} outside Discrete({len(ACTIONS)})")
        self.t += 1
        self.last = acts
        scored = 0
        for i in self.rng.permutation(len(acts)):
            scored = self._move(int(i), acts[i])
            if scored:
                break
        rewards = {a: 0.0 for a in self.possible_agents}
        if scored:
            for name, side in zip(self.possible_agents, self.side, strict=True):
                rewards[name] = 1.0 if side == scored else -1.0
            self.score = (1, 0) if scored == 1 else (0, 1)
        ended = bool(scored) or bool(self.rng.random() < self.draw_probability)
        cut = not ended and self.t >= self.max_cycles
        obs = self._obs()
        terms = {a: ended for a in self.possible_agents}
        truncs = {a: cut for a in self.possible_agents}
        infos = {a: {"scored": scored} for a in self.possible_agents}
        if ended or cut:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def render(self) -> Any:
        if self.render_mode == "ansi":
            return render_text(self.pos, self.holder, self.side)
        if self.render_mode == "rgb_array":
            return render_frame(self.pos, self.holder, self.side)
        return None

    def close(self) -> None:
        pass


@declare_zero_sum(_sides)
def parallel_env(**kwargs: Any) -> Soccer:
    """The soccer game (keyword arguments as Soccer's: nb_pl_team1, nb_pl_team2, max_cycles,
    draw_probability, render_mode)."""
    return Soccer(**kwargs)


def render_text(pos: np.ndarray, holder: int, side: list[int]) -> str:
    """The grid as text: team 1's players as 1, team 2's as 2, the ball carrier in capitals
    (A for team 1, B for team 2); the goals as | at the ends of the middle rows."""
    lines = []
    for r in range(ROWS):
        row = []
        for c in range(COLS):
            here = [i for i in range(len(side)) if tuple(pos[i]) == (r, c)]
            if not here:
                row.append(".")
            elif here[0] == holder:
                row.append("A" if side[here[0]] == 1 else "B")
            else:
                row.append(str(side[here[0]]))
        goal = "|" if r in GOAL_ROWS else " "
        lines.append(goal + " ".join(row) + goal)
    return "\n".join(lines)


CELL = 80  # pixels per cell in rgb_array frames
COLOURS = {1: (40, 90, 200), 2: (200, 50, 40)}


def render_frame(pos: np.ndarray, holder: int, side: list[int]) -> np.ndarray:
    """An RGB frame (H, W, 3) uint8: the green field with grid lines, the goals as white bars
    at the ends of the middle rows, players as squares in their team's colour (blue team 1,
    red team 2), the ball a white disc on its carrier. The top row is left free for the step
    counter render.py writes there."""
    margin, top = CELL // 4, CELL // 2
    h, w = top + ROWS * CELL, 2 * margin + COLS * CELL
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = (235, 235, 235)
    img[top:, margin : margin + COLS * CELL] = (70, 150, 70)
    for r in range(ROWS + 1):
        img[min(top + r * CELL, h - 1), margin : margin + COLS * CELL] = (50, 110, 50)
    for c in range(COLS + 1):
        img[top:, min(margin + c * CELL, w - 1)] = (50, 110, 50)
    g0, g1 = top + GOAL_ROWS[0] * CELL, top + (GOAL_ROWS[-1] + 1) * CELL
    img[g0:g1, : margin - 4] = (255, 255, 255)
    img[g0:g1, w - margin + 4 :] = (255, 255, 255)
    yy, xx = np.mgrid[0:CELL, 0:CELL]
    disc = (yy - CELL / 2) ** 2 + (xx - CELL / 2) ** 2 <= (CELL / 5) ** 2
    for i, (r, c) in enumerate(pos.tolist()):
        y, x = top + r * CELL, margin + c * CELL
        pad = CELL // 6
        img[y + pad : y + CELL - pad, x + pad : x + CELL - pad] = COLOURS[side[i]]
        if i == holder:
            block = img[y : y + CELL, x : x + CELL]
            block[disc] = (255, 255, 255)
    return img


def hand_built(obs: np.ndarray, side: int) -> int:
    """A hand-written player for team `side` of the 1 v 1 game, from the flattened observation
    (one-hot parts, as a scripted kind receives it)."""
    obs = np.asarray(obs)
    if obs.shape != (2 * ROWS * COLS + 2,):
        raise ValueError(f"the hand-built soccer player is for the 1 v 1 game, not {obs.shape}")
    cells = [int(np.argmax(obs[:20])), int(np.argmax(obs[20:40]))]
    holder = int(np.argmax(obs[40:]))
    me, other = (0, 1) if side == 1 else (1, 0)
    r, c = divmod(cells[me], COLS)
    forward = E if side == 1 else W
    busy = divmod(cells[other], COLS)

    def free(action: int) -> bool:
        dr, dc = MOVES[action]
        return 0 <= r + dr < ROWS and (r + dr, c + dc) != busy

    if holder == me:
        last = COLS - 1 if side == 1 else 0
        if r in GOAL_ROWS and (c == last or free(forward)):
            return forward  # run, or shoot from the last column
        if r not in GOAL_ROWS:
            toward = S if r < GOAL_ROWS[0] else N
            if free(toward):
                return toward
        if c != last and free(forward):
            return forward
        for sidestep in (N, S) if r > GOAL_ROWS[0] else (S, N):  # around the one in the way
            if free(sidestep):
                return sidestep
        return STAND
    # Defend: stand in front of the carrier, on its way to the goal this player defends.
    hr, hc = divmod(cells[other], COLS)
    back = -1 if side == 1 else 1  # from the carrier toward this side's goal
    tr, tc = min(max(hr, GOAL_ROWS[0]), GOAL_ROWS[-1]), min(max(hc + back, 0), COLS - 1)
    if (r, c) == (tr, tc):
        return STAND
    if r != tr and free(N if tr < r else S):
        return N if tr < r else S
    if c != tc and free(E if tc > c else W):
        return E if tc > c else W
    return STAND


def hand_built_team1(obs: np.ndarray) -> int:
    """The hand-written player as team 1 (team1_0) of the 1 v 1 game."""
    return hand_built(obs, 1)


def hand_built_team2(obs: np.ndarray) -> int:
    """The hand-written player as team 2 (team2_0) of the 1 v 1 game."""
    return hand_built(obs, 2)
