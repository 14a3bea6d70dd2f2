"""Every kind's two halves by name: the policy a worker acts with, the learner that trains it."""

from __future__ import annotations

import torch

from common.algorithms.base import TeamLearner, TeamPolicy
from common.roster import Team
from common.specs import EnvSpec


def _classes(kind: str) -> tuple[type[TeamPolicy], type[TeamLearner]]:
    if kind in ("maddpg", "ddpg", "matd3"):
        from common.algorithms.maddpg import MADDPG, DeterministicActors

        return DeterministicActors, MADDPG
    if kind == "dqn":
        from common.algorithms.dqn import DQN, GreedyQ

        return GreedyQ, DQN
    if kind == "sac":
        from common.algorithms.sac import SAC, StochasticActors

        return StochasticActors, SAC
    from common.algorithms.fixed import FixedLearner, policy_class

    return policy_class(kind), FixedLearner


def policy_for(spec: EnvSpec, team: Team, seed: int) -> TeamPolicy:
    return _classes(team.kind)[0](spec, team, seed)


def learner_for(spec: EnvSpec, team: Team, seed: int, device: torch.device) -> TeamLearner:
    return _classes(team.kind)[1](spec, team, seed, device)
