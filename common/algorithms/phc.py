"""Policy hill-climbing and WoLF-PHC (Bowling & Veloso, 2002): the kind phc of a roster team.

Each member keeps Q(s, a), learned as by Q-learning, and a mixed policy pi(s, .) that every
transition moves a step toward Q's greedy action: each other action gives up
min(pi(s, a), delta / (|A| - 1)) of its probability to the greedy one. With `wolf = true` the
step depends on whether the member is winning ("win or learn fast"): it keeps an average
policy avg(s, .) (avg += (pi - avg) / C(s), C(s) the visits of s), is winning where
sum_a pi(s, a) Q(s, a) > sum_a avg(s, a) Q(s, a), and steps `delta_win` then, `delta_lose`
(larger) otherwise. Plain PHC always steps `delta_win`. With `delta_decay_steps` = c both
steps shrink as c / (c + t) over the transitions learned from. It acts by sampling pi.

In self-play on matching pennies and rock-paper-scissors, plain PHC's policies circle the
mixed equilibrium; WoLF-PHC's spiral into it, with Q's alpha kept constant (Q must follow the
other's changing policy) and the steps shrinking (benchmarks/wolf_phc.py measures both).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from marl_zenoh.algorithms.base import settings
from marl_zenoh.algorithms.tabular import (
    TableLearner,
    TablePolicy,
    TabularConfig,
    arrays_from,
    check_table,
    q_step,
    state_count,
    tensors,
)
from marl_zenoh.config import ConfigError, bounded
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec


@dataclass(frozen=True)
class PHCConfig(TabularConfig):
    """tabular.TabularConfig and the keys phc adds."""

    wolf: bool = False
    """WoLF-PHC: step delta_win where the policy beats the average policy, else delta_lose."""
    delta_win: float = bounded(0.005, gt=0, le=1)
    """The policy's step toward the greedy action (plain PHC's only step) ..."""
    delta_lose: float = bounded(0.02, gt=0, le=1)
    """... and, with wolf, the larger step where it is losing."""
    delta_decay_steps: int = bounded(0, ge=0)
    """Both steps shrink as c / (c + t) with this c, t the transitions learned from (Bowling &
    Veloso's schedule, 1 / (c + t) up to scale); 0: they stay constant. With constant steps
    the policies only circle within a step-sized band of the equilibrium."""


def check_supported(spec: EnvSpec, team: Team) -> None:
    """A one-line ConfigError for what phc cannot do: WoLF with a losing step not larger than
    the winning one, and what no table kind can do (tabular.check_table)."""
    check_table(spec, team)
    cfg = settings(team, PHCConfig)
    if cfg.wolf and not cfg.delta_lose > cfg.delta_win:
        raise ConfigError(
            f"team {team.name}: WoLF learns fast when losing: delta_lose "
            f"({cfg.delta_lose}) must exceed delta_win ({cfg.delta_win})"
        )


class HillClimbingPolicy(TablePolicy):
    """A phc team acting: a draw from the hill-climbed policy, explored
    (tabular.TablePolicy)."""

    check_supported = staticmethod(check_supported)


class PHC(TableLearner):
    """Q(s, a), the policy pi and (WoLF) the average policy per member."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device):
        super().__init__(spec, team, seed, device)
        check_supported(spec, team)
        self.phc = settings(team, PHCConfig)
        shapes = [(state_count(a), a.act_dim) for a in self.agents]
        self.q = [np.full(shape, self.cfg.q_init) for shape in shapes]
        self.pi = [np.full(shape, 1.0 / shape[1]) for shape in shapes]
        self.avg = [np.full(shape, 1.0 / shape[1]) for shape in shapes]
        self.visits = [np.zeros(shape[0]) for shape in shapes]
        self.won = 0  # WoLF: policy steps taken while winning ...
        self.climbs = 0  # ... of all steps

    def learn_row(
        self, m: int, s: int, a: int, o: int, r: float, s2: int, cont: float, alpha: float
    ) -> float:
        td = q_step(self.q[m], s, a, r, s2, cont, alpha)
        self.climb(m, s)
        return td

    def climb(self, m: int, s: int) -> None:
        """One step of pi(s) toward Q(s)'s greedy action (a tie broken at random)."""
        pi, q = self.pi[m][s], self.q[m][s]
        c = self.phc.delta_decay_steps
        scale = c / (c + self.seen) if c else 1.0
        delta = self.phc.delta_win
        if self.phc.wolf:
            self.visits[m][s] += 1.0
            avg = self.avg[m][s]
            avg += (pi - avg) / self.visits[m][s]
            winning = float(pi @ q) > float(avg @ q)
            self.won += winning
            delta = self.phc.delta_win if winning else self.phc.delta_lose
        delta *= scale
        self.climbs += 1
        best = np.flatnonzero(q == q.max())
        greedy = int(best[self.rng.integers(len(best))]) if len(best) > 1 else int(best[0])
        give = np.minimum(pi, delta / (len(pi) - 1))
        give[greedy] = 0.0
        pi -= give
        pi[greedy] += give.sum()

    def policy_table(self, m: int) -> np.ndarray:
        return self.pi[m]

    def value_table(self, m: int) -> np.ndarray:
        return self.q[m]

    def average_policy(self, m: int) -> np.ndarray:
        """WoLF's average policy of member m (uniform where never updated, or without wolf)."""
        return self.avg[m]

    def kind_metrics(self) -> dict[str, float]:
        return {"winning": self.won / self.climbs} if self.phc.wolf and self.climbs else {}

    def kind_state(self) -> dict[str, Any]:
        return {
            "q": tensors(self.q),
            "pi": tensors(self.pi),
            "avg": tensors(self.avg),
            "visits": tensors(self.visits),
            "climbs": [self.won, self.climbs],
        }

    def load_kind_state(self, state: dict[str, Any]) -> None:
        self.q = arrays_from("q", state["q"], self.q)
        self.pi = arrays_from("pi", state["pi"], self.pi)
        self.avg = arrays_from("avg", state["avg"], self.avg)
        self.visits = arrays_from("visits", state["visits"], self.visits)
        self.won, self.climbs = (int(x) for x in state["climbs"])
