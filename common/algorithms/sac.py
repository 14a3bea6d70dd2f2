"""Soft actor-critic (Haarnoja et al., 2018, with the automatically tuned temperature of their
"Soft Actor-Critic Algorithms and Applications"), per member of a team: the kind sac.

Each member (or sharing group) has a stochastic actor pi_i(a_i|o_i), twin critics with target
copies (clipped double Q, Fujimoto et al., 2018) and a temperature alpha_i tuned toward a target
entropy. A critic sees every agent's observation and stored action in spec order
(critic_input = "all", centralised as in MADDPG) or only its own agent's ("own"). Box actions
come from a Gaussian squashed into the box, a = (tanh(x) + 1) / 2; Discrete actions from a
categorical whose soft value and actor loss are exact expectations over the member's own
actions (Christodoulou, 2019), the critic run once per own action on one stacked batch.

SAC is off-policy: it trains on the shared replay like the other kinds, and explores on
workers by sampling its own policy (algo.exploration stays empty).

Long because the kind is one module: its settings, its actors for both action forms, twin
critics with their targets, the temperature, and the losses that join them.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from marl_zenoh.algorithms.base import (
    Batch,
    CurrentActions,
    Params,
    TeamLearner,
    TeamPolicy,
    adam,
    arrays_of,
    settings,
)
from marl_zenoh.algorithms.training import (
    critic_groups,
    critic_loss,
    critic_view,
    lr_scale,
    optimizer_step,
    scaled_lrs,
    soft_update,
    stacked,
    td_error,
)
from marl_zenoh.config import AlgoConfig, ConfigError, bounded
from marl_zenoh.exploration import categorical_entropy_target
from marl_zenoh.networks import agent_groups, critic_inputs, make_critics, mlp, shared_modules
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec

# Bounds on the Gaussian's log-std: wide enough for near-uniform and near-deterministic
# policies, narrow enough that exp() and the log-density stay well conditioned.
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
LOG2 = math.log(2.0)


@dataclass(frozen=True)
class SACConfig(AlgoConfig):
    """config.AlgoConfig and the keys sac adds."""

    critic_input: str = bounded("all", choices=("all", "own"))
    """what its critics see: "all" agents' observations and actions (centralised, as
    MADDPG's) or only its "own"."""
    alpha_lr: float = bounded(3e-4, gt=0)
    """learning rate of the entropy temperature, tuned toward the target entropy ..."""
    init_alpha: float = bounded(0.1, gt=0)
    """... starting from this temperature ..."""
    target_entropy: float = bounded(0.0, ge=0)
    """... whose target is this times the default (-dim for Box, 0.6 log(n) per categorical
    component for Discrete); 0 means 1."""


def check_supported(spec: EnvSpec, team: Team) -> None:
    """The settings SAC cannot honour, refused in one line that names the team."""
    cfg, where = settings(team, SACConfig), f"team {team.name} (kind sac)"
    if cfg.exploration:
        raise ConfigError(f"{where}: sac explores by sampling its own policy; leave "
                          f"algo.exploration empty, not {cfg.exploration!r}")  # fmt: skip
    if cfg.obs_norm:
        raise ConfigError(f"{where}: sac has no observation normalisation; set algo.obs_norm = "
                          "false")  # fmt: skip
    if cfg.others_actions == "joint":
        raise ConfigError(f"{where}: sac takes the others' actions from the replay or from "
                          "their policies now; others_actions = 'joint' is maddpg's")  # fmt: skip
    for i in team.members:
        agent = spec.agents[i]
        if agent.nvec:
            raise ConfigError(f"{where}: agent {agent.name} acts in {agent.space_name}; sac "
                              "acts in Box and Discrete spaces")  # fmt: skip


