"""The learning half of the maddpg, ddpg and matd3 kinds: one team's networks, targets and
optimisers, and its update (Algorithm 1 of Lowe et al., 2017)."""

from __future__ import annotations

import copy
import functools
import typing
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from marl_zenoh.algorithms.base import (
    Batch,
    CurrentActions,
    Params,
    TeamLearner,
    adam,
    arrays_of,
    settings,
)
from marl_zenoh.algorithms.maddpg.actor_updates import actor_step
from marl_zenoh.algorithms.maddpg.critics import critic_step
from marl_zenoh.algorithms.maddpg.ensembles import by_sub_policy, pick_rows, rows_of
from marl_zenoh.algorithms.maddpg.inference import (
    InferredPolicy,
    as_inferred,
    inferred_next,
    update_inferred,
)
from marl_zenoh.algorithms.maddpg.losses import group_actions
from marl_zenoh.algorithms.maddpg.settings import MADDPGConfig
from marl_zenoh.algorithms.training import (
    critic_groups,
    lr_scale,
    scaled_lrs,
    soft_update,
    td_error,
)
from marl_zenoh.networks import (
    Actor,
    Critic,
    CriticStack,
    Normalised,
    RunningMoments,
    agent_groups,
    as_actors,
    critic_inputs,
    make_actors,
    make_critics,
    soft_action,
)
from marl_zenoh.replay import Transitions
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec


