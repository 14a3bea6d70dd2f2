"""Actor and critic MLPs, and the soft (Gumbel-softmax) action head."""

from __future__ import annotations

import torch
from torch import nn

from common.specs import EnvSpec


def mlp(inputs: int, outputs: int, hidden: int) -> nn.Sequential:
    """Two hidden ReLU layers, as in the MADDPG reference code."""
    return nn.Sequential(
        nn.Linear(inputs, hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
        nn.Linear(hidden, outputs),
    )


class Actor(nn.Module):
    """mu_i(o_i): observation -> action logits."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.net = mlp(obs_dim, act_dim, hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class Critic(nn.Module):
    """Q_i(x, a): concatenated observations and actions -> scalar value."""

    def __init__(self, input_dim: int, hidden: int):
        super().__init__()
        self.net = mlp(input_dim, 1, hidden)

    def forward(self, obs: list[torch.Tensor], acts: list[torch.Tensor]) -> torch.Tensor:
        return self.net(torch.cat([*obs, *acts], dim=-1)).squeeze(-1)


def critic_inputs(spec: EnvSpec, agent: int, centralized: bool) -> list[int]:
    """Which agents' observations and actions critic `agent` sees."""
    return list(range(spec.n_agents)) if centralized else [agent]


def make_actors(spec: EnvSpec, hidden: int) -> nn.ModuleList:
    return nn.ModuleList(Actor(a.obs_dim, a.act_dim, hidden) for a in spec.agents)


def make_critics(spec: EnvSpec, hidden: int, centralized: bool) -> nn.ModuleList:
    critics = []
    for i in range(spec.n_agents):
        seen = critic_inputs(spec, i, centralized)
        dim = sum(spec.agents[k].obs_dim + spec.agents[k].act_dim for k in seen)
        critics.append(Critic(dim, hidden))
    return nn.ModuleList(critics)


def gumbel_softmax(
    logits: torch.Tensor, temperature: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """A soft, reparameterised sample: softmax((logits + Gumbel noise) / T).

    Soft, not straight-through, as in the MADDPG reference code; the result lies in the
    simplex and is a valid MPE Box(0, 1) action.
    """
    u = torch.rand(logits.shape, generator=generator, device=logits.device, dtype=logits.dtype)
    gumbel = -torch.log(-torch.log(u.clamp(1e-10, 1.0 - 1e-7)))
    return torch.softmax((logits + gumbel) / temperature, dim=-1)


def soft_action(
    logits: torch.Tensor, temperature: float | None, generator: torch.Generator | None = None
) -> torch.Tensor:
    """A Gumbel-softmax sample, or with temperature None the deterministic softmax(logits)."""
    if temperature is None:
        return torch.softmax(logits, dim=-1)
    return gumbel_softmax(logits, temperature, generator)