class TanhGaussianOrCategoricalActor(nn.Module):
    """sac's pi_i(.|o_i): for a Box agent the mean and log-std of a Gaussian over the
    pre-squash x, both functions of the observation, concatenated (the action is
    (tanh(x) + 1) / 2); for a Discrete agent the logits of one categorical. Unlike
    ppo.StochasticActor (a sigmoid squash, a log-std that ignores the observation,
    MultiDiscrete too), it only computes the distribution's parameters: sample() and mode()
    below draw from them."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: int, discrete: bool, layer_norm: bool = False
    ):
        super().__init__()
        self.discrete = discrete
        self.act_dim = act_dim
        self.net = mlp(obs_dim, act_dim if discrete else 2 * act_dim, hidden, layer_norm)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


def make_stochastic_actors(
    spec: EnvSpec, hidden: int, groups: list[list[int]], layer_norm: bool = False
) -> nn.ModuleList:
    """One actor per group, listed once per member (a group's members hold the same module)."""

    def build(i: int) -> nn.Module:
        a = spec.agents[i]
        return TanhGaussianOrCategoricalActor(a.obs_dim, a.act_dim, hidden, a.discrete, layer_norm)

    return shared_modules(groups, build)


def as_stochastic(modules: nn.ModuleList) -> list[TanhGaussianOrCategoricalActor]:
    out = [m for m in modules if isinstance(m, TanhGaussianOrCategoricalActor)]
    assert len(out) == len(modules), "not a list of stochastic actors"
    return out


class Sample(NamedTuple):
    """Actions drawn from a policy, with what the losses need of their probabilities."""

    action: torch.Tensor
    """Stored form [R, act_dim]: in [0, 1] per component (Box), or one-hot (Discrete)."""
    log_prob: torch.Tensor
    """Box: log pi(action|o) [R]. Discrete: log pi(a|o) of every action a [R, n]."""


def box_params(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The actor's output split into the Gaussian's mean and its clamped log-std."""
    mean, log_std = out.chunk(2, dim=-1)
    return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


def squashed_log_prob(x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log pi(a|o) of a = (tanh(x) + 1) / 2, x ~ N(mean, std^2), summed over components.

    Change of variables: the Gaussian's log-density at x less log |da/dx|, with
    da/dx = (1 - tanh(x)^2) / 2 per component. log(1 - tanh(x)^2) is written as
    2 (log 2 - x - softplus(-2x)), exact and finite where tanh(x) rounds to +-1.
    """
    z = (x - mean) / log_std.exp()
    gauss = -0.5 * z**2 - log_std - 0.5 * math.log(2.0 * math.pi)
    log_det = 2.0 * (LOG2 - x - F.softplus(-2.0 * x)) - LOG2
    return (gauss - log_det).sum(dim=-1)


def squashed_gaussian(out: torch.Tensor, generator: torch.Generator | None) -> Sample:
    """A reparameterised sample x = mean + std * eps squashed into the box: gradients reach the
    actor through both the action and its log-probability."""
    mean, log_std = box_params(out)
    eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
    x = mean + log_std.exp() * eps
    return Sample((torch.tanh(x) + 1.0) / 2.0, squashed_log_prob(x, mean, log_std))


def categorical(logits: torch.Tensor, generator: torch.Generator | None) -> Sample:
    """A one-hot sample (the Gumbel-max trick: an exact draw) and every action's log-prob."""
    u = torch.rand(logits.shape, generator=generator, device=logits.device, dtype=logits.dtype)
    pick = (logits - torch.log(-torch.log(u.clamp(1e-10, 1.0 - 1e-7)))).argmax(dim=-1)
    action = F.one_hot(pick, logits.shape[-1]).to(logits.dtype)
    return Sample(action, F.log_softmax(logits, dim=-1))


def sample(
    actor: TanhGaussianOrCategoricalActor, out: torch.Tensor, generator: torch.Generator | None
) -> Sample:
    return categorical(out, generator) if actor.discrete else squashed_gaussian(out, generator)


def mode(actor: TanhGaussianOrCategoricalActor, out: torch.Tensor) -> torch.Tensor:
    """The policy's most likely action, what evaluation plays: (tanh(mean) + 1) / 2, or the
    one-hot of the largest logit."""
    if actor.discrete:
        return F.one_hot(out.argmax(dim=-1), out.shape[-1]).to(out.dtype)
    mean, _ = box_params(out)
    return (torch.tanh(mean) + 1.0) / 2.0


def group_samples(
    actors: Mapping[int, TanhGaussianOrCategoricalActor],
    groups: Sequence[Sequence[int]],
    obs: tuple[torch.Tensor, ...],
    generator: torch.Generator | None,
) -> dict[int, Sample]:
    """pi_k(.|o_k) sampled for every agent k of the groups, one pass per group, no gradient;
    by group index, each group's members stacked on the batch axis."""
    out: dict[int, Sample] = {}
    with torch.no_grad():
        for g, members in enumerate(groups):
            actor = actors[members[0]]
            out[g] = sample(actor, actor(stacked(obs, members)), generator)
    return out


def min_q(
    critics: Sequence[nn.Module],
    x: list[torch.Tensor],
    a: list[torch.Tensor],
    params: Sequence[dict[str, torch.Tensor]] | None = None,
) -> torch.Tensor:
    """min_j Q_j(x, a) over the twins (clipped double Q); with `params`, each critic runs on
    those (detached) parameters instead of its own."""
    if params is None:
        qs = [c(x, a) for c in critics]
    else:
        pairs = zip(critics, params, strict=True)
        qs = [torch.func.functional_call(c, p, (x, a)) for c, p in pairs]
    return torch.stack(qs).min(dim=0).values


def min_q_each(
    critics: Sequence[nn.Module], x: list[torch.Tensor], a: list[torch.Tensor], own: int, n: int
) -> torch.Tensor:
    """min_j Q_j(x, e_b at position `own`, the rest of a) for every own action b of n: [R, n].

    One critic pass on the batch repeated n times, the b-th copy holding the one-hot e_b.
    """
    rows = len(x[0])
    eye = torch.eye(n, device=x[0].device, dtype=x[0].dtype).repeat_interleave(rows, dim=0)
    xs = [t.repeat(n, 1) for t in x]
    acts = [eye if j == own else t.repeat(n, 1) for j, t in enumerate(a)]
    return min_q(critics, xs, acts).view(n, rows).T


def critic_target(
    members: Sequence[int],
    batch: Batch,
    target_critics: Sequence[nn.Module],
    next_actions: Sequence[torch.Tensor],
    own_next: Sample,
    seen: Mapping[int, Sequence[int]],
    gamma: float,
    alpha: torch.Tensor,
    discrete: bool,
) -> torch.Tensor:
    """y_i = r_i + gamma^m (1 - terminated_i) V_i(x') for each member i, stacked.

    V is the soft value of the next state under the current policy: for Box,
    min_j Q'_j(x', a') - alpha log pi(a'_i|o'_i), with a'_i = own_next's sample (which
    next_actions[i] must hold); for Discrete, the exact expectation
    sum_b pi(b|o'_i) [min_j Q'_j(x', b, a'_-i) - alpha log pi(b|o'_i)]. The other agents' a'
    are next_actions'. m: the env steps the transition spans (n-step returns); truncation is
    not termination, so a time-limit cut still bootstraps.
    """
    with torch.no_grad():
        x = critic_view(members, seen, lambda _i, k: batch.next_obs[k])
        a = critic_view(members, seen, lambda _i, k: next_actions[k])
        if discrete:
            own, n = seen[members[0]].index(members[0]), own_next.log_prob.shape[-1]
            q = min_q_each(target_critics, x, a, own, n)
            probs = own_next.log_prob.exp()
            v = (probs * (q - alpha * own_next.log_prob)).sum(dim=-1)
        else:
            v = min_q(target_critics, x, a) - alpha * own_next.log_prob
        rew, term = stacked(batch.rew, members), stacked(batch.term, members)
        discount = (gamma**batch.steps).repeat(len(members))
        return rew + discount * (1.0 - term) * v


def actor_loss(
    members: Sequence[int],
    batch: Batch,
    actor: TanhGaussianOrCategoricalActor,
    critics: Sequence[nn.Module],
    seen: Mapping[int, Sequence[int]],
    alpha: torch.Tensor,
    generator: torch.Generator | None,
    others: Sequence[torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
    """E[alpha log pi(a_i|o_i) - min_j Q_j(x, a_i, a_-i)], averaged over the members; also the
    policy's entropy (detached) for the temperature's loss.

    Box: a_i is a reparameterised sample, the gradient flowing through Q into the actor.
    Discrete: the exact expectation sum_b pi(b|o_i) [alpha log pi(b|o_i) - min_j Q_j(x, b,
    a_-i)], no sampling. The others' actions a_-i are `others`. The critics' parameters enter
    detached (and for Discrete Q does not depend on the actor at all), so this loss sends no
    gradient into the critics; alpha is a constant here.
    """
    out = actor(stacked(batch.obs, members))
    x = critic_view(members, seen, lambda _i, k: batch.obs[k])
    if actor.discrete:
        log_probs = F.log_softmax(out, dim=-1)
        probs = log_probs.exp()
        with torch.no_grad():
            a = critic_view(members, seen, lambda _i, k: others[k])
            q = min_q_each(critics, x, a, seen[members[0]].index(members[0]), out.shape[-1])
        loss = (probs * (alpha * log_probs - q)).sum(dim=-1).mean()
        entropy = -(probs * log_probs).sum(dim=-1).mean().detach()
        q_pi = (probs * q).sum(dim=-1).mean()
    else:
        s = squashed_gaussian(out, generator)
        own = dict(zip(members, s.action.split(len(batch.obs[0])), strict=True))
        a = critic_view(members, seen, lambda i, k: own[i] if k == i else others[k])
        frozen = [{n: p.detach() for n, p in c.named_parameters()} for c in critics]
        q = min_q(critics, x, a, frozen)
        loss = (alpha * s.log_prob - q).mean()
        entropy = -s.log_prob.mean().detach()
        q_pi = q.mean()
    metrics = {"actor_loss": loss.item(), "entropy": entropy.item(), "q_pi": q_pi.item()}
    return loss, entropy, metrics


def alpha_loss(log_alpha: torch.Tensor, entropy: torch.Tensor, target: float) -> torch.Tensor:
    """log(alpha) (H - H_target): its gradient raises alpha while the policy's entropy H is
    below the target and lowers it while above. On log(alpha), so alpha stays positive."""
    return log_alpha * (entropy.detach() - target)


def target_entropy(spec: EnvSpec, agent: int, scale: float) -> float:
    """-dim for a Box agent, 60% of the uniform entropy for a categorical one, times `scale`."""
    a = spec.agents[agent]
    return scale * (categorical_entropy_target(a.segments) if a.discrete else -float(a.act_dim))


class SAC(TeamLearner):
    """Actors, twin critics, their targets and temperatures of one team's agents; `update` is
    one SAC step for each of them. Prioritized replay: the critics' losses weigh each row by its
    importance weight (the actor's and temperature's stay unweighted, as maddpg's actors), and
    td_error is the mean of |Q - y| over every member's twin critics."""

    reports_td_error = True

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device | str = "cpu"):
        super().__init__(spec, team, seed, torch.device(device))
        check_supported(spec, team)
        cfg = self.cfg = settings(team, SACConfig)
        torch.manual_seed(seed)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed + 1)
        centralized = cfg.critic_input == "all"
        # Agents of one group share an actor, critics and a temperature (algo.share_params).
        self.groups = agent_groups(spec, cfg.share_params, self.members)
        group_of = {i: g for g in self.groups for i in g}
        self.seen = {i: critic_inputs(spec, i, centralized, group_of[i]) for i in self.members}
        self.discrete = [spec.agents[g[0]].discrete for g in self.groups]
        # Listed per member, in member order; a group's members hold the same module.
        self.actors = make_stochastic_actors(spec, cfg.hidden, self.groups, cfg.layer_norm)
        self.actors.to(self.device)
        # critics[j][p]: member p's j-th twin.
        arch = {"layer_norm": cfg.layer_norm}
        self.critics = nn.ModuleList(
            make_critics(spec, cfg.hidden, centralized, self.groups, **arch).to(self.device)
            for _ in range(2)
        )
        # deepcopy keeps the sharing: a group's members share one target network too.
        self.target_critics = copy.deepcopy(self.critics).requires_grad_(False)
        self.actor_of = dict(zip(self.members, as_stochastic(self.actors), strict=True))
        self.pos = {i: p for p, i in enumerate(self.members)}
        self.log_alphas = [
            torch.tensor(math.log(cfg.init_alpha), device=self.device, requires_grad=True)
            for _ in self.groups
        ]
        scale = cfg.target_entropy or 1.0
        self.target_entropy = [target_entropy(spec, g[0], scale) for g in self.groups]
        # One optimiser per group's network, so a shared network steps once per update.
        self.actor_opts = [
            adam(self.actor_of[g[0]].parameters(), lr=cfg.actor_lr) for g in self.groups
        ]
        self.critic_opts = [
            [adam(self._critic(c, g[0]).parameters(), lr=cfg.critic_lr)
             for g in self.groups]
            for c in critic_groups(self.critics)
        ]  # fmt: skip
        self.alpha_opts = [adam([la], lr=cfg.alpha_lr) for la in self.log_alphas]
        self.labels = ["+".join(spec.agents[i].name for i in g) for g in self.groups]
        self.scale = 1.0

    def _critic(self, critics: nn.ModuleList, agent: int) -> nn.Module:
        return critics[self.pos[agent]]

    def _optimisers(self) -> list[tuple[torch.optim.Adam, float]]:
        cfg = self.cfg
        return (
            [(o, cfg.actor_lr) for o in self.actor_opts]
            + [(o, cfg.critic_lr) for group in self.critic_opts for o in group]
            + [(o, cfg.alpha_lr) for o in self.alpha_opts]
        )

    def prepare(self, sample: Any) -> None:
        self.scale = lr_scale(self.cfg, self.updates)
        scaled_lrs(self._optimisers(), self.scale)

    def _actions(self, obs: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        samples = group_samples(self.actor_of, self.groups, obs, self.generator)
        out: dict[int, torch.Tensor] = {}
        for g, members in enumerate(self.groups):
            out.update(zip(members, samples[g].action.split(len(obs[0])), strict=True))
        return [out[i] for i in self.members]

    def next_actions(self, batch: Batch) -> list[torch.Tensor]:
        return self._actions(batch.next_obs)

    def current_actions(self, batch: Batch) -> list[torch.Tensor]:
        return self._actions(batch.obs)

    def update(
        self, batch: Batch, next_actions: Sequence[torch.Tensor], current: CurrentActions
    ) -> dict[str, float]:
        cfg, rows = self.cfg, len(batch.obs[0])
        # The team's own a' (and their log-probs) drawn afresh from the current policies; the
        # other teams' a' as given.
        own_next = group_samples(self.actor_of, self.groups, batch.next_obs, self.generator)
        nxt = list(next_actions)
        for g, members in enumerate(self.groups):
            for i, a in zip(members, own_next[g].action.split(rows), strict=True):
                nxt[i] = a
        others = current() if cfg.others_actions == "current" else batch.act
        metrics: dict[str, float] = {}
        errors: list[torch.Tensor] | None = [] if batch.weights is not None else None
        for g, members in enumerate(self.groups):
            lead, label = members[0], self.labels[g]
            alpha = self.log_alphas[g].detach().exp()
            targets = [self._critic(c, lead) for c in critic_groups(self.target_critics)]
            y = critic_target(members, batch, targets, nxt, own_next[g], self.seen, cfg.gamma,
                              alpha, self.discrete[g])  # fmt: skip
            pairs = zip(critic_groups(self.critics), self.critic_opts, strict=True)
            for j, (critics, opts) in enumerate(pairs):
                critic = self._critic(critics, lead)
                loss, m = critic_loss(members, batch, critic, y, self.seen, errors)
                m["critic_grad"] = optimizer_step(opts[g], loss, critic.parameters(), cfg.grad_clip)
                suffix = f"{j + 1}" if j else ""
                metrics.update({f"{label}/{k}{suffix}": v for k, v in m.items()})
            # The actor against the critics just stepped, as in the paper's Algorithm 1.
            actor = self.actor_of[lead]
            twins = [self._critic(c, lead) for c in critic_groups(self.critics)]
            loss, entropy, m = actor_loss(members, batch, actor, twins, self.seen, alpha,
                                          self.generator, others)  # fmt: skip
            m["actor_grad"] = optimizer_step(
                self.actor_opts[g], loss, actor.parameters(), cfg.grad_clip
            )
            # The temperature is one scalar: no clipping.
            a_loss = alpha_loss(self.log_alphas[g], entropy, self.target_entropy[g])
            optimizer_step(self.alpha_opts[g], a_loss, [self.log_alphas[g]], 0.0)
            m["alpha"] = float(self.log_alphas[g].detach().exp())
            metrics.update({f"{label}/{k}": v for k, v in m.items()})
        soft_update(self.target_critics, self.critics, cfg.tau)
        self.td_error = td_error(errors) if errors else None
        self.updates += 1
        metrics["lr_scale"] = self.scale
        return metrics

    def policy_arrays(self) -> Params:
        """Actor parameters as float32 arrays, per member: what workers load."""
        return arrays_of(list(self.actors))

    def state_dict(self) -> dict[str, Any]:
        return {
            "actors": self.actors.state_dict(),
            "critics": self.critics.state_dict(),
            "target_critics": self.target_critics.state_dict(),
            "log_alphas": [la.detach().clone() for la in self.log_alphas],
            "actor_opts": [o.state_dict() for o in self.actor_opts],
            "critic_opts": [[o.state_dict() for o in group] for group in self.critic_opts],
            "alpha_opts": [o.state_dict() for o in self.alpha_opts],
            "generator": self.generator.get_state(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actors.load_state_dict(state["actors"])
        self.critics.load_state_dict(state["critics"])
        self.target_critics.load_state_dict(state["target_critics"])
        with torch.no_grad():
            for la, saved in zip(self.log_alphas, state["log_alphas"], strict=True):
                la.copy_(saved)
        for o, s in zip(self.actor_opts, state["actor_opts"], strict=True):
            o.load_state_dict(s)
        for group, states in zip(self.critic_opts, state["critic_opts"], strict=True):
            for o, s in zip(group, states, strict=True):
                o.load_state_dict(s)
        for o, s in zip(self.alpha_opts, state["alpha_opts"], strict=True):
            o.load_state_dict(s)
        self.generator.set_state(state["generator"])
        self.updates = int(state["updates"])


class StochasticActors(TeamPolicy):
    """The actors pi_i(.|o_i) of a sac team, acting: exploring, a sample of the policy (its
    own exploration); otherwise its mode."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        check_supported(spec, team)
        algo = team.algo
        # Acting needs no sharing: one actor per member, each loading its own weights.
        self.actors = nn.ModuleList(
            TanhGaussianOrCategoricalActor(
                a.obs_dim, a.act_dim, algo.hidden, a.discrete, algo.layer_norm
            )
            for a in self.agents
        ).requires_grad_(False)
        self.networks = self.actors
        self.heads = as_stochastic(self.actors)  # the same modules, typed
        self.generator = torch.Generator()
        self.generator.manual_seed(seed)

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        """Stored actions [K, act_dim_i]: a sample of the policy, or without exploration its
        mode."""
        out = []
        with torch.no_grad():
            for actor, o in zip(self.heads, obs, strict=True):
                logits = actor(torch.from_numpy(np.asarray(o, np.float32)))
                a = sample(actor, logits, self.generator).action if explore else mode(actor, logits)
                out.append(a.numpy().astype(np.float32, copy=False))
        return out
