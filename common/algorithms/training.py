"""Training helpers the learning kinds share: a group's tensors on one batch axis, a critic's
inputs and squared-error loss (weighted, and its TD errors kept, under prioritized replay), the
soft target update, the learning-rate schedule and one clipped optimiser step (each kind's
module imports the ones it uses).

Owned by no kind: a kind's module imports these, and this module imports no kind's.
"""

from __future__ import annotations

import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import torch
from torch import nn

from marl_zenoh.algorithms.base import Batch
from marl_zenoh.config import AlgoConfig


def stacked(per_agent: Sequence[torch.Tensor], members: Sequence[int]) -> torch.Tensor:
    """The members' tensors on one batch axis: a group's networks run once for all of them."""
    return torch.cat([per_agent[i] for i in members])


def critic_view(
    members: Sequence[int],
    seen: Mapping[int, Sequence[int]],
    pick: Callable[[int, int], torch.Tensor],
) -> list[torch.Tensor]:
    """A critic's inputs for every member, stacked: position j holds pick(member, agent seen at
    j by that member)."""
    return [torch.cat([pick(i, seen[i][j]) for i in members]) for j in range(len(seen[members[0]]))]


def critic_loss(
    members: Sequence[int],
    batch: Batch,
    critic: nn.Module,
    y: torch.Tensor,
    seen: Mapping[int, Sequence[int]],
    errors: list[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """(Q_i(x, a) - y_i)^2 on the actions that were taken, averaged over the members (each
    row weighed by batch.weights, where set). `errors`: |Q_i - y_i| per member and joint
    transition ([members, B], row_errors) is appended to it."""
    x = critic_view(members, seen, lambda _i, k: batch.obs[k])
    q = critic(x, critic_view(members, seen, lambda _i, k: batch.act[k]))
    loss = weighted_mean((q - y) ** 2, batch.weights)
    if errors is not None:
        errors.append(row_errors(q - y, len(batch.obs[0])))
    return loss, {"critic_loss": loss.item(), "q": q.mean().item(), "target": y.mean().item()}


def weighted_mean(terms: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """The mean of a loss's terms, [members * B] or [members * B, C] (members stacked on the
    batch axis), each weighed by its joint transition's importance weight (Batch.weights,
    [B]); None: the plain mean."""
    if weights is None:
        return terms.mean()
    w = weights.to(terms.dtype).repeat(terms.shape[0] // weights.shape[0])
    return (w.view(-1, *[1] * (terms.dim() - 1)) * terms).mean()


def row_errors(delta: torch.Tensor, rows: int) -> torch.Tensor:
    """|delta| of the members stacked on the batch axis ([members * rows]) as [members, rows]:
    each member's TD error per joint transition, detached, in float32."""
    return delta.detach().abs().float().reshape(-1, rows)


def td_error(parts: Sequence[torch.Tensor]) -> torch.Tensor:
    """A team's |TD error| per joint transition [B] from its critics' ([k, B] each, k critics
    or members): their mean. The mean, not the max, so that one critic whose values are still
    far off (a member whose reward is on another scale, a twin) does not set every row's
    priority, and a row is replayed by how much it surprises the team's critics on average."""
    return torch.cat(list(parts)).mean(dim=0)


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """theta' <- tau * theta + (1 - tau) * theta'."""
    with torch.no_grad():
        targets: list[torch.Tensor] = list(target.parameters())
        onlines: list[torch.Tensor] = list(online.parameters())
        if len(targets) != len(onlines):
            raise ValueError("soft update of networks of different shapes")
        torch._foreach_lerp_(targets, onlines, tau)


def lr_scale(cfg: AlgoConfig, updates: int) -> float:
    """Linear decay from 1 to lr_final_fraction over lr_decay_updates, a function of the step."""
    if cfg.lr_decay_updates <= 0:
        return 1.0
    progress = min(updates / cfg.lr_decay_updates, 1.0)
    return 1.0 + (cfg.lr_final_fraction - 1.0) * progress


def scaled_lrs(pairs: Iterable[tuple[torch.optim.Optimizer, float]], scale: float) -> None:
    """Each optimiser's learning rate set to its base rate times `scale` (lr_scale's schedule)."""
    for opt, lr in pairs:
        for group in opt.param_groups:
            group["lr"] = lr * scale


def critic_groups(critics: nn.ModuleList) -> list[nn.ModuleList]:
    """The per-agent critic lists held in a ModuleList (one per twin)."""
    return [typing.cast(nn.ModuleList, group) for group in critics]


def optimizer_step(
    opt: torch.optim.Optimizer, loss: torch.Tensor, params: Any, clip: float
) -> float:
    """One step of `opt` on `loss`, its gradient clipped to norm `clip` (0: unclipped); the norm
    before clipping."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = nn.utils.clip_grad_norm_(params, clip if clip > 0 else float("inf"))
    opt.step()
    return float(norm)
