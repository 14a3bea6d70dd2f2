"""Every kind's two halves by name: the policy a worker acts with, the learner that trains it."""

from __future__ import annotations

import torch

from marl_zenoh.algorithms.base import TeamLearner, TeamPolicy
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec


def _classes(kind: str) -> tuple[type[TeamPolicy], type[TeamLearner]]:
    if kind in ("maddpg", "ddpg", "matd3"):
        from marl_zenoh.algorithms.maddpg import MADDPG, DeterministicActors

        return DeterministicActors, MADDPG
    if kind == "dqn":
        from marl_zenoh.algorithms.dqn import DQN, GreedyQ

        return GreedyQ, DQN
    if kind == "sac":
        from marl_zenoh.algorithms.sac import SAC, StochasticActors

        return StochasticActors, SAC
    from marl_zenoh.algorithms.fixed import FixedLearner, policy_class

    return policy_class(kind), FixedLearner


def policy_for(spec: EnvSpec, team: Team, seed: int) -> TeamPolicy:
    return _classes(team.kind)[0](spec, team, seed)


def learner_for(spec: EnvSpec, team: Team, seed: int, device: torch.device) -> TeamLearner:
    return _classes(team.kind)[1](spec, team, seed, device)
