"""Every kind's two halves, built by name: the policy a worker acts with, the learner that
trains it (the registry says which classes they are)."""

from __future__ import annotations

import torch

from marl_zenoh.algorithms import registry
from marl_zenoh.algorithms.base import TeamLearner, TeamPolicy
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec


def policy_for(spec: EnvSpec, team: Team, seed: int) -> TeamPolicy:
    policy: TeamPolicy = registry.get(team.kind).classes()[0](spec, team, seed)
    return policy


def learner_for(spec: EnvSpec, team: Team, seed: int, device: torch.device) -> TeamLearner:
    learner: TeamLearner = registry.get(team.kind).classes()[1](spec, team, seed, device)
    return learner
