"""Independent double DQN (van Hasselt et al., 2016): the kind dqn of a roster team.

Each member learns its own action values Q_i(o_i, .) from its own observation, treating the
other agents as part of the environment (independent Q-learning; Tan, 1993). A Discrete action
has one Q head; a MultiDiscrete action one head per component, concatenated in the stored
action's order, each learned as its own one-step decision with the agent's reward (the
components are valued independently, so a greedy action is the argmax of each head).

The Q network learns at `algo.critic_lr` (it is a critic; dqn has no actor and ignores
`actor_lr`), with maddpg's learning-rate decay, gradient clipping and soft target updates.
Workers explore epsilon-greedily on the run's global env step (`exploration.epsilon`).
With `algo.share_params`, agents of one kind share one Q network, trained on all members'
transitions stacked on the batch axis.

Centralised critics of other teams see this team's a' as the greedy one-hot action of the
target network (`next_actions`), the action a converged target policy would take.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from marl_zenoh import exploration
from marl_zenoh.algorithms.base import (
    Batch,
    CurrentActions,
    Params,
    TeamLearner,
    TeamPolicy,
    adam,
    arrays_of,
    one_hot,
    settings,
    uniform_actions,
)
from marl_zenoh.algorithms.training import (
    lr_scale,
    optimizer_step,
    row_errors,
    scaled_lrs,
    soft_update,
    stacked,
    td_error,
    weighted_mean,
)
from marl_zenoh.config import AlgoConfig, ConfigError, bounded
from marl_zenoh.networks import agent_groups, mlp
from marl_zenoh.replay import Transitions
from marl_zenoh.roster import Team
from marl_zenoh.specs import AgentSpec, EnvSpec


@dataclass(frozen=True)
class DQNConfig(AlgoConfig):
    """config.AlgoConfig and the keys dqn adds."""

    temperature: float = bounded(1.0, gt=0)
    """exploration = "boltzmann": T of the softmax(Q / T) that actions are drawn from."""
    exploration_period: int = bounded(50_000, gt=0)
    """exploration = "parameter": env steps of the run between new perturbations."""
    exploration_hold: str = bounded("step", choices=("step", "episode"))
    """how long an exploration draw lasts: "step", drawn anew every step; "episode", drawn
    once per env at each episode's start and held to its end (boltzmann: the same Gumbel
    perturbation of Q / T; epsilon: whether the episode explores, and its random action), so an
    agent whose observation barely changes explores with one consistent choice per episode."""
    hysteresis: float = bounded(1.0, ge=0, le=1)
    """the weight, relative to 1, of the loss terms whose target lies below the current
    Q value (hysteretic Q-learning, Matignon et al., 2007; Omidshafiei et al., 2017): below 1 an
    independent learner lowers its values slowly, so an action that failed while its teammates
    were still exploring or adapting is not written off at once. 1: plain DQN."""
    double_q: bool = True
    """the online network picks the next action, the target network values it (van
    Hasselt et al., 2016); False: the target network's max."""


def check_supported(spec: EnvSpec, team: Team) -> None:
    """A one-line ConfigError for what dqn cannot do: explore otherwise than epsilon-greedily,
    normalise observations, or act in a Box."""
    algo = team.algo
    if algo.exploration not in ("", "epsilon", "boltzmann", "parameter"):
        raise ConfigError(
            f"team {team.name}: kind dqn explores epsilon-greedily, by Boltzmann sampling or "
            f"with parameter noise (epsilon, boltzmann, parameter), not algo.exploration = "
            f"{algo.exploration!r}"
        )
    if algo.obs_norm:
        raise ConfigError(f"team {team.name}: kind dqn does not implement algo.obs_norm = true")
    for i in team.members:
        agent = spec.agents[i]
        if not agent.discrete:
            raise ConfigError(
                f"team {team.name}: kind dqn needs categorical actions, {agent.name} acts in "
                f"{agent.space_name}"
            )


def q_network(spec: EnvSpec, agent: int, cfg: AlgoConfig) -> nn.Sequential:
    """Q_i(o_i, .): the agent's observation -> one value per stored action component, i.e. the
    heads of every categorical segment, concatenated."""
    a = spec.agents[agent]
    return mlp(a.obs_dim, a.act_dim, cfg.hidden, cfg.layer_norm)


def heads(x: torch.Tensor, segments: Sequence[int]) -> tuple[torch.Tensor, ...]:
    """The per-segment parts of the last axis: one Q head (or one one-hot) per component."""
    return torch.split(x, list(segments), dim=-1)


