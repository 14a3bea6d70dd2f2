"""MADDPG (Lowe et al., 2017, Algorithm 1), with independent DDPG as its local-critic variant
and MATD3 as its twin-critic one: the kinds maddpg, ddpg and matd3 of a roster team.

Decentralised actors mu_i(o_i); one critic per agent, Q_i(x, a_1..a_N) seeing every agent's
observation and action (maddpg) or only its own (ddpg). Actions are soft, reparameterised
samples over the actor's logits (Gumbel-softmax, or relaxed Bernoulli for the sigmoid head),
which MPE accepts as action vectors. Options beyond the paper, each off by default: a team
sharing one actor and one critic (each network runs once on the members' stacked batch), the
others' current or joint actions in the actor loss, and n-step targets.

A centralised critic sees every agent of the env, its own team's and the others'; the others'
a' in its target come from their own teams' policies (TeamLearner.next_actions), and their
actions in the actor loss from the batch, or with "current"/"joint" from their policies now
(the joint gradient flows only into this team's actors: another team's critic does not train
them).
"""

from __future__ import annotations

import copy
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from marl_zenoh import exploration
from marl_zenoh.algorithms.base import (
    Batch,
    CurrentActions,
    Params,
    TeamLearner,
    TeamPolicy,
    arrays_of,
    stored,
)
from marl_zenoh.config import AlgoConfig, ConfigError
from marl_zenoh.networks import (
    Actor,
    Normalised,
    RunningMoments,
    agent_groups,
    as_actors,
    critic_inputs,
    make_actors,
    make_critics,
)
from marl_zenoh.replay import Transitions
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec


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
) -> torch.Tensor:
    """y_i = r_i + gamma^m (1 - terminated_i) Q'_i(x', a') for each member i, stacked.

    a' are the target actors' actions on the next observations. A transition spanning m
    steps (n-step returns) carries the discounted sum of its m rewards in r_i. With two target
    critics (MATD3) Q' is the smaller of the two: clipped double Q against overestimation
    (Fujimoto et al., 2018). Truncation is not termination: a time-limit cut still bootstraps.
    """
    with torch.no_grad():
        x = critic_view(members, seen, lambda _i, k: batch.next_obs[k])
        a = critic_view(members, seen, lambda _i, k: next_actions[k])
        q_next = torch.stack([tc(x, a) for tc in target_critics]).min(dim=0).values
        rew, term = stacked(batch.rew, members), stacked(batch.term, members)
        discount = (gamma**batch.steps).repeat(len(members))
        return rew + discount * (1.0 - term) * q_next


def critic_loss(
    members: Sequence[int],
    batch: Batch,
    critic: nn.Module,
    y: torch.Tensor,
    seen: Mapping[int, Sequence[int]],
) -> tuple[torch.Tensor, dict[str, float]]:
    """(Q_i(x, a) - y_i)^2 on the actions that were taken, averaged over the members."""
    x = critic_view(members, seen, lambda _i, k: batch.obs[k])
    q = critic(x, critic_view(members, seen, lambda _i, k: batch.act[k]))
    loss = torch.mean((q - y) ** 2)
    return loss, {"critic_loss": loss.item(), "q": q.mean().item(), "target": y.mean().item()}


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
) -> tuple[torch.Tensor, dict[str, float]]:
    """-Q_i(x, a_1..mu_i(o_i)..a_N) + logit_reg * mean(logits^2), averaged over the members.

    a_i is re-sampled from the current actor; the others' actions are `others` (default: the
    batch's, as in the paper). The critic's parameters enter detached so this loss sends no
    gradient into the critic. The logit penalty (reference code: 1e-3) keeps logits from
    running off to saturate the head.
    """
    logits = actor(stacked(batch.obs, members))
    actions = actor.action(logits, temperature, generator).split(len(batch.obs[0]))
    own = dict(zip(members, actions, strict=True))
    acts = others if others is not None else batch.act
    frozen = {name: p.detach() for name, p in critic.named_parameters()}
    x = critic_view(members, seen, lambda _i, k: batch.obs[k])
    a = critic_view(members, seen, lambda i, k: own[i] if k == i else acts[k])
    q = torch.func.functional_call(critic, frozen, (x, a))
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


