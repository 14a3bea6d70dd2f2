"""What one step of K envs in lockstep yields, whatever simulates them (rollout.VectorEnv,
vmas_env.VmasEnvs): the step's transitions, and the episodes that ended with it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from marl_zenoh.replay import Field, Transitions, blank, build
from marl_zenoh.specs import AgentSpec, EnvSpec


@dataclass
class Episode:
    env: int  # index of the env in its VectorEnv
    ret: float  # summed over agents
    length: int
    measures: dict[str, float] = field(default_factory=dict)  # task measures at the end
    agent_returns: tuple[float, ...] = ()  # per agent, spec order


def transitions_of_step(
    spec: EnvSpec,
    obs: list[np.ndarray],
    actions: list[np.ndarray],
    rew: np.ndarray,
    next_obs: list[np.ndarray],
    term: np.ndarray,
    trunc: np.ndarray,
) -> Transitions:
    """One step of K envs as transitions: per agent [K, ...] observations and stored actions,
    rewards and terminations [K, n_agents], truncations [K]; the acting version, span and the
    kinds' extras left blank for Rollout to fill."""
    index = {a.name: i for i, a in enumerate(spec.agents)}
    stepped: dict[str, Any] = {
        "obs": tuple(obs),
        "act": tuple(actions),
        "rew": tuple(rew[:, i] for i in range(spec.n_agents)),
        "next_obs": tuple(next_obs),
        "term": tuple(term[:, i] for i in range(spec.n_agents)),
        "trunc": trunc,
        "env": np.arange(len(trunc), dtype=np.uint16),
    }

    def column(f: Field, agent: AgentSpec | None) -> Any:
        if f.name not in stepped:
            return blank(f, len(trunc), agent)
        value = stepped[f.name]
        return value[index[agent.name]] if agent is not None else value

    return build(spec, column)