def greedy(q: torch.Tensor, segments: Sequence[int]) -> torch.Tensor:
    """The stored form of argmax_a Q(o, a): a one-hot per component, concatenated."""
    return torch.cat(
        [F.one_hot(h.argmax(dim=-1), h.shape[-1]).to(q.dtype) for h in heads(q, segments)],
        dim=-1,
    )


def taken(q: torch.Tensor, act: torch.Tensor, segments: Sequence[int]) -> torch.Tensor:
    """Q_c(o, a_c) for every component c, [B, C]: a_c is the argmax of the stored one-hot
    (exact for the one-hot actions replay holds)."""
    return torch.stack(
        [
            h.gather(-1, a.argmax(dim=-1, keepdim=True)).squeeze(-1)
            for h, a in zip(heads(q, segments), heads(act, segments), strict=True)
        ],
        dim=-1,
    )


def td_target(
    rew: torch.Tensor,
    term: torch.Tensor,
    discount: torch.Tensor,
    q_next_target: torch.Tensor,
    q_next_online: torch.Tensor | None,
    segments: Sequence[int],
) -> torch.Tensor:
    """y_c = r + gamma^m (1 - terminated) Q'_c(o', a*_c) per component c, [B, C].

    Double DQN: a*_c = argmax Q_c(o') of the online network (`q_next_online`), valued by the
    target network, which curbs the overestimation of max (van Hasselt et al., 2016); with
    `q_next_online` None, a*_c is the target network's own argmax, i.e. y uses max Q'_c.
    `discount` is gamma^m for a transition spanning m env steps (n-step returns; r already
    holds the discounted sum of its m rewards). Truncation is not termination: a time-limit
    cut still bootstraps.
    """
    chooser = heads(q_next_target if q_next_online is None else q_next_online, segments)
    values = [
        h.gather(-1, c.argmax(dim=-1, keepdim=True)).squeeze(-1)
        for h, c in zip(heads(q_next_target, segments), chooser, strict=True)
    ]
    bootstrap = torch.stack(values, dim=-1)
    return rew.unsqueeze(-1) + (discount * (1.0 - term)).unsqueeze(-1) * bootstrap


