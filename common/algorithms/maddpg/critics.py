"""The critic step of an update: every critic (each twin's, with MATD3) regressed on its target
y_i, one group at a time or, with the critics stacked (algo.batch_critics), all in one pass that
gives the same targets, losses and per-critic gradient clipping. Under prioritized replay each
row's loss term weighs its importance weight (Batch.weights) and every critic's |TD error| per
row is kept for its priority."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from marl_zenoh.algorithms.base import Batch
from marl_zenoh.algorithms.maddpg.losses import backup, critic_input, critic_target, next_picker
from marl_zenoh.algorithms.maddpg.settings import MADDPGConfig
from marl_zenoh.algorithms.training import critic_loss, optimizer_step, row_errors
from marl_zenoh.networks import Critic, CriticStack


def critic_step(
    batch: Batch,
    next_actions: Sequence[torch.Tensor],
    inferred: Mapping[tuple[int, int], torch.Tensor] | None,
    *,
    cfg: MADDPGConfig,
    groups: Sequence[Sequence[int]],
    seen: Mapping[int, Sequence[int]],
    labels: Sequence[str],
    critics: Sequence[Sequence[Critic]],
    targets: Sequence[Sequence[Critic]],
    opts: Sequence[Sequence[torch.optim.Optimizer]],
    stack: CriticStack | None,
    target_stack: CriticStack | None,
    errors: list[torch.Tensor] | None = None,
) -> dict[str, float]:
    """One step of every critic; its metrics per group (labels[g]), a twin's suffixed 2.

    critics[j][g], targets[j][g], opts[j][g]: twin j's critic of group g (its lead member's),
    that critic's target and optimiser. With `stack` (and `target_stack`) the critics run
    stacked, critic n = twin * G + g. `errors`: every critic's |Q - y| per member and joint
    transition is appended to it ([members, B] tensors).
    """
    if stack is not None:
        assert target_stack is not None
        return _stacked_critics(batch, next_actions, inferred, cfg, groups, seen, labels,
                                len(critics), opts, stack, target_stack, errors)  # fmt: skip
    metrics: dict[str, float] = {}
    for g, members in enumerate(groups):
        y = critic_target(members, batch, [twin[g] for twin in targets], list(next_actions),
                          seen, cfg.gamma, inferred)  # fmt: skip
        for j, (twin, twin_opts) in enumerate(zip(critics, opts, strict=True)):
            critic = twin[g]
            loss, m = critic_loss(members, batch, critic, y, seen, errors)
            m["critic_grad"] = optimizer_step(
                twin_opts[g], loss, critic.parameters(), cfg.grad_clip
            )
            suffix = f"{j + 1}" if j else ""
            metrics.update({f"{labels[g]}/{k}{suffix}": v for k, v in m.items()})
    return metrics


def _stacked_critics(
    batch: Batch,
    next_actions: Sequence[torch.Tensor],
    inferred: Mapping[tuple[int, int], torch.Tensor] | None,
    cfg: MADDPGConfig,
    groups: Sequence[Sequence[int]],
    seen: Mapping[int, Sequence[int]],
    labels: Sequence[str],
    twins: int,
    opts: Sequence[Sequence[torch.optim.Optimizer]],
    stack: CriticStack,
    target_stack: CriticStack,
    errors: list[torch.Tensor] | None,
) -> dict[str, float]:
    """The loop's critic step (critic_target, critic_loss, optimizer_step per critic) with
    every critic in one stacked pass: the same targets, losses and per-critic clipping."""
    pick_next = next_picker(next_actions, inferred)

    def per_twin(t: torch.Tensor) -> torch.Tensor:  # [G, ...] -> [twins * G, ...]
        return t if twins == 1 else t.repeat(twins, *[1] * (t.dim() - 1))

    with torch.no_grad():
        x_next = torch.stack([critic_input(m, seen, lambda _i, k: batch.next_obs[k],
                                           pick_next) for m in groups])  # fmt: skip
        q_next = target_stack(per_twin(x_next)).view(twins, len(groups), -1)
        q_next = q_next.min(dim=0).values  # MATD3: the smaller twin (critic_target)
        y = torch.stack(
            [backup(m, batch, q, cfg.gamma) for m, q in zip(groups, q_next, strict=True)]
        )
    x = torch.stack([critic_input(m, seen, lambda _i, k: batch.obs[k],
                                  lambda _i, k: batch.act[k]) for m in groups])  # fmt: skip
    q = stack(per_twin(x))
    squared = (q - per_twin(y)) ** 2
    if batch.weights is None:
        losses = squared.mean(dim=1)
    else:  # each stacked row its transition's weight, the members' rows in turn
        w = batch.weights.to(squared.dtype).repeat(squared.shape[1] // len(batch.weights))
        losses = (squared * w).mean(dim=1)
    if errors is not None:  # [critic, members * B] -> [critic * members, B]
        errors.append(row_errors(q - per_twin(y), len(batch.obs[0])))
    stack.zero_grad()
    losses.sum().backward()
    stack.grads_to_critics()
    clip = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
    stats = torch.stack([losses, q.mean(dim=1), per_twin(y.mean(dim=1))])
    metrics: dict[str, float] = {}
    for n, (loss, q_mean, target) in enumerate(zip(*stats.tolist(), strict=True)):
        j, g = divmod(n, len(groups))
        critic = stack.critics[n]
        norm = float(nn.utils.clip_grad_norm_(critic.parameters(), clip))
        opts[j][g].step()
        suffix = f"{j + 1}" if j else ""
        values = {"critic_loss": loss, "q": q_mean, "target": target, "critic_grad": norm}
        metrics.update({f"{labels[g]}/{k}{suffix}": v for k, v in values.items()})
    return metrics
