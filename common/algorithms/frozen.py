"""Kind "frozen": each member plays an actor from a checkpoint of this project, without noise:
by default the checkpoint's agent of the same name, or the one `source` names. A policy
ensemble's sub-policy is drawn per episode as in training (or fixed with fix_sub_policy)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from marl_zenoh import checkpoint
from marl_zenoh.algorithms import registry
from marl_zenoh.algorithms.base import SubPolicies, TeamPolicy
from marl_zenoh.algorithms.fixed import FixedPolicy
from marl_zenoh.config import ConfigError
from marl_zenoh.roster import Team
from marl_zenoh.specs import AgentSpec, EnvSpec


class FrozenPolicy(FixedPolicy):
    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        where = f"roster.{team.name}"
        self.players = [
            checkpoint_player(team.config.checkpoint, team.config.source or agent.name, agent,
                              where, seed + p)
            for p, agent in enumerate(self.agents)
        ]  # fmt: skip

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        return [player.act([o], explore=False)[0] for player, o in zip(self.players, obs,
                                                                        strict=True)]  # fmt: skip

    def episodes_ended(self, envs: np.ndarray) -> None:
        for player in self.players:
            player.episodes_ended(envs)

    def recorded(self) -> dict[str, list[np.ndarray]]:
        chosen = [player.recorded().get("policy_index") for player in self.players]
        if all(c is None for c in chosen):
            return {}
        rows = next(c[0] for c in chosen if c is not None).shape
        return {"policy_index": [c[0] if c is not None else np.zeros(rows, np.uint8)
                                 for c in chosen]}  # fmt: skip

    def choose(self, index: Sequence[np.ndarray]) -> None:
        for player, i in zip(self.players, index, strict=True):
            if isinstance(player, SubPolicies):
                player.choose([i])

    def fix_sub_policy(self, k: int | None) -> None:
        for player in self.players:
            if isinstance(player, SubPolicies):
                player.fix_sub_policy(k)

    def known(self, member: int, action: torch.Tensor) -> Callable[[], torch.Tensor] | None:
        return lambda: action  # deterministic: the action is the policy at o'


def checkpoint_player(
    saved: str, source: str, agent: AgentSpec, where: str, seed: int = 0
) -> TeamPolicy:
    """Agent `source`'s policy from a checkpoint (a policy of one member: act on [obs] without
    exploration) for `agent`, who must observe and act alike; a one-line ConfigError
    otherwise. `seed` draws an ensemble's sub-policies."""
    path = Path(saved)
    state = checkpoint.load(path)
    _, spec, teams = checkpoint.saved_run(path, state)
    if source not in spec.names:
        raise ConfigError(
            f"{where}: {path} has no agent {source!r} (it has {', '.join(spec.names)}): "
            "a checkpoint for another env? set source = 'AGENT'"
        )
    index = spec.names.index(source)
    theirs = spec.agents[index]
    if (theirs.obs_dim, theirs.space_name) != (agent.obs_dim, agent.space_name):
        raise ConfigError(
            f"{where}: {path}'s {source} observes {theirs.obs_dim} values and acts in "
            f"{theirs.space_name}; {agent.name} here observes {agent.obs_dim} and acts in "
            f"{agent.space_name}: a checkpoint for another env"
        )
    team = next(t for t in teams if index in t.members)
    if not team.trainable:
        raise ConfigError(f"{where}: {source} in {path} is of kind {team.kind}, not a trained one")
    solo = dataclasses.replace(team, members=(index,))
    policy: TeamPolicy = registry.get(solo.kind).classes()[0](spec, solo, seed)
    params = checkpoint.policy_arrays(state, team.name)[team.members.index(index)]
    checkpoint.check_shapes(path, team.name, [params], policy.shapes())
    policy.load([params])
    return policy
