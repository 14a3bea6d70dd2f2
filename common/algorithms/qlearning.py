"""Tabular Q-learning (Watkins, 1989): the kind qlearning of a roster team.

Each member keeps Q(s, a) over its own states and actions, treating every other agent as part
of the environment (independent learners), and moves it toward each transition's target:
Q(s, a) <- (1 - alpha) Q(s, a) + alpha (r + gamma^m max_a' Q(s', a')), without the bootstrap
at a termination (a transition of m env steps, n-step returns, discounts by gamma^m). It acts
greedily (ties shared at random) and explores epsilon-greedily or by UCB1 (tabular.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from marl_zenoh.algorithms.tabular import (
    TableLearner,
    TablePolicy,
    arrays_from,
    check_table,
    greedy_policy,
    q_step,
    state_count,
    tensors,
)
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec


def check_supported(spec: EnvSpec, team: Team) -> None:
    """A one-line ConfigError for what qlearning cannot do (tabular.check_table)."""
    check_table(spec, team)


class QTablePolicy(TablePolicy):
    """A qlearning team acting: the greedy action of Q, explored (tabular.TablePolicy)."""

    check_supported = staticmethod(check_supported)


class QLearning(TableLearner):
    """One Q table per member, updated one transition at a time."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device):
        super().__init__(spec, team, seed, device)
        check_supported(spec, team)
        self.q = [np.full((state_count(a), a.act_dim), self.cfg.q_init) for a in self.agents]

    def learn_row(
        self, m: int, s: int, a: int, o: int, r: float, s2: int, cont: float, alpha: float
    ) -> float:
        return q_step(self.q[m], s, a, r, s2, cont, alpha)

    def policy_table(self, m: int) -> np.ndarray:
        return greedy_policy(self.q[m])

    def value_table(self, m: int) -> np.ndarray:
        return self.q[m]

    def kind_state(self) -> dict[str, Any]:
        return {"q": tensors(self.q)}

    def load_kind_state(self, state: dict[str, Any]) -> None:
        self.q = arrays_from("q", state["q"], self.q)
