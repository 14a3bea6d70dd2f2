"""The actor step of an update: every group's actor loss against its twin-0 critic, and each
actor's clipped optimiser step.

Three paths: without an ensemble and with the critics stacked, every group's critic values in
one pass and one backward of the summed losses; otherwise one loss per group and sub-policy (a
sub-policy on its rows of the batch), each stepped on its own, or with "joint" (the others'
actions carry gradient into their actors) summed and backpropagated once before any steps.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch
from torch import nn

from marl_zenoh.algorithms.base import Batch
from marl_zenoh.algorithms.maddpg.ensembles import rows_of
from marl_zenoh.algorithms.maddpg.losses import actor_inputs, actor_loss, actor_objective
from marl_zenoh.algorithms.maddpg.settings import MADDPGConfig
from marl_zenoh.algorithms.training import optimizer_step
from marl_zenoh.networks import Actor, Critic, CriticStack


def actor_step(
    batch: Batch,
    acts: Sequence[torch.Tensor],
    *,
    cfg: MADDPGConfig,
    groups: Sequence[Sequence[int]],
    seen: Mapping[int, Sequence[int]],
    actors: Sequence[Mapping[int, Actor]],
    opts: Sequence[Sequence[torch.optim.Optimizer]],
    critics: Sequence[Critic],
    stack: CriticStack | None,
    temperature: float | None,
    generator: torch.Generator | None,
    label: Callable[[int, int], str],
) -> tuple[dict[str, float], list[tuple[int, int]]]:
    """Every group's actor loss (with an ensemble every sub-policy's, on its rows) and step;
    the metrics, and the (sub-policy, group) pairs whose actors stepped.

    actors[k][i], opts[k][g]: sub-policy k's actor of member i and optimiser of group g;
    critics[g]: group g's twin-0 critic, `stack` the critics stacked (or None); `acts` the
    others' actions; label(k, g) a metric's prefix. With "joint" the others' actions carry
    gradient into their actors, so the losses are summed and backpropagated once before any
    actor steps: each actor learns from every critic it moves, not only its own group's.
    """
    t, gen = temperature, generator
    metrics: dict[str, float] = {}
    losses = []
    stepped: list[tuple[int, int]] = []
    if stack is not None and len(actors) == 1:  # twin 0's critics in one pass
        inputs = [actor_inputs(m, batch, actors[0][m[0]], seen, t, gen, acts)
                  for m in groups]  # fmt: skip
        q = stack(torch.stack([x for _, x in inputs]), detach=True)
        for g, (logits, _) in enumerate(inputs):
            loss, m = actor_objective(q[g], logits, cfg.logit_reg, None)
            losses.append(loss)
            metrics.update({f"{label(0, g)}/{key}": v for key, v in m.items()})
        # Each loss reaches its own actor only (the others' actions carry no gradient
        # unless "joint"), so one backward of the sum gives each its own gradient.
        return _summed_step(losses, metrics, stepped, actors, opts, groups, cfg.grad_clip, label)
    for k, sub in enumerate(actors):
        for g, members in enumerate(groups):
            actor, critic = sub[members[0]], critics[g]
            part, others, weights = batch, acts, None
            if len(actors) > 1:
                share = rows_of(k, members, batch, acts)
                if share is None:
                    continue
                part, others, weights = share
            loss, m = actor_loss(members, part, actor, critic, seen, t, cfg.logit_reg,
                                 gen, others, weights)  # fmt: skip
            losses.append(loss)
            stepped.append((k, g))
            if cfg.others_actions != "joint":
                m["actor_grad"] = optimizer_step(opts[k][g], loss, actor.parameters(),
                                                 cfg.grad_clip)  # fmt: skip
            metrics.update({f"{label(k, g)}/{key}": v for key, v in m.items()})
    if cfg.others_actions == "joint":
        return _summed_step(losses, metrics, stepped, actors, opts, groups, cfg.grad_clip, label)
    return metrics, stepped


def _summed_step(
    losses: list[torch.Tensor],
    metrics: dict[str, float],
    stepped: list[tuple[int, int]],
    actors: Sequence[Mapping[int, Actor]],
    opts: Sequence[Sequence[torch.optim.Optimizer]],
    groups: Sequence[Sequence[int]],
    grad_clip: float,
    label: Callable[[int, int], str],
) -> tuple[dict[str, float], list[tuple[int, int]]]:
    """One backward of the summed actor losses, then each actor its own clipping and step
    (actor_step's arguments); every actor a loss reached joins `stepped`."""
    for sub_opts in opts:
        for opt in sub_opts:
            opt.zero_grad(set_to_none=True)
    torch.stack(losses).sum().backward()
    clip = grad_clip if grad_clip > 0 else float("inf")
    for k, (sub, sub_opts) in enumerate(zip(actors, opts, strict=True)):
        for g, members in enumerate(groups):
            params = list(sub[members[0]].parameters())
            if all(p.grad is None for p in params):  # a sub-policy no loss reached
                continue
            metrics[f"{label(k, g)}/actor_grad"] = float(nn.utils.clip_grad_norm_(params, clip))
            sub_opts[g].step()
            if (k, g) not in stepped:
                stepped.append((k, g))
    return metrics, stepped