class MADDPG(TeamLearner):
    """Networks, targets and optimisers of one team's agents; `update` is one step of Algorithm 1
    for them.

    Ensembles (algo.ensemble = K): subs[k] holds sub-policy k's actors (subs[0] is `actors`),
    each with its target and optimisers. One joint batch serves every sub-policy: sub-policy k's
    actor loss is the mean over the rows where its agent acted with k (a shared group's:
    weighted to those of its members' rows), and a sub-policy without rows in the batch neither
    steps nor moves its target. That is the paper's replay per sub-policy, D_i^(k) = the
    transitions with index k, without a sampler per sub-policy: the replay, the batch and its
    indices stay shared by every agent and team (a batch sampled for index k of one agent would
    not be one for another's), at the cost of each sub-policy seeing about batch_size / K rows
    per update. Each agent keeps one centralised critic, shared by its sub-policies and trained
    on every row; its target's a' (every agent's, from TeamLearner.next_actions) is that of the
    sub-policy that acted in the row, so Q_i values the ensemble as it plays.

    Inferred policies (algo.infer_policies): infer_of[(i, j)] is member i's mu_hat of agent j
    (every j != i that i's critic sees), with a target copy soft-updated at tau. They step first
    in an update, on the batch's (o_j, a_j): loss -mean log mu_hat(a_j|o_j) - infer_entropy *
    mean entropy (Adam at actor_lr and its schedule, each network's gradient clipped at
    grad_clip). Then member i's critic target takes mu_hat'_ij(o'_j) for a'_j. Metrics per
    pair: log_lik and entropy on the batch; where the learner knows j's policy at o' (a maddpg
    kind's target actor, random, scripted, frozen: Batch.next_policy) "kl", the true
    KL(pi_j || mu_hat'_ij) for a categorical agent, or "action_mse", the mean squared distance
    between mu_hat'_ij's mean and a deterministic Box policy's action.

    Prioritized replay (Batch.weights set): every critic's loss weighs each row by its
    importance weight, and td_error is the mean of |Q - y| over the team's critics (each
    member's, MATD3's twins too). The actor losses stay unweighted: the weights correct the TD
    updates' bias, which is what Schaul et al. (2016) weigh, and an actor is fitted to its
    critic on whichever states are drawn.
    """

    reports_td_error = True

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device | str = "cpu"):
        super().__init__(spec, team, seed, torch.device(device))
        cfg = self.cfg = settings(team, MADDPGConfig)
        torch.manual_seed(seed)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed + 1)
        centralized = cfg.name in ("maddpg", "matd3")
        # Agents of one group share an actor and a critic (algo.share_params); else one each.
        self.groups = agent_groups(spec, cfg.share_params, self.members)
        group_of = {i: g for g in self.groups for i in g}
        self.pos = {i: p for p, i in enumerate(self.members)}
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
        # algo.batch_critics: every critic of every twin as one stack, critic n = twin * G + g
        # (made before the optimisers, which then step the stack's views).
        self.stack: CriticStack | None = None
        self.target_stack: CriticStack | None = None
        online, target = (
            [self._critic(c, g[0]) for c in critic_groups(nets) for g in self.groups]
            for nets in (self.critics, self.target_critics)
        )
        if cfg.batch_critics and len(online) > 1 and CriticStack.fits(online, self.groups):
            self.stack, self.target_stack = CriticStack(online), CriticStack(target)
        # Sub-policies 1..K-1 are made after every network of one policy, so a run with
        # ensemble = 1 draws its initial weights exactly as one without the option.
        self.ensemble = cfg.ensemble
        self.subs = [self.actors] + [
            make_actors(spec, cfg.hidden, cfg.box_head, self.groups, straight, **arch).to(
                self.device
            )
            for _ in range(1, self.ensemble)
        ]
        self.target_subs = [self.target_actors] + [
            copy.deepcopy(sub).requires_grad_(False) for sub in self.subs[1:]
        ]
        # By agent index: typed once, not on every update.
        self.sub_of = [dict(zip(self.members, as_actors(sub), strict=True)) for sub in self.subs]
        self.target_sub_of = [
            dict(zip(self.members, as_actors(sub), strict=True)) for sub in self.target_subs
        ]
        self.actor_of, self.target_actor_of = self.sub_of[0], self.target_sub_of[0]
        # One optimiser per group's network, so a shared network steps once per update.
        self.sub_opts = [
            [adam(actors[g[0]].parameters(), lr=cfg.actor_lr) for g in self.groups]
            for actors in self.sub_of
        ]
        self.actor_opts = self.sub_opts[0]
        self.critic_opts = [
            [adam(self._critic(c, g[0]).parameters(), lr=cfg.critic_lr)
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
        # What workers load, per member: its actor, or with an ensemble all K of them.
        self.acting = self.actors
        if self.ensemble > 1:
            self.acting = nn.ModuleList(
                nn.ModuleList(sub[p] for sub in self.subs) for p in range(len(self.members))
            )
        self.stepped: list[tuple[int, int]] = []  # (sub-policy, group) whose actors stepped
        # Inferred policies: member i's approximation of every other agent j its critic sees.
        pairs = [(i, j) for i in self.members for j in self.seen[i] if j != i]
        self.pairs = pairs if cfg.infer_policies else []
        self.inferred = nn.ModuleList(
            InferredPolicy(spec.agents[j], cfg.hidden, hard=straight, **arch) for _, j in self.pairs
        ).to(self.device)
        self.target_inferred = copy.deepcopy(self.inferred).requires_grad_(False)
        self.infer_of = dict(zip(self.pairs, as_inferred(self.inferred), strict=True))
        self.target_infer_of = dict(zip(self.pairs, as_inferred(self.target_inferred), strict=True))
        self.infer_opt = adam(self.inferred.parameters(), lr=cfg.actor_lr) if self.pairs else None

    def _critic(self, critics: nn.ModuleList, agent: int) -> Critic:
        return typing.cast(Critic, critics[self.pos[agent]])

    def _leads(self, nets: nn.ModuleList) -> list[list[Critic]]:
        """[twin][g]: each group's critic (its lead member's) of every twin of `nets`."""
        return [[self._critic(c, g[0]) for g in self.groups] for c in critic_groups(nets)]

    # Sub-policy k's share of the batch for a group (ensembles.rows_of).
    _rows_of = staticmethod(rows_of)

    def prepare(self, sample: Transitions) -> None:
        cfg = self.cfg
        self.scale = lr_scale(cfg, self.updates)
        actor_opts = [o for opts in self.sub_opts for o in opts]
        if self.infer_opt is not None:
            actor_opts.append(self.infer_opt)
        critic_opts = [(o, cfg.critic_lr) for group in self.critic_opts for o in group]
        scaled_lrs([(o, cfg.actor_lr) for o in actor_opts] + critic_opts, self.scale)
        if cfg.obs_norm:
            self._normalise(sample.obs)

    def _actions(
        self,
        subs_of: Sequence[Mapping[int, Actor]],
        obs: tuple[torch.Tensor, ...],
        index: tuple[torch.Tensor, ...],
        grad: bool = False,
    ) -> list[torch.Tensor]:
        """Every member's action (others' entries placeholders) from the sub-policy that acted
        in each row (subs_of: per sub-policy, each member's actor)."""
        t, gen = self.loss_temperature, self.generator
        if self.ensemble == 1:
            return group_actions(subs_of[0], self.groups, obs, t, gen, grad)
        per_k = [group_actions(actors, self.groups, obs, t, gen, grad) for actors in subs_of]
        return by_sub_policy(per_k, index, self.members)

    def next_actions(self, batch: Batch) -> list[torch.Tensor]:
        out = self._actions(self.target_sub_of, batch.next_obs, batch.policy_index)
        for i in self.members:  # for the others' inferred-policy metrics, if anyone asks
            ask = functools.partial(self._next_policy, i, batch.next_obs[i], batch.policy_index[i])
            batch.next_policy[i] = ask  # not the batch itself: no reference cycle
        return [out[i] for i in self.members]

    def _next_policy(self, agent: int, obs: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """Agent's target policy at o': a categorical one's probabilities, a Box one's
        deterministic action, of the sub-policy that acted in each row."""
        discrete = self.spec.agents[agent].discrete
        per_k = []
        with torch.no_grad():
            for actors in self.target_sub_of:
                actor = actors[agent]
                logits = actor(obs)
                if discrete:
                    per_k.append(soft_action(logits, None, None, actor.segments))
                else:
                    per_k.append(actor.action(logits, None))
        return pick_rows(per_k, index)

    def current_actions(self, batch: Batch) -> list[torch.Tensor]:
        out = self._actions(self.sub_of, batch.obs, batch.policy_index)
        return [out[i] for i in self.members]

    def update(
        self, batch: Batch, next_actions: Sequence[torch.Tensor], current: CurrentActions
    ) -> dict[str, float]:
        cfg = self.cfg
        update_actors = self.updates % self.policy_delay == 0
        metrics: dict[str, float] = {}
        inferred: dict[tuple[int, int], torch.Tensor] | None = None
        if self.pairs:  # the approximations step first, then give a' (section 4.2)
            assert self.infer_opt is not None
            metrics.update(update_inferred(batch, self.infer_of, self.infer_opt, cfg, self.spec))
            t, gen = self.loss_temperature, self.generator
            inferred, m = inferred_next(batch, self.target_infer_of, t, gen, self.spec)
            metrics.update(m)
        acts: Sequence[torch.Tensor] = batch.act  # the others' actions: the batch's (the paper)
        if update_actors and cfg.others_actions != "replay":
            mine = self._actions(
                self.sub_of, batch.obs, batch.policy_index, cfg.others_actions == "joint"
            )
            outside = current() if len(self.members) < self.spec.n_agents else batch.act
            acts = [mine[i] if i in self.pos else outside[i] for i in range(self.spec.n_agents)]
        errors: list[torch.Tensor] | None = [] if batch.weights is not None else None
        metrics.update(
            critic_step(
                batch, next_actions, inferred, cfg=cfg, groups=self.groups, seen=self.seen,
                labels=self.labels, critics=self._leads(self.critics),
                targets=self._leads(self.target_critics), opts=self.critic_opts,
                stack=self.stack, target_stack=self.target_stack, errors=errors,
            )
        )  # fmt: skip
        self.td_error = td_error(errors) if errors else None
        if update_actors:
            m, self.stepped = actor_step(
                batch, acts, cfg=cfg, groups=self.groups, seen=self.seen, actors=self.sub_of,
                opts=self.sub_opts, critics=self._leads(self.critics)[0], stack=self.stack,
                temperature=self.loss_temperature, generator=self.generator, label=self._label,
            )  # fmt: skip
            metrics.update(m)
        soft_update(self.target_critics, self.critics, cfg.tau)
        if self.pairs:
            soft_update(self.target_inferred, self.inferred, cfg.tau)
        if update_actors and self.ensemble == 1:
            soft_update(self.target_actors, self.actors, cfg.tau)
        elif update_actors:  # only the sub-policies that trained
            for k, g in self.stepped:
                lead = self.groups[g][0]
                soft_update(self.target_sub_of[k][lead], self.sub_of[k][lead], cfg.tau)
        self.updates += 1
        metrics["lr_scale"] = self.scale
        return metrics

    def _label(self, k: int, g: int) -> str:
        return self.labels[g] if self.ensemble == 1 else f"{self.labels[g]}/sub{k}"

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
            for actors in (*self.sub_of, *self.target_sub_of):
                actors[lead].set_stats(mean, std)
            seen = self.seen[lead]
            acts = [np.zeros(self.spec.agents[k].act_dim) for k in seen]
            mean = tensor([per_agent[k].mean for k in seen] + acts)
            std = tensor([per_agent[k].std for k in seen] + [a + 1 for a in acts])
            for critics in (*critic_groups(self.critics), *critic_groups(self.target_critics)):
                typing.cast(Normalised, self._critic(critics, lead)).set_stats(mean, std)
        for nets in (self.infer_of, self.target_infer_of):
            for (_, j), net in nets.items():
                net.set_stats(tensor([per_agent[j].mean]), tensor([per_agent[j].std]))

    def policy_arrays(self) -> Params:
        """Actor parameters as float32 arrays, per member (every sub-policy's, keyed k.name,
        with an ensemble): what workers load."""
        return arrays_of(list(self.acting))

    def state_dict(self) -> dict[str, Any]:
        state = {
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
        if self.ensemble > 1:  # sub-policies 1..K-1 (0 is "actors", as without an ensemble)
            state["ensemble"] = {
                "actors": [sub.state_dict() for sub in self.subs[1:]],
                "target_actors": [sub.state_dict() for sub in self.target_subs[1:]],
                "actor_opts": [[o.state_dict() for o in opts] for opts in self.sub_opts[1:]],
            }
        if self.infer_opt is not None:
            state["inferred"] = {
                "pairs": [list(pair) for pair in self.pairs],
                "nets": self.inferred.state_dict(),
                "targets": self.target_inferred.state_dict(),
                "opt": self.infer_opt.state_dict(),
            }
        return state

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
        if self.ensemble > 1:
            more = state["ensemble"]  # checkpoint.check_fits has refused another K
            for sub, saved in zip(self.subs[1:], more["actors"], strict=True):
                sub.load_state_dict(saved)
            for sub, saved in zip(self.target_subs[1:], more["target_actors"], strict=True):
                sub.load_state_dict(saved)
            for opts, saved_opts in zip(self.sub_opts[1:], more["actor_opts"], strict=True):
                for o, s in zip(opts, saved_opts, strict=True):
                    o.load_state_dict(s)
        # Approximations of the same pairs resume; turned on anew they start fresh.
        inferred = state.get("inferred") or {"pairs": []}
        if self.infer_opt is not None and [tuple(p) for p in inferred["pairs"]] == self.pairs:
            self.inferred.load_state_dict(inferred["nets"])
            self.target_inferred.load_state_dict(inferred["targets"])
            self.infer_opt.load_state_dict(inferred["opt"])