def critic_groups(critics: nn.ModuleList) -> list[nn.ModuleList]:
    """The per-agent critic lists held in a ModuleList (one per twin)."""
    return [typing.cast(nn.ModuleList, group) for group in critics]


def optimizer_step(
    opt: torch.optim.Optimizer, loss: torch.Tensor, params: Any, clip: float
) -> float:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = nn.utils.clip_grad_norm_(params, clip if clip > 0 else float("inf"))
    opt.step()
    return float(norm)


class MADDPG(TeamLearner):
    """Networks, targets and optimisers of one team's agents; `update` is one step of Algorithm 1
    for them."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device | str = "cpu"):
        super().__init__(spec, team, seed, torch.device(device))
        cfg = self.cfg = team.algo
        torch.manual_seed(seed)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed + 1)
        centralized = cfg.name in ("maddpg", "matd3")
        # Agents of one group share an actor and a critic (algo.share_params); else one each.
        self.groups = agent_groups(spec, cfg.share_params, self.members)
        group_of = {i: g for g in self.groups for i in g}
        self.seen = {i: critic_inputs(spec, i, centralized, group_of[i]) for i in self.members}
        arch = {"layer_norm": cfg.layer_norm, "obs_norm": cfg.obs_norm}
        # Listed per member, in member order; a group's members hold the same module.
        straight = cfg.discrete_relaxation == "straight_through"
        self.actors = make_actors(spec, cfg.hidden, cfg.box_head, self.groups, straight, **arch)
        self.actors.to(self.device)
        # critics[j][p]: member p's j-th critic; MATD3 keeps two per agent, the others one.
        n_critics = 2 if cfg.name == "matd3" else 1
        self.critics = nn.ModuleList(
            make_critics(spec, cfg.hidden, centralized, self.groups, **arch).to(self.device)
            for _ in range(n_critics)
        )
        # deepcopy keeps the sharing: a group's members share one target network too.
        self.target_actors = copy.deepcopy(self.actors).requires_grad_(False)
        self.target_critics = copy.deepcopy(self.critics).requires_grad_(False)
        # By agent index: typed once, not on every update.
        self.actor_of = dict(zip(self.members, as_actors(self.actors), strict=True))
        self.target_actor_of = dict(zip(self.members, as_actors(self.target_actors), strict=True))
        self.pos = {i: p for p, i in enumerate(self.members)}
        # One optimiser per group's network, so a shared network steps once per update.
        self.actor_opts = [
            torch.optim.Adam(self.actor_of[g[0]].parameters(), lr=cfg.actor_lr) for g in self.groups
        ]
        self.critic_opts = [
            [torch.optim.Adam(self._critic(c, g[0]).parameters(), lr=cfg.critic_lr)
             for g in self.groups]
            for c in critic_groups(self.critics)
        ]  # fmt: skip
        self.labels = ["+".join(spec.agents[i].name for i in g) for g in self.groups]
        # obs_norm: one running mean and std per group, pooled over its members, and one per
        # agent of another team that a critic sees.
        self.obs_stats = [
            RunningMoments(spec.agents[g[0]].obs_dim) for g in self.groups if cfg.obs_norm
        ]
        outside = sorted({k for seen in self.seen.values() for k in seen} - set(self.members))
        self.other_stats = {
            k: RunningMoments(spec.agents[k].obs_dim) for k in outside if cfg.obs_norm
        }
        # TD3 updates the actors (and their targets) less often than the critics.
        self.policy_delay = 2 if cfg.name == "matd3" else 1
        # The paper's code samples a' and a_i with Gumbel noise; without it the losses use the
        # same deterministic actions that evaluation acts with.
        self.loss_temperature = cfg.temperature if cfg.gumbel_in_loss else None

    def _critic(self, critics: nn.ModuleList, agent: int) -> nn.Module:
        return critics[self.pos[agent]]

    def prepare(self, sample: Transitions) -> None:
        cfg = self.cfg
        self.scale = lr_scale(cfg, self.updates)
        for opt, lr in [(o, cfg.actor_lr) for o in self.actor_opts] + [
            (o, cfg.critic_lr) for group in self.critic_opts for o in group
        ]:
            for param_group in opt.param_groups:
                param_group["lr"] = lr * self.scale
        if cfg.obs_norm:
            self._normalise(sample.obs)

    def next_actions(self, batch: Batch) -> list[torch.Tensor]:
        t, gen = self.loss_temperature, self.generator
        out = group_actions(self.target_actor_of, self.groups, batch.next_obs, t, gen)
        return [out[i] for i in self.members]

    def current_actions(self, batch: Batch) -> list[torch.Tensor]:
        t, gen = self.loss_temperature, self.generator
        out = group_actions(self.actor_of, self.groups, batch.obs, t, gen)
        return [out[i] for i in self.members]

    def update(
        self, batch: Batch, next_actions: Sequence[torch.Tensor], current: CurrentActions
    ) -> dict[str, float]:
        cfg = self.cfg
        t, gen = self.loss_temperature, self.generator
        update_actors = self.updates % self.policy_delay == 0
        acts: Sequence[torch.Tensor] = batch.act  # the others' actions: the batch's (the paper)
        if update_actors and cfg.others_actions != "replay":
            mine = group_actions(
                self.actor_of, self.groups, batch.obs, t, gen, cfg.others_actions == "joint"
            )
            outside = current() if len(self.members) < self.spec.n_agents else batch.act
            acts = [mine[i] if i in self.pos else outside[i] for i in range(self.spec.n_agents)]
        metrics: dict[str, float] = {}
        for g, members in enumerate(self.groups):
            lead = members[0]
            targets = [self._critic(c, lead) for c in critic_groups(self.target_critics)]
            y = critic_target(members, batch, targets, list(next_actions), self.seen, cfg.gamma)
            pairs = zip(critic_groups(self.critics), self.critic_opts, strict=True)
            for j, (critics, opts) in enumerate(pairs):
                critic = self._critic(critics, lead)
                loss, m = critic_loss(members, batch, critic, y, self.seen)
                m["critic_grad"] = optimizer_step(opts[g], loss, critic.parameters(), cfg.grad_clip)
                suffix = f"{j + 1}" if j else ""
                metrics.update({f"{self.labels[g]}/{k}{suffix}": v for k, v in m.items()})
        if update_actors:
            metrics.update(self._update_actors(batch, acts))
        soft_update(self.target_critics, self.critics, cfg.tau)
        if update_actors:
            soft_update(self.target_actors, self.actors, cfg.tau)
        self.updates += 1
        metrics["lr_scale"] = self.scale
        return metrics

    def _update_actors(self, batch: Batch, acts: Sequence[torch.Tensor]) -> dict[str, float]:
        """Every group's actor loss. With "joint" the others' actions carry gradient into their
        actors, so the losses are summed and backpropagated once before any actor steps: each
        actor learns from every critic it moves, not only its own group's."""
        cfg = self.cfg
        t, gen = self.loss_temperature, self.generator
        metrics: dict[str, float] = {}
        losses = []
        for g, members in enumerate(self.groups):
            lead = members[0]
            actor, critic = self.actor_of[lead], self._critic(critic_groups(self.critics)[0], lead)
            loss, m = actor_loss(
                members, batch, actor, critic, self.seen, t, cfg.logit_reg, gen, acts
            )
            losses.append(loss)
            if cfg.others_actions != "joint":
                m["actor_grad"] = optimizer_step(self.actor_opts[g], loss, actor.parameters(),
                                        cfg.grad_clip)  # fmt: skip
            metrics.update({f"{self.labels[g]}/{k}": v for k, v in m.items()})
        if cfg.others_actions == "joint":
            for opt in self.actor_opts:
                opt.zero_grad(set_to_none=True)
            torch.stack(losses).sum().backward()
            clip = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
            for g, members in enumerate(self.groups):
                params = self.actor_of[members[0]].parameters()
                metrics[f"{self.labels[g]}/actor_grad"] = float(
                    nn.utils.clip_grad_norm_(params, clip)
                )
                self.actor_opts[g].step()
        return metrics

    def _normalise(self, obs: tuple[np.ndarray, ...]) -> None:
        """Fold the sampled observations into the running statistics and set every network's
        input normalisation from them (critics: the observations they see; actions as is)."""
        for stats, members in zip(self.obs_stats, self.groups, strict=True):
            stats.update(np.concatenate([obs[i] for i in members]))
        for k, stats in self.other_stats.items():
            stats.update(obs[k])
        per_agent = {i: s for s, g in zip(self.obs_stats, self.groups, strict=True) for i in g}
        per_agent.update(self.other_stats)

        def tensor(parts: list[np.ndarray]) -> torch.Tensor:
            return torch.as_tensor(np.concatenate(parts), dtype=torch.float32)

        for members in self.groups:
            lead = members[0]
            mean, std = tensor([per_agent[lead].mean]), tensor([per_agent[lead].std])
            for actors in (self.actor_of, self.target_actor_of):
                actors[lead].set_stats(mean, std)
            seen = self.seen[lead]
            acts = [np.zeros(self.spec.agents[k].act_dim) for k in seen]
            mean = tensor([per_agent[k].mean for k in seen] + acts)
            std = tensor([per_agent[k].std for k in seen] + [a + 1 for a in acts])
            for critics in (*critic_groups(self.critics), *critic_groups(self.target_critics)):
                typing.cast(Normalised, self._critic(critics, lead)).set_stats(mean, std)

    def policy_arrays(self) -> Params:
        """Actor parameters as float32 arrays, per member: what workers load."""
        return arrays_of(list(self.actors))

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
            "obs_stats": [s.state() for s in self.obs_stats],
            "other_stats": {str(k): s.state() for k, s in self.other_stats.items()},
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
        for stats, saved in zip(self.obs_stats, state.get("obs_stats", []), strict=True):
            stats.load(saved)
        for k, saved in state.get("other_stats", {}).items():
            self.other_stats[int(k)].load(saved)


