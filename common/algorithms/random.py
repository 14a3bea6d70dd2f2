"""Kind "random": uniform over each member's action space, explore or not."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from marl_zenoh.algorithms.base import uniform_actions
from marl_zenoh.algorithms.fixed import FixedPolicy


class RandomPolicy(FixedPolicy):
    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        return [uniform_actions(a, len(o), self.rng) for a, o in zip(self.agents, obs, strict=True)]

    def known(self, member: int, action: torch.Tensor) -> Callable[[], torch.Tensor] | None:
        agent = self.agents[member]
        if not agent.discrete:  # a uniform Box action has no probabilities to compare
            return None
        sizes = torch.tensor(agent.segments, device=action.device)
        uniform = torch.repeat_interleave(1.0 / sizes.to(action.dtype), sizes)
        return lambda: uniform.expand_as(action)
