"""MADDPG's equations, one function each: the critic target y_i and its backup, the actor loss
and its parts, and the critic inputs and actions they are computed on."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch
from torch import nn

from marl_zenoh.algorithms.base import Batch
from marl_zenoh.algorithms.training import critic_view, stacked
from marl_zenoh.networks import Actor


def critic_input(
    members: Sequence[int],
    seen: Mapping[int, Sequence[int]],
    obs: Callable[[int, int], torch.Tensor],
    act: Callable[[int, int], torch.Tensor],
) -> torch.Tensor:
    """What Critic.forward concatenates, for every member stacked: the observations critic_view
    picks, then the actions."""
    return torch.cat([*critic_view(members, seen, obs), *critic_view(members, seen, act)], dim=-1)


def group_actions(
    actors: Mapping[int, Actor] | Sequence[Actor],
    groups: Sequence[Sequence[int]],
    obs: tuple[torch.Tensor, ...],
    temperature: float | None,
    generator: torch.Generator | None,
    grad: bool = False,
) -> list[torch.Tensor]:
    """mu_k(o_k) for every agent k of the groups, one pass per group; actors[k] is k's. Without
    gradient unless `grad`. Entries of agents in no group are placeholders."""
    out: list[torch.Tensor] = [obs[0]] * len(obs)
    with torch.set_grad_enabled(grad):
        for members in groups:
            actor = actors[members[0]]
            actions = actor.action(actor(stacked(obs, members)), temperature, generator)
            for i, a in zip(members, actions.split(len(obs[0])), strict=True):
                out[i] = a
    return out


def critic_target(
    members: Sequence[int],
    batch: Batch,
    target_critics: Sequence[nn.Module],
    next_actions: list[torch.Tensor],
    seen: Mapping[int, Sequence[int]],
    gamma: float,
    inferred: Mapping[tuple[int, int], torch.Tensor] | None = None,
) -> torch.Tensor:
    """y_i = r_i + gamma^m (1 - terminated_i) Q'_i(x', a') for each member i, stacked.

    a' are the target actors' actions on the next observations; `inferred[(i, k)]`, where
    given, replaces agent k's in member i's target (its approximation of k's policy). A
    transition spanning m steps (n-step returns) carries the discounted sum of its m rewards in
    r_i. With two target critics (MATD3) Q' is the smaller of the two: clipped double Q against
    overestimation (Fujimoto et al., 2018). Truncation is not termination: a time-limit cut
    still bootstraps.
    """

    with torch.no_grad():
        x = critic_view(members, seen, lambda _i, k: batch.next_obs[k])
        a = critic_view(members, seen, next_picker(next_actions, inferred))
        q_next = torch.stack([tc(x, a) for tc in target_critics]).min(dim=0).values
        return backup(members, batch, q_next, gamma)


def next_picker(
    next_actions: Sequence[torch.Tensor],
    inferred: Mapping[tuple[int, int], torch.Tensor] | None,
) -> Callable[[int, int], torch.Tensor]:
    """Agent k's a' in member i's target: its policy's, or i's inferred one of k where given."""

    def pick(i: int, k: int) -> torch.Tensor:
        return inferred.get((i, k), next_actions[k]) if inferred else next_actions[k]

    return pick


def backup(
    members: Sequence[int], batch: Batch, q_next: torch.Tensor, gamma: float
) -> torch.Tensor:
    """r_i + gamma^m (1 - terminated_i) q_next for the members stacked (critic_target)."""
    rew, term = stacked(batch.rew, members), stacked(batch.term, members)
    discount = (gamma**batch.steps).repeat(len(members))
    return rew + discount * (1.0 - term) * q_next


def actor_loss(
    members: Sequence[int],
    batch: Batch,
    actor: Actor,
    critic: nn.Module,
    seen: Mapping[int, Sequence[int]],
    temperature: float | None,
    logit_reg: float,
    generator: torch.Generator | None,
    others: Sequence[torch.Tensor] | None = None,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """-Q_i(x, a_1..mu_i(o_i)..a_N) + logit_reg * mean(logits^2), averaged over the members.

    a_i is re-sampled from the current actor; the others' actions are `others` (default: the
    batch's, as in the paper). The critic's parameters enter detached so this loss sends no
    gradient into the critic. The logit penalty (reference code: 1e-3) keeps logits from
    running off to saturate the head. `weights` (0/1 per stacked row): the mean over the rows
    weighted 1 only (a sub-policy's rows of a shared group).
    """
    logits, x = actor_inputs(members, batch, actor, seen, temperature, generator, others)
    frozen = {name: p.detach() for name, p in critic.named_parameters()}
    q = torch.func.functional_call(critic, frozen, ([x], []))  # x is already concatenated
    return actor_objective(q, logits, logit_reg, weights)


def actor_inputs(
    members: Sequence[int],
    batch: Batch,
    actor: Actor,
    seen: Mapping[int, Sequence[int]],
    temperature: float | None,
    generator: torch.Generator | None,
    others: Sequence[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The actor's logits on the members' observations, and the critic input with each
    member's own action re-sampled from them (actor_loss)."""
    logits = actor(stacked(batch.obs, members))
    actions = actor.action(logits, temperature, generator).split(len(batch.obs[0]))
    own = dict(zip(members, actions, strict=True))
    acts = others if others is not None else batch.act
    x = critic_input(members, seen, lambda _i, k: batch.obs[k],
                     lambda i, k: own[i] if k == i else acts[k])  # fmt: skip
    return logits, x


def actor_objective(
    q: torch.Tensor, logits: torch.Tensor, logit_reg: float, weights: torch.Tensor | None
) -> tuple[torch.Tensor, dict[str, float]]:
    """actor_loss from the critic's values q of the re-sampled actions."""
    if weights is None:
        reg = torch.mean(logits**2)
        loss = -q.mean() + logit_reg * reg
    else:
        total = weights.sum()
        reg = (weights * (logits**2).mean(dim=-1)).sum() / total
        loss = -(weights * q).sum() / total + logit_reg * reg
    return loss, {"actor_loss": loss.item(), "logits_sq": reg.item()}