class DeterministicActors(TeamPolicy):
    """The decentralised actors mu_i(o_i) of a maddpg, ddpg or matd3 team, acting: the relaxed
    samples of the losses (the paper's exploration), or OU or Gaussian noise on the
    deterministic action, or without exploration the deterministic softmax or sigmoid."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        algo = self.cfg = team.algo
        self.temperature = algo.temperature
        self.process = algo.exploration or "relaxed"
        if self.process == "epsilon":
            raise ConfigError(f"team {team.name}: kind {team.kind} explores with relaxed, ou or "
                              "gaussian noise; epsilon-greedy is dqn's")  # fmt: skip
        arch = {"layer_norm": algo.layer_norm, "obs_norm": algo.obs_norm}
        groups = [[i] for i in team.members]  # acting needs no sharing: one actor per member
        straight = algo.discrete_relaxation == "straight_through"
        self.actors = make_actors(spec, algo.hidden, algo.box_head, groups, straight, **arch)
        self.actors.requires_grad_(False)
        self.networks = self.actors
        self.heads = as_actors(self.actors)  # the same modules, typed; weights load in place
        self.generator = torch.Generator()
        self.generator.manual_seed(seed)
        self.ou: list[exploration.OrnsteinUhlenbeck] = []

    def episodes_ended(self, envs: np.ndarray) -> None:
        for process in self.ou:
            process.reset(envs)

    def exploration(self) -> dict[str, float]:
        if self.process in ("ou", "gaussian"):
            return {"sigma": exploration.sigma(self.cfg, self.env_steps)}
        return {"temperature": self.temperature}

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        """Stored actions [K, act_dim_i]: soft samples at the temperature, or the deterministic
        softmax(logits) or sigmoid(logits) with noise added, or without exploration as is."""
        out = []
        relaxed = explore and self.process == "relaxed"
        with torch.no_grad():
            for p, (actor, o) in enumerate(zip(self.heads, obs, strict=True)):
                temperature = self.temperature if relaxed else None
                a = actor.action(actor(torch.from_numpy(o)), temperature, self.generator).numpy()
                if explore and not relaxed:
                    a = exploration.noisy(a, self._noise(p, a.shape))
                out.append(stored(self.agents[p], a))
        return out

    def _noise(self, member: int, shape: tuple[int, ...]) -> np.ndarray:
        scale = exploration.sigma(self.cfg, self.env_steps)
        if self.process == "gaussian":
            return (scale * self.rng.standard_normal(shape)).astype(np.float32)
        if len(self.ou) != len(self.heads) or self.ou[member].x.shape != shape:
            self.ou = [
                exploration.OrnsteinUhlenbeck(shape[0], a.act_dim, self.cfg.ou_theta,
                                              self.cfg.ou_mu, self.rng)
                for a in self.agents
            ]  # fmt: skip
        return self.ou[member].sample(scale)
