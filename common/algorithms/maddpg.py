"""MADDPG (Lowe et al., 2017, Algorithm 1) and independent DDPG as its local-critic variant.

Decentralised actors mu_i(o_i); one critic per agent, Q_i(x, a_1..a_N) seeing every agent's
observation and action (maddpg) or only its own (ddpg). Actions are soft Gumbel-softmax
samples over the actor's logits, as in the paper's code, which MPE accepts as action vectors.
"""

from __future__ import annotations

import copy
import typing
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from common.config import AlgoConfig
from common.networks import Actor, as_actors, critic_inputs, make_actors, make_critics
from common.replay import Transitions
from common.specs import EnvSpec


class Batch(NamedTuple):
    """A sampled joint batch as tensors; the agent axis is the tuple index."""

    obs: tuple[torch.Tensor, ...]
    act: tuple[torch.Tensor, ...]
    rew: tuple[torch.Tensor, ...]
    next_obs: tuple[torch.Tensor, ...]
    term: tuple[torch.Tensor, ...]  # float 0/1


def to_batch(t: Transitions, device: torch.device) -> Batch:
    def tt(arrays: tuple[np.ndarray, ...]) -> tuple[torch.Tensor, ...]:
        return tuple(torch.as_tensor(a, device=device) for a in arrays)

    return Batch(
        obs=tt(t.obs),
        act=tt(t.act),
        rew=tt(t.rew),
        next_obs=tt(t.next_obs),
        term=tuple(torch.as_tensor(a, device=device, dtype=torch.float32) for a in t.term),
    )


def target_actions(
    target_actors: nn.ModuleList,
    next_obs: tuple[torch.Tensor, ...],
    temperature: float | None,
    generator: torch.Generator | None,
) -> list[torch.Tensor]:
    """a'_k = mu'_k(o'_k): the *target* actors on the *next* observations."""
    with torch.no_grad():
        return [
            actor.action(actor(o), temperature, generator)
            for actor, o in zip(as_actors(target_actors), next_obs, strict=True)
        ]


def critic_target(
    i: int,
    batch: Batch,
    target_critics: Sequence[nn.Module],
    next_actions: list[torch.Tensor],
    seen: list[int],
    gamma: float,
) -> torch.Tensor:
    """y = r_i + gamma (1 - terminated_i) Q'_i(x', a').

    With two target critics (MATD3) Q' is the smaller of the two: clipped double Q against
    overestimation (Fujimoto et al., 2018). Truncation is not termination: a time-limit cut
    still bootstraps.
    """
    with torch.no_grad():
        x, a = [batch.next_obs[k] for k in seen], [next_actions[k] for k in seen]
        q_next = torch.stack([tc(x, a) for tc in target_critics]).min(dim=0).values
        return batch.rew[i] + gamma * (1.0 - batch.term[i]) * q_next


def critic_loss(
    i: int, batch: Batch, critic: nn.Module, y: torch.Tensor, seen: list[int]
) -> tuple[torch.Tensor, dict[str, float]]:
    """(Q_i(x, a) - y)^2 on the actions that were taken."""
    q = critic([batch.obs[k] for k in seen], [batch.act[k] for k in seen])
    loss = torch.mean((q - y) ** 2)
    return loss, {"critic_loss": loss.item(), "q": q.mean().item(), "target": y.mean().item()}


def actor_loss(
    i: int,
    batch: Batch,
    actor: Actor,
    critic: nn.Module,
    seen: list[int],
    temperature: float | None,
    logit_reg: float,
    generator: torch.Generator | None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """-Q_i(x, a_1..mu_i(o_i)..a_N) + logit_reg * mean(logits^2).

    a_i is re-sampled from the current actor; the others' actions come from the batch. The
    critic's parameters enter detached so this loss sends no gradient into the critic. The
    logit penalty (reference code: 1e-3) keeps logits from running off to saturate the softmax.
    """
    logits = actor(batch.obs[i])
    action = actor.action(logits, temperature, generator)
    acts = [action if k == i else batch.act[k] for k in seen]
    frozen = {name: p.detach() for name, p in critic.named_parameters()}
    q = torch.func.functional_call(critic, frozen, ([batch.obs[k] for k in seen], acts))
    reg = torch.mean(logits**2)
    loss = -q.mean() + logit_reg * reg
    return loss, {"actor_loss": loss.item(), "logits_sq": reg.item()}


def soft_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """theta' <- tau * theta + (1 - tau) * theta'."""
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters(), strict=True):
            t.lerp_(o, tau)


def lr_scale(cfg: AlgoConfig, updates: int) -> float:
    """Linear decay from 1 to lr_final_fraction over lr_decay_updates, a function of the step."""
    if cfg.lr_decay_updates <= 0:
        return 1.0
    progress = min(updates / cfg.lr_decay_updates, 1.0)
    return 1.0 + (cfg.lr_final_fraction - 1.0) * progress


def _groups(critics: nn.ModuleList) -> list[nn.ModuleList]:
    """The per-agent critic lists held in a ModuleList (one per twin)."""
    return [typing.cast(nn.ModuleList, group) for group in critics]


def _step(opt: torch.optim.Optimizer, loss: torch.Tensor, params: Any, clip: float) -> float:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = nn.utils.clip_grad_norm_(params, clip if clip > 0 else float("inf"))
    opt.step()
    return float(norm)


