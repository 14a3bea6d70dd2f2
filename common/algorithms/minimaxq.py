"""Minimax-Q (Littman, 1994): the kind minimaxq, for one side of a two-sided zero-sum game.

Each member keeps Q(s, a, o) over its own action a and the other side's joint action o (its
players' Discrete actions in mixed radix, the first most significant). Its policy at a state
is the maximin mixed strategy of the matrix Q(s, ., .), V(s) that matrix's value:

    pi(s) = argmax_pi min_o sum_a pi(a) Q(s, a, o),   V(s) = max_pi min_o sum_a pi(a) Q(s, a, o)

solved per state as a linear program (simplex_maximin, a small dense simplex), or directly
where the matrix has a saddle point in pure strategies (then every action whose worst case is
the value is optimal, and pi shares itself among them; an unvisited state's equal values give
the uniform policy). Each transition moves
Q(s, a, o) <- (1 - alpha) Q(s, a, o) + alpha (r + gamma^m V(s')), without the bootstrap at a
termination; a state whose Q changed is solved again when its V or pi is next wanted, so a
state is solved at most once per change. It acts by sampling pi.

Which game is zero-sum, and between whom, the env's factory says (marl_zenoh.envs: a
`zero_sum` attribute naming the two sides, as the shipped soccer, matching pennies and
rock-paper-scissors do); every member must be on one side, and the other side is whom it plays
against. Any other env is refused in one line.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from marl_zenoh.algorithms.tabular import (
    TableLearner,
    TablePolicy,
    arrays_from,
    check_table,
    joint_index,
    state_count,
    tensors,
)
from marl_zenoh.config import ConfigError
from marl_zenoh.envs import zero_sum_sides
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec

TOL = 1e-9
PIVOTS = 1000  # Bland's rule ends long before: a 5 x 5 game takes a handful


def maximin(payoff: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """The row player's maximin mixed strategy of the zero-sum matrix game `payoff` [A, O]
    (the row player's gains), the game's value, and whether a linear program was solved (False:
    a pure saddle point)."""
    payoff = np.asarray(payoff, np.float64)
    worst = payoff.min(axis=1)
    lower, upper = float(worst.max()), float(payoff.max(axis=0).min())
    if upper - lower <= TOL * max(1.0, abs(lower)):  # a saddle point in pure strategies
        best = worst >= lower - TOL * max(1.0, abs(lower))
        return best / best.sum(), lower, False
    pi = simplex_maximin(payoff)
    value = float((pi @ payoff).min()) if np.isfinite(pi).all() else -np.inf
    if not value >= lower - 1e-7 * max(1.0, abs(lower)):  # worse than the best pure action
        pi = linprog_maximin(payoff)  # the tableau lost its way in rounding: HiGHS's answer
        value = float((pi @ payoff).min())
    return pi, value, True


def linprog_maximin(payoff: np.ndarray) -> np.ndarray:
    """The maximin strategy by scipy's linear programming (HiGHS): max v subject to
    sum_a pi(a) payoff[a, o] >= v for every o, pi a distribution. The reference the simplex
    is tested against, and its fallback."""
    from scipy.optimize import linprog

    rows, cols = payoff.shape
    cost = np.zeros(rows + 1)
    cost[-1] = -1.0  # maximise v
    a_ub = np.hstack([-payoff.T, np.ones((cols, 1))])
    a_eq = np.append(np.ones(rows), 0.0)[None]
    bounds = [(0.0, None)] * rows + [(None, None)]
    out = linprog(cost, A_ub=a_ub, b_ub=np.zeros(cols), A_eq=a_eq, b_eq=[1.0], bounds=bounds,
                  method="highs")  # fmt: skip
    pi = np.clip(out.x[:rows], 0.0, None)
    return pi / pi.sum()


def simplex_maximin(payoff: np.ndarray) -> np.ndarray:
    """The row player's maximin strategy of `payoff` [A, O] by the simplex method on a dense
    tableau, Bland's rule against cycling (a state's 5 x 5 game in a fraction of a linear
    solver's set-up time). With M = payoff shifted to entries >= 1, the column player's
    program max 1.y s.t. M y <= 1, y >= 0 starts feasible at y = 0; at its optimum the slacks'
    reduced costs are the row player's x with M^T x >= 1, and pi = x / sum(x)."""
    rows, cols = payoff.shape
    t = np.zeros((rows + 1, cols + rows + 1))
    t[:rows, :cols] = payoff + (1.0 - payoff.min())
    t[:rows, cols : cols + rows] = np.eye(rows)
    t[:rows, -1] = 1.0
    t[-1, :cols] = -1.0
    basis = list(range(cols, cols + rows))
    for _ in range(PIVOTS):
        entering = np.flatnonzero(t[-1, :-1] < -TOL)
        if not entering.size:
            break
        j = int(entering[0])
        column = t[:rows, j]
        ok = np.flatnonzero(column > TOL)  # never empty: M > 0 bounds the program
        ratios = t[ok, -1] / column[ok]
        lowest = ratios.min()
        tied = ok[ratios <= lowest + TOL * max(1.0, abs(lowest))]
        if not tied.size:  # NaN in the tableau: maximin falls back to linprog
            return np.full(rows, np.nan)
        i = int(min(tied, key=lambda k: basis[k]))
        t[i] /= t[i, j]
        factor = t[:, j].copy()
        factor[i] = 0.0
        t -= np.outer(factor, t[i])
        basis[i] = j
    x = np.clip(t[-1, cols : cols + rows], 0.0, None)
    return x / x.sum() if x.sum() > 0 else np.full(rows, np.nan)


def opponents_of(spec: EnvSpec, team: Team) -> tuple[int, ...]:
    """The agents on the other side of the game from the team's members; a one-line
    ConfigError where the env declares no zero-sum sides or the members are not on one."""
    where = f"team {team.name}: kind minimaxq"
    sides = zero_sum_sides(spec.env, spec.names)
    if sides is None:
        raise ConfigError(
            f"{where} is for two-sided zero-sum games, and env {spec.env} declares none (an env "
            "factory declares one with marl_zenoh.envs.declare_zero_sum); use qlearning or phc"
        )
    names = [spec.agents[i].name for i in team.members]
    for own, other in (sides, sides[::-1]):
        if set(team.members) <= set(own):
            if not other:
                raise ConfigError(f"{where}: the other side of {spec.env} has no players")
            return tuple(sorted(other))
    raise ConfigError(
        f"{where}: members {', '.join(names)} are not all on one side of {spec.env} (sides: "
        + " / ".join(", ".join(spec.agents[i].name for i in s) for s in sides)
        + "); put each side in its own team"
    )


def joint_actions(spec: EnvSpec, agents: Sequence[int]) -> int:
    """The number of joint Discrete actions of these agents."""
    n = 1
    for i in agents:
        n *= spec.agents[i].act_dim
    return n


def check_supported(spec: EnvSpec, team: Team) -> None:
    """A one-line ConfigError for what minimaxq cannot do: a game its env does not declare
    zero-sum, members not on one side, opponents acting otherwise than in Discrete spaces, and
    what no table kind can do (tabular.check_table)."""
    check_table(spec, team)
    others = opponents_of(spec, team)
    for i in others:
        agent = spec.agents[i]
        if not agent.discrete or agent.nvec:
            raise ConfigError(
                f"team {team.name}: kind minimaxq plays against Discrete actions, "
                f"{agent.name} acts in {agent.space_name}"
            )
    check_table(spec, team, joint_actions(spec, others))


class MaximinPolicy(TablePolicy):
    """A minimaxq team acting: a draw from the maximin strategy, explored
    (tabular.TablePolicy)."""

    check_supported = staticmethod(check_supported)


class MinimaxQ(TableLearner):
    """Q(s, a, o), the maximin policy and value per state, for each member."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device):
        super().__init__(spec, team, seed, device)
        check_supported(spec, team)
        self.others = opponents_of(spec, team)
        o = joint_actions(spec, self.others)
        init = self.cfg.q_init
        self.q = [np.full((state_count(a), a.act_dim, o), init) for a in self.agents]
        self.pi = [np.full((state_count(a), a.act_dim), 1.0 / a.act_dim) for a in self.agents]
        self.v = [np.full(state_count(a), init) for a in self.agents]
        self.dirty: list[set[int]] = [set() for _ in self.agents]  # Q changed since solved
        self.solves = 0  # linear programs solved
        self.saddles = 0  # states solved as pure saddle points

    def opponents(self, act: Sequence[np.ndarray]) -> np.ndarray:
        return joint_index([act[i] for i in self.others])

    def _solve(self, m: int, s: int) -> None:
        pi, v, lp = maximin(self.q[m][s])
        self.pi[m][s], self.v[m][s] = pi, v
        self.solves += lp
        self.saddles += not lp
        self.dirty[m].discard(s)

    def _settle(self, m: int) -> None:
        for s in list(self.dirty[m]):
            self._solve(m, s)

    def learn_row(
        self, m: int, s: int, a: int, o: int, r: float, s2: int, cont: float, alpha: float
    ) -> float:
        target = r
        if cont:
            if s2 in self.dirty[m]:
                self._solve(m, s2)
            target += cont * float(self.v[m][s2])
        q = self.q[m]
        td = target - float(q[s, a, o])
        q[s, a, o] += alpha * td
        self.dirty[m].add(s)
        return td

    def policy_table(self, m: int) -> np.ndarray:
        self._settle(m)
        return self.pi[m]

    def value_table(self, m: int) -> np.ndarray:
        """Each action's worst case over the opponents' joint actions."""
        return self.q[m].min(axis=-1)

    def values(self, m: int) -> np.ndarray:
        """V(s) of member m, every state solved."""
        self._settle(m)
        return self.v[m]

    def kind_metrics(self) -> dict[str, float]:
        return {"lp_solves": float(self.solves), "saddle_points": float(self.saddles)}

    def kind_state(self) -> dict[str, Any]:
        for m in range(len(self.agents)):
            self._settle(m)
        return {
            "q": tensors(self.q),
            "pi": tensors(self.pi),
            "v": tensors(self.v),
            "solves": [self.solves, self.saddles],
        }

    def load_kind_state(self, state: dict[str, Any]) -> None:
        self.q = arrays_from("q", state["q"], self.q)
        self.pi = arrays_from("pi", state["pi"], self.pi)
        self.v = arrays_from("v", state["v"], self.v)
        self.solves, self.saddles = (int(x) for x in state["solves"])
        self.dirty = [set() for _ in self.agents]