def q_loss(
    q: torch.Tensor,
    act: torch.Tensor,
    y: torch.Tensor,
    segments: Sequence[int],
    hysteresis: float = 1.0,
    weights: torch.Tensor | None = None,
    errors: list[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Huber(Q_c(o, a_c) - y_c) (delta 1), averaged over the batch and the components (each
    row weighed by `weights`, one per joint transition, where given: prioritized replay).

    Huber rather than the square, as in DQN (Mnih et al., 2015): early targets are far off and
    a squared error's gradient grows with them; within 1 of the target it is the square's.
    `y` enters as a constant: the loss moves only the online network. With `hysteresis` < 1,
    the terms whose target lies below Q weigh that much (hysteretic Q-learning: Matignon et
    al., 2007; Omidshafiei et al., 2017): values fall slowly and rise at full speed.
    `errors`: |Q_c - y_c| averaged over the components, per member and joint transition
    ([members, B]), is appended to it.
    """
    q_a = taken(q, act, segments)
    y = y.detach()
    per = F.smooth_l1_loss(q_a, y, reduction="none")
    if hysteresis != 1.0:
        per = per * torch.where(y < q_a.detach(), hysteresis, 1.0)
    loss = weighted_mean(per, weights)
    if errors is not None:
        rows = len(q_a) if weights is None else len(weights)
        errors.append(row_errors((q_a - y).abs().mean(dim=-1), rows))
    return loss, {"q_loss": loss.item(), "q": q_a.mean().item(), "target": y.mean().item()}


def _per_member(spec: EnvSpec, groups: Sequence[Sequence[int]], cfg: AlgoConfig) -> nn.ModuleList:
    """One Q network per group, listed once for each member in member order: a group's
    members hold the same module."""
    per_agent: dict[int, nn.Module] = {}
    for group in groups:
        net = q_network(spec, group[0], cfg)
        per_agent.update(dict.fromkeys(group, net))
    return nn.ModuleList(per_agent[i] for i in sorted(per_agent))


class DQN(TeamLearner):
    """Q networks, their targets and optimisers for one team's agents; `update` is one double
    DQN step for every member. Prioritized replay: td_error is the mean over the members' Q
    networks (and a MultiDiscrete action's components) of |Q(o, a) - y|."""

    reports_td_error = True

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device | str = "cpu"):
        super().__init__(spec, team, seed, torch.device(device))
        check_supported(spec, team)
        cfg = self.cfg = settings(team, DQNConfig)
        torch.manual_seed(seed)
        # Agents of one group share a Q network (algo.share_params); else one each.
        self.groups = agent_groups(spec, cfg.share_params, self.members)
        self.q = _per_member(spec, self.groups, cfg).to(self.device)
        # A deepcopy keeps the sharing: a group's members share one target network too.
        self.target_q = copy.deepcopy(self.q).requires_grad_(False)
        self.pos = {i: p for p, i in enumerate(self.members)}
        # One optimiser per group's network, so a shared network steps once per update.
        self.opts = [
            adam(self.q[self.pos[g[0]]].parameters(), lr=cfg.critic_lr) for g in self.groups
        ]
        self.labels = ["+".join(spec.agents[i].name for i in g) for g in self.groups]
        self.scale = lr_scale(cfg, self.updates)

    def online(self, agent: int) -> nn.Module:
        return self.q[self.pos[agent]]

    def target(self, agent: int) -> nn.Module:
        return self.target_q[self.pos[agent]]

    def prepare(self, sample: Transitions) -> None:
        self.scale = lr_scale(self.cfg, self.updates)
        scaled_lrs(((opt, self.cfg.critic_lr) for opt in self.opts), self.scale)

    def _greedy(self, nets: nn.ModuleList, obs: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        with torch.no_grad():
            return [
                greedy(nets[p](obs[i]), self.spec.agents[i].segments)
                for p, i in enumerate(self.members)
            ]

    def next_actions(self, batch: Batch) -> list[torch.Tensor]:
        """The target network's greedy one-hot action on o', per member."""
        return self._greedy(self.target_q, batch.next_obs)

    def current_actions(self, batch: Batch) -> list[torch.Tensor]:
        """The online network's greedy one-hot action on o, per member."""
        return self._greedy(self.q, batch.obs)

    def loss(
        self, group: int, batch: Batch, errors: list[torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """The Q loss of one group, its members' transitions stacked on the batch axis
        (`errors`: q_loss's)."""
        members = self.groups[group]
        lead = members[0]
        segments = self.spec.agents[lead].segments
        with torch.no_grad():
            next_obs = stacked(batch.next_obs, members)
            q_next_online = self.online(lead)(next_obs) if self.cfg.double_q else None
            discount = (self.cfg.gamma**batch.steps).repeat(len(members))
            y = td_target(
                stacked(batch.rew, members),
                stacked(batch.term, members),
                discount,
                self.target(lead)(next_obs),
                q_next_online,
                segments,
            )
        q = self.online(lead)(stacked(batch.obs, members))
        act = stacked(batch.act, members)
        return q_loss(q, act, y, segments, self.cfg.hysteresis, batch.weights, errors)

    def update(
        self, batch: Batch, next_actions: Sequence[torch.Tensor], current: CurrentActions
    ) -> dict[str, float]:
        """One step for every group; the others' actions are not needed (independent
        learners)."""
        metrics: dict[str, float] = {}
        errors: list[torch.Tensor] | None = [] if batch.weights is not None else None
        for g, members in enumerate(self.groups):
            loss, m = self.loss(g, batch, errors)
            params = self.online(members[0]).parameters()
            m["q_grad"] = optimizer_step(self.opts[g], loss, params, self.cfg.grad_clip)
            metrics.update({f"{self.labels[g]}/{k}": v for k, v in m.items()})
        self.td_error = td_error(errors) if errors else None
        soft_update(self.target_q, self.q, self.cfg.tau)
        self.updates += 1
        metrics["lr_scale"] = self.scale
        return metrics

    def policy_arrays(self) -> Params:
        """Q network parameters as float32 arrays, per member: what workers load."""
        return arrays_of(list(self.q))

    def state_dict(self) -> dict[str, Any]:
        return {
            "q": self.q.state_dict(),
            "target_q": self.target_q.state_dict(),
            "opts": [o.state_dict() for o in self.opts],
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.q.load_state_dict(state["q"])
        self.target_q.load_state_dict(state["target_q"])
        for o, s in zip(self.opts, state["opts"], strict=True):
            o.load_state_dict(s)
        self.updates = int(state["updates"])
        self.scale = lr_scale(self.cfg, self.updates)


class GreedyQ(TeamPolicy):
    """A dqn team acting: the greedy action of each member's Q network (argmax per component),
    and when exploring, per env row with probability epsilon a uniformly random action."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        check_supported(spec, team)
        self.cfg = settings(team, DQNConfig)
        # Acting needs no sharing: one network per member, loaded with its group's weights.
        self.q = nn.ModuleList(q_network(spec, i, self.cfg) for i in team.members)
        self.q.requires_grad_(False)
        self.networks = self.q
        # exploration_hold = "episode": per member, the draws of each row's current episode.
        self.held: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        # exploration = "parameter": the perturbed networks, and what they were made from
        # (the period, the weights' versions).
        self.perturbed = copy.deepcopy(self.q)
        self.perturbed_from: tuple[int, ...] = ()

    def exploration(self) -> dict[str, float]:
        if self.cfg.exploration == "boltzmann":
            return {"temperature": self.cfg.temperature}
        if self.cfg.exploration == "parameter":
            return {"sigma": self._sigma(self._period())}
        return {"epsilon": exploration.epsilon(self.cfg, self.env_steps)}

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        """Stored one-hot actions [K, act_dim_i] per member: greedy, or with exploration each
        row replaced by a uniform random action with probability epsilon (or drawn from
        softmax(Q / T)), the draws new every step or held for the episode
        (algo.exploration_hold)."""
        eps = exploration.epsilon(self.cfg, self.env_steps)
        nets = self.q
        if explore and self.cfg.exploration == "parameter":
            nets, explore = self._perturbed(), False  # its greedy action is the exploring one
        out = []
        with torch.no_grad():
            for p, (net, agent, o) in enumerate(zip(nets, self.agents, obs, strict=True)):
                q = net(torch.as_tensor(o, dtype=torch.float32)).numpy()
                if not explore:
                    out.append(one_hot(agent, q))
                    continue
                held = self._held(p, len(o)) if self.cfg.exploration_hold == "episode" else None
                if self.cfg.exploration == "boltzmann":
                    # argmax of Gumbel-perturbed Q / T: an exact sample of softmax(Q / T)
                    gumbel = held[0] if held else self.rng.gumbel(size=q.shape).astype(np.float32)
                    out.append(one_hot(agent, q / self.cfg.temperature + gumbel))
                    continue
                a = one_hot(agent, q)
                random = (held[1] if held else self.rng.random(len(o))) < eps
                if random.any():
                    a[random] = (
                        held[2][random]
                        if held
                        else uniform_actions(agent, int(random.sum()), self.rng)
                    )
                out.append(a)
        return out

    def _period(self) -> int:
        return self.env_steps // self.cfg.exploration_period

    def _sigma(self, period: int) -> float:
        """The perturbation's scale, held over a period: noise_sigma's schedule at its start."""
        return exploration.sigma(self.cfg, period * self.cfg.exploration_period)

    def _perturbed(self) -> nn.ModuleList:
        """exploration = "parameter": the Q networks with each weight tensor w moved by
        sigma * std(w) * N(0, 1). The noise is drawn from (shared_seed, period), so every worker
        of a run perturbs alike, and stays the period's while new weights arrive."""
        period = self._period()
        made_from = (period, *(w._version for w in self.q.parameters()))
        if made_from != self.perturbed_from:
            rng = np.random.default_rng([self.shared_seed, period])
            sigma = self._sigma(period)
            with torch.no_grad():
                for w, out in zip(self.q.parameters(), self.perturbed.parameters(), strict=True):
                    noise = torch.from_numpy(rng.standard_normal(w.shape).astype(np.float32))
                    out.copy_(w + sigma * torch.std(w, correction=0) * noise)
            self.perturbed_from = made_from
        return self.perturbed

    def _held(self, member: int, rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """exploration_hold = "episode": the member's draws for each row's current episode,
        Gumbel noise [rows, act_dim], a uniform number per row (the episode explores where it
        is below epsilon) and a random action per row; drawn for new rows."""
        held = self.held.get(member)
        if held is None or len(held[1]) != rows:
            held = self.held[member] = self._draw(self.agents[member], rows)
        return held

    def _draw(self, agent: AgentSpec, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        gumbel = self.rng.gumbel(size=(n, agent.act_dim)).astype(np.float32)
        return gumbel, self.rng.random(n), uniform_actions(agent, n, self.rng)

    def episodes_ended(self, envs: np.ndarray) -> None:
        """Held draws: the rows whose episode ended draw anew."""
        for member, held in self.held.items():
            if len(held[1]) == len(envs) and envs.any():
                for kept, new in zip(held, self._draw(self.agents[member], int(envs.sum())),
                                     strict=True):  # fmt: skip
                    kept[envs] = new