class MADDPG:
    """Networks, targets and optimisers of every agent; `update` is one step of Algorithm 1."""

    def __init__(self, spec: EnvSpec, cfg: AlgoConfig, seed: int, device: str = "cpu"):
        self.spec = spec
        self.cfg = cfg
        self.device = torch.device(device)
        torch.manual_seed(seed)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed + 1)
        centralized = cfg.name in ("maddpg", "matd3")
        self.seen = [critic_inputs(spec, i, centralized) for i in range(spec.n_agents)]
        self.actors = make_actors(spec, cfg.hidden, cfg.box_head).to(self.device)
        self.actor_list = as_actors(self.actors)  # typed once, not on every update
        # critics[j][i]: agent i's j-th critic; MATD3 keeps two per agent, the others one.
        n_critics = 2 if cfg.name == "matd3" else 1
        self.critics = nn.ModuleList(
            make_critics(spec, cfg.hidden, centralized).to(self.device) for _ in range(n_critics)
        )
        self.target_actors = copy.deepcopy(self.actors).requires_grad_(False)
        self.target_critics = copy.deepcopy(self.critics).requires_grad_(False)
        self.actor_opts = [torch.optim.Adam(a.parameters(), lr=cfg.actor_lr) for a in self.actors]
        self.critic_opts = [
            [torch.optim.Adam(c.parameters(), lr=cfg.critic_lr) for c in group]
            for group in _groups(self.critics)
        ]
        # TD3 updates the actors (and their targets) less often than the critics.
        self.policy_delay = 2 if cfg.name == "matd3" else 1
        self.updates = 0
        # The paper's code samples a' and a_i with Gumbel noise; without it the losses use the
        # same deterministic actions that evaluation acts with.
        self.loss_temperature = cfg.temperature if cfg.gumbel_in_loss else None

    def update(self, sample: Transitions) -> dict[str, float]:
        cfg = self.cfg
        scale = lr_scale(cfg, self.updates)
        for opt, lr in [(o, cfg.actor_lr) for o in self.actor_opts] + [
            (o, cfg.critic_lr) for group in self.critic_opts for o in group
        ]:
            for param_group in opt.param_groups:
                param_group["lr"] = lr * scale
        batch = to_batch(sample, self.device)
        next_actions = target_actions(
            self.target_actors, batch.next_obs, self.loss_temperature, self.generator
        )
        update_actors = self.updates % self.policy_delay == 0
        metrics: dict[str, float] = {}
        for i in range(self.spec.n_agents):
            name = self.spec.agents[i].name
            targets = [group[i] for group in _groups(self.target_critics)]
            y = critic_target(i, batch, targets, next_actions, self.seen[i], cfg.gamma)
            pairs = zip(_groups(self.critics), self.critic_opts, strict=True)
            for j, (group, opts) in enumerate(pairs):
                loss, m = critic_loss(i, batch, group[i], y, self.seen[i])
                m["critic_grad"] = _step(opts[i], loss, group[i].parameters(), cfg.grad_clip)
                suffix = f"{j + 1}" if j else ""
                metrics.update({f"{name}/{k}{suffix}": v for k, v in m.items()})
            if update_actors:
                loss, m = actor_loss(
                    i, batch, self.actor_list[i], _groups(self.critics)[0][i], self.seen[i],
                    self.loss_temperature, cfg.logit_reg, self.generator,
                )  # fmt: skip
                m["actor_grad"] = _step(
                    self.actor_opts[i], loss, self.actors[i].parameters(), cfg.grad_clip
                )
                metrics.update({f"{name}/{k}": v for k, v in m.items()})
        soft_update(self.target_critics, self.critics, cfg.tau)
        if update_actors:
            soft_update(self.target_actors, self.actors, cfg.tau)
        self.updates += 1
        metrics["lr_scale"] = scale
        return metrics

    def actor_arrays(self) -> list[dict[str, np.ndarray]]:
        """Actor parameters as float32 arrays, in spec order: what workers need."""
        return [
            {k: v.detach().cpu().numpy().astype(np.float32) for k, v in a.state_dict().items()}
            for a in self.actors
        ]

    def state_dict(self) -> dict[str, Any]:
        return {
            "actors": self.actors.state_dict(),
            "critics": self.critics.state_dict(),
            "target_actors": self.target_actors.state_dict(),
            "target_critics": self.target_critics.state_dict(),
            "actor_opts": [o.state_dict() for o in self.actor_opts],
            "critic_opts": [[o.state_dict() for o in group] for group in self.critic_opts],
            "generator": self.generator.get_state(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actors.load_state_dict(state["actors"])
        self.critics.load_state_dict(state["critics"])
        self.target_actors.load_state_dict(state["target_actors"])
        self.target_critics.load_state_dict(state["target_critics"])
        for o, s in zip(self.actor_opts, state["actor_opts"], strict=True):
            o.load_state_dict(s)
        for group, states in zip(self.critic_opts, state["critic_opts"], strict=True):
            for o, s in zip(group, states, strict=True):
                o.load_state_dict(s)
        self.generator.set_state(state["generator"])
        self.updates = int(state["updates"])
