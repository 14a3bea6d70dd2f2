"""PPO (Schulman et al., 2017) for a team: the kinds ippo and mappo.

Each member has a stochastic actor pi_i(a|o_i) and a value function: local, V_i(o_i), for
ippo (independent PPO, de Witt et al., 2020); centralised, V_i(o_i, o_others) over every
agent's observation as the MADDPG critics see them, for mappo (Yu et al., 2022). Workers act
by sampling the actor and record each action's log-probability (the extra field "logp"); the
learner trains from a rollout queue (sources.RolloutSource), not replay: each batch of fresh
transitions is used for `epochs` passes of `minibatches` minibatches and then dropped.

One iteration on a batch:
- values of o_t and o_{t+1} from the current value function (denormalised), and GAE(lambda)
  advantages along each env's chain of transitions; a terminated step does not bootstrap, a
  truncated one (the time limit) and the end of what has arrived bootstrap from V(o_{t+1});
- the clipped surrogate min(r A, clip(r, 1 - clip, 1 + clip) A), r = pi(a|o) / pi_b(a|o)
  with pi_b the policy that acted, advantages standardised over the batch, and an entropy
  bonus;
- a value loss on returns normalised by their running mean and std (value_norm), Huber
  (huber_delta) or squared, and with value_clip the larger of the clipped and unclipped
  errors around the values the iteration started from.
A2C is this kind with epochs = 1, minibatches = 1 and clip = 0: on fresh data r = 1, and the
unclipped surrogate's gradient is the policy gradient.

Box actions: a = sigmoid(u), u ~ N(mean(o), exp(log_std)), u held within +-U_BOUND: a squashed
Gaussian rather than a clipped one, because the log-density of the executed action is then
exact (a clipped Gaussian puts mass on the bounds that its density does not see, which biases
the gradient where MPE actions saturate). The entropy bonus is that of a itself, estimated at
one reparameterised draw (the Gaussian's, of u, grows without bound with the std). Discrete
and MultiDiscrete actions are one categorical per component.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from marl_zenoh.algorithms.base import (
    Batch,
    Params,
    TeamLearner,
    TeamPolicy,
    adam,
    arrays_of,
    settings,
)
from marl_zenoh.algorithms.training import lr_scale, optimizer_step, scaled_lrs
from marl_zenoh.config import ConfigError, RolloutConfig, bounded
from marl_zenoh.networks import RunningMoments, agent_groups, mlp
from marl_zenoh.replay import Transitions
from marl_zenoh.roster import Team
from marl_zenoh.specs import AgentSpec, EnvSpec

U_BOUND = 8.0  # |u| of a Box action before the sigmoid: a in [3.4e-4, 1 - 3.4e-4]
LOG_STD_INIT = -0.5
OUTPUT_GAIN = 0.01
# |log r| at most this in the surrogate: a ratio past e^20 means the acting policy's recorded
# log-probability is far off (a rogue or corrupted row), and exp would overflow to inf.
LOG_RATIO_BOUND = 20.0


@dataclass(frozen=True)
class PPOConfig(RolloutConfig):
    """config.RolloutConfig (AlgoConfig and the rollout queue's keys) and the keys ippo and
    mappo add."""

    epochs: int = bounded(5, gt=0)
    """Passes over each batch."""
    minibatches: int = bounded(1, gt=0)
    """Minibatches per pass (each a random part of the batch)."""
    clip: float = bounded(0.2, ge=0)
    """The surrogate's clipping range epsilon; 0: unclipped (A2C with epochs = 1)."""
    gae_lambda: float = bounded(0.95, ge=0, le=1)
    """lambda of the advantage estimates: 0 one-step TD errors, 1 Monte Carlo returns."""
    entropy_coef: float = bounded(0.01, ge=0)
    """Weight of the policy's entropy in the actor loss."""
    value_clip: float = bounded(0.2, ge=0)
    """Values move at most this far (in normalised units) from where the iteration started
    before their error stops counting; 0: no clipping."""
    huber_delta: float = bounded(10.0, ge=0)
    """The value loss is Huber with this delta; 0: squared error."""
    value_norm: bool = True
    """The value function predicts returns standardised by their running mean and std."""


def check_supported(spec: EnvSpec, team: Team) -> None:
    """The settings ippo and mappo cannot honour, refused in one line that names the team."""
    cfg, where = settings(team, PPOConfig), f"team {team.name} (kind {team.kind})"
    if cfg.exploration:
        raise ConfigError(f"{where}: {team.kind} explores by sampling its own policy; leave "
                          f"algo.exploration empty, not {cfg.exploration!r}")  # fmt: skip
    if cfg.n_step != 1:
        raise ConfigError(f"{where}: on-policy kinds take 1-step transitions (GAE makes "
                          f"their returns), not algo.n_step = {cfg.n_step}")  # fmt: skip
    if cfg.obs_norm:
        raise ConfigError(f"{where}: {team.kind} has no observation normalisation; set "
                          "algo.obs_norm = false")  # fmt: skip


class StochasticActor(nn.Module):
    """pi_i(.|o_i): logits of each categorical component, or the mean of u with a learned,
    state-independent log-std (Box)."""

    def __init__(self, agent: AgentSpec, hidden: int, layer_norm: bool):
        super().__init__()
        self.discrete = agent.discrete
        self.segments = agent.segments
        self.body = mlp(agent.obs_dim, agent.act_dim, hidden, layer_norm)
        # The output layer starts near zero, so the first policy is near uniform (categorical)
        # or centred (Box) whatever the observation (Andrychowicz et al., 2021; MAPPO's gain).
        last = self.body[-1]
        assert isinstance(last, nn.Linear)
        with torch.no_grad():
            last.weight.mul_(OUTPUT_GAIN)
            last.bias.zero_()
        if not self.discrete:
            self.log_std = nn.Parameter(torch.full((agent.act_dim,), LOG_STD_INIT))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.body(obs)

    def log_prob(self, out: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """log pi(act|o) per row, from the network's output on o and stored actions (one-hot
        per component, or a Box action in (0, 1))."""
        if self.discrete:
            logp = out.new_zeros(len(out))
            start = 0
            for n in self.segments:
                log_sm = F.log_softmax(out[:, start : start + n], dim=-1)
                logp = logp + (log_sm * act[:, start : start + n]).sum(-1)
                start += n
            return logp
        low = torch.sigmoid(torch.tensor(-U_BOUND))
        a = act.clamp(low, 1 - low)
        u = torch.log(a) - torch.log1p(-a)
        std = self.log_std.exp()
        normal = -0.5 * ((u - out) / std) ** 2 - self.log_std - 0.5 * math.log(2 * math.pi)
        return (normal - torch.log(a) - torch.log1p(-a)).sum(-1)  # da/du = a (1 - a)

    def entropy(self, out: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """The policy's entropy per row: exact for categoricals; for a Box, of the squashed
        action a itself, -log pi(a|o) at one reparameterised draw. (The Gaussian's entropy of u
        would grow without bound as the std does, while a saturates at the bounds.)"""
        if self.discrete:
            entropy = out.new_zeros(len(out))
            start = 0
            for n in self.segments:
                log_sm = F.log_softmax(out[:, start : start + n], dim=-1)
                entropy = entropy - (log_sm.exp() * log_sm).sum(-1)
                start += n
            return entropy
        return -self.log_prob(out, self.sample(out, generator))

    def sample(self, out: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """Stored-form actions drawn from the policy (one-hot, or a Box action)."""
        if self.discrete:
            parts, start = [], 0
            for n in self.segments:
                u = torch.rand(out.shape[0], n, generator=generator, device=out.device)
                pick = (
                    out[:, start : start + n] - torch.log(-torch.log(u.clamp(1e-10, 1.0)))
                ).argmax(-1)
                parts.append(F.one_hot(pick, n).to(out.dtype))
                start += n
            return torch.cat(parts, dim=-1)
        noise = torch.randn(out.shape, generator=generator, device=out.device)
        return torch.sigmoid((out + self.log_std.exp() * noise).clamp(-U_BOUND, U_BOUND))

    def mode(self, out: torch.Tensor) -> torch.Tensor:
        if self.discrete:
            parts, start = [], 0
            for n in self.segments:
                parts.append(F.one_hot(out[:, start : start + n].argmax(-1), n).to(out.dtype))
                start += n
            return torch.cat(parts, dim=-1)
        return torch.sigmoid(out.clamp(-U_BOUND, U_BOUND))


def sample_np(actor: StochasticActor, out: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A draw of the policy with numpy noise (acting): stored-form actions, float32."""
    if actor.discrete:
        picks = np.zeros_like(out, dtype=np.float32)
        start = 0
        for n in actor.segments:
            g = out[:, start : start + n] - np.log(-np.log(rng.random((len(out), n)) + 1e-20))
            picks[np.arange(len(out)), start + g.argmax(-1)] = 1.0
            start += n
        return picks
    std = np.exp(actor.log_std.detach().numpy())
    u = np.clip(out + std * rng.standard_normal(out.shape), -U_BOUND, U_BOUND)
    return (1.0 / (1.0 + np.exp(-u))).astype(np.float32)


class SampledActors(TeamPolicy):
    """The actors of an ippo or mappo team, acting: exploring, a draw of each policy with its
    log-probability recorded; otherwise each policy's mode (the most likely component, or
    sigmoid of the mean)."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        check_supported(spec, team)
        cfg = settings(team, PPOConfig)
        self.actors = nn.ModuleList(
            StochasticActor(a, cfg.hidden, cfg.layer_norm) for a in self.agents
        ).requires_grad_(False)
        self.networks = self.actors
        self.logp: list[np.ndarray] = []
        # Members alike in spaces, with equal weights (shared parameters), act as one batch:
        # one forward pass for all instead of one per member (the noise is drawn in member
        # order either way).
        self.one_batch = False

    def load(self, params: Params) -> None:
        super().load(params)
        alike = {(a.obs_dim, a.space_name) for a in self.agents}
        self.one_batch = (
            len(self.agents) > 1
            and len(alike) == 1
            and all(
                p.keys() == params[0].keys() and all(np.array_equal(p[k], params[0][k]) for k in p)
                for p in params[1:]
            )
        )

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        if self.one_batch:
            rows = [len(o) for o in obs]
            both = self._act([self.actors[0]], [np.concatenate(obs)], explore)
            self.logp = np.split(self.logp[0], np.cumsum(rows)[:-1]) if self.logp else []
            return np.split(both[0], np.cumsum(rows)[:-1])
        return self._act(list(self.actors), obs, explore)

    def _act(
        self, actors: list[nn.Module], obs: Sequence[np.ndarray], explore: bool
    ) -> list[np.ndarray]:
        out, self.logp = [], []
        with torch.no_grad():
            for actor, o in zip(actors, obs, strict=True):
                assert isinstance(actor, StochasticActor)
                raw = actor(torch.from_numpy(np.asarray(o, np.float32)))
                if not explore:
                    out.append(actor.mode(raw).numpy().astype(np.float32))
                    continue
                a = sample_np(actor, raw.numpy(), self.rng)
                # the log-probability as the learner computes it from the stored action
                logp = actor.log_prob(raw, torch.from_numpy(a))
                out.append(a)
                self.logp.append(logp.numpy().astype(np.float32))
        return out

    def recorded(self) -> dict[str, list[np.ndarray]]:
        return {"logp": self.logp} if self.logp else {}

    def substituted(
        self,
        obs: Sequence[np.ndarray],
        chosen: Sequence[np.ndarray],
        taken: Sequence[np.ndarray],
        rows: np.ndarray,
    ) -> None:
        """An expert's action taken in `rows` carries the acting policy's log-probability of
        that action, so the learner's ratio pi / pi_b starts at 1 on it as on the policy's own
        (the clip then bounds how far one iteration moves toward it)."""
        if not self.logp:
            return
        with torch.no_grad():
            for actor, o, a, logp in zip(self.actors, obs, taken, self.logp, strict=True):
                assert isinstance(actor, StochasticActor)
                raw = actor(torch.from_numpy(np.asarray(o[rows], np.float32)))
                logp[rows] = actor.log_prob(raw, torch.from_numpy(a[rows])).numpy()


class PPO(TeamLearner):
    """The learner of an ippo or mappo team: trained by `learn_from` on the rollout queue's
    batches; for the other teams' centralised critics it answers with draws of its current
    policies."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device):
        super().__init__(spec, team, seed, device)
        check_supported(spec, team)
        cfg = self.cfg = settings(team, PPOConfig)
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.groups = agent_groups(spec, cfg.share_params, self.members)
        self.group_of = {i: g for g, members in enumerate(self.groups) for i in members}
        central = team.kind == "mappo"
        # What each member's value function sees: its own observation first, then (mappo) the
        # others' in spec order, so members of one group see alike-shaped inputs.
        self.seen = {
            i: [i, *(j for j in range(spec.n_agents) if j != i)] if central else [i]
            for i in self.members
        }
        torch.manual_seed(seed)
        self.actors = nn.ModuleList(
            StochasticActor(spec.agents[g[0]], cfg.hidden, cfg.layer_norm) for g in self.groups
        ).to(device)
        self.critics = nn.ModuleList(
            mlp(sum(spec.agents[k].obs_dim for k in self.seen[g[0]]), 1, cfg.hidden,
                cfg.layer_norm)
            for g in self.groups
        ).to(device)  # fmt: skip
        self.returns = [RunningMoments(1) for _ in self.groups]
        self.actor_opt = adam(self.actors.parameters(), cfg.actor_lr)
        self.critic_opt = adam(self.critics.parameters(), cfg.critic_lr)

    def _actor(self, i: int) -> StochasticActor:
        actor = self.actors[self.group_of[i]]
        assert isinstance(actor, StochasticActor)
        return actor

    # Answers for the other teams' centralised critics: draws of the current policies.
    def next_actions(self, batch: Batch) -> list[torch.Tensor]:
        return self._draw(batch.next_obs)

    def current_actions(self, batch: Batch) -> list[torch.Tensor]:
        return self._draw(batch.obs)

    def _draw(self, obs: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        with torch.no_grad():
            return [self._actor(i).sample(self._actor(i)(obs[i]), self.generator)
                    for i in self.members]  # fmt: skip

    def _values(self, g: int, obs: Sequence[torch.Tensor], members: Sequence[int]) -> torch.Tensor:
        """The group's value function on its members' rows, stacked member by member."""
        x = torch.cat([torch.cat([obs[k] for k in self.seen[i]], dim=-1) for i in members])
        return self.critics[g](x).squeeze(-1)

    def _denormalise(self, g: int, v: torch.Tensor) -> torch.Tensor:
        if not self.cfg.value_norm:
            return v
        m = self.returns[g]
        return v * float(m.std[0]) + float(m.mean[0])

    def learn_from(self, t: Transitions, chains: np.ndarray) -> dict[str, float]:
        """One iteration on a batch: `chains[r]` is the row that follows row r in its env's
        episode (-1 where none has arrived or the episode ended)."""
        cfg, dev = self.cfg, self.device
        scale = lr_scale(cfg, self.updates)
        scaled_lrs(((self.actor_opt, cfg.actor_lr), (self.critic_opt, cfg.critic_lr)), scale)
        obs = [torch.as_tensor(o, device=dev) for o in t.obs]
        next_obs = [torch.as_tensor(o, device=dev) for o in t.next_obs]
        metrics: dict[str, float] = {}
        data = []  # per group: its rows, member by member
        for g, members in enumerate(self.groups):
            with torch.no_grad():
                v = self._denormalise(g, self._values(g, obs, members)).cpu().numpy()
                v_next = self._denormalise(g, self._values(g, next_obs, members)).cpu().numpy()
            n = len(t)
            adv = np.concatenate([
                gae(t.rew[i], v[k * n : (k + 1) * n], v_next[k * n : (k + 1) * n], t.term[i],
                    chains, cfg.gamma, cfg.gae_lambda)
                for k, i in enumerate(members)
            ])  # fmt: skip
            ret = adv + v
            explained = 1.0 - float(np.var(ret - v)) / max(float(np.var(ret)), 1e-8)
            if cfg.value_norm:
                self.returns[g].update(ret[:, None].astype(np.float64))
                mean, std = float(self.returns[g].mean[0]), float(self.returns[g].std[0])
            else:
                mean, std = 0.0, 1.0
            with torch.no_grad():
                v_old = self._values(g, obs, members)  # normalised units, as the loss sees it
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            data.append({
                "obs": torch.cat([obs[i] for i in members]),
                "x": torch.cat([torch.cat([obs[k] for k in self.seen[i]], -1) for i in members]),
                "act": torch.as_tensor(np.concatenate([t.act[i] for i in members]), device=dev),
                "logp": torch.as_tensor(np.concatenate([t.logp[i] for i in members]), device=dev),
                "adv": torch.as_tensor(adv, dtype=torch.float32, device=dev),
                "target": torch.as_tensor((ret - mean) / std, dtype=torch.float32, device=dev),
                "v_old": v_old,
            })  # fmt: skip
            label = self.spec.agents[members[0]].name
            metrics[f"{label}/explained_variance"] = explained
            metrics[f"{label}/return_mean"] = float(ret.mean())
        sums: dict[str, list[float]] = {}
        shuffle = torch.Generator().manual_seed(int(self.rng.integers(2**31)))
        for _ in range(cfg.epochs):
            for g, d in enumerate(data):
                label = self.spec.agents[self.groups[g][0]].name
                order = torch.randperm(len(d["adv"]), generator=shuffle)
                for part in torch.chunk(order, cfg.minibatches):
                    for key, value in self._step(g, {k: x[part] for k, x in d.items()}).items():
                        sums.setdefault(f"{label}/{key}", []).append(value)
        self.updates += 1
        return {**metrics, **{k: float(np.mean(v)) for k, v in sums.items()}}

    def _step(self, g: int, d: dict[str, torch.Tensor]) -> dict[str, float]:
        cfg = self.cfg
        actor, critic = self.actors[g], self.critics[g]
        assert isinstance(actor, StochasticActor)
        out = actor(d["obs"])
        logp, entropy = actor.log_prob(out, d["act"]), actor.entropy(out, self.generator)
        policy_loss, stats = clipped_surrogate(logp, d["logp"], d["adv"], cfg.clip)
        loss = policy_loss - cfg.entropy_coef * entropy.mean()
        actor_norm = optimizer_step(self.actor_opt, loss, actor.parameters(), cfg.grad_clip)
        v = critic(d["x"]).squeeze(-1)
        value_loss = value_error(v, d["v_old"], d["target"], cfg.value_clip, cfg.huber_delta)
        critic_norm = optimizer_step(
            self.critic_opt, value_loss, critic.parameters(), cfg.grad_clip
        )
        return {**stats, "policy_loss": policy_loss.item(), "value_loss": value_loss.item(),
                "entropy": entropy.mean().item(), "actor_grad": actor_norm,
                "critic_grad": critic_norm}  # fmt: skip

    def policy_arrays(self) -> Params:
        """One actor per member (shared ones repeated), as workers load them."""
        return arrays_of([self.actors[self.group_of[i]] for i in self.members])

    def state_dict(self) -> dict[str, Any]:
        return {"actors": self.actors.state_dict(), "critics": self.critics.state_dict(),
                "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
                "returns": [m.state() for m in self.returns], "updates": self.updates}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actors.load_state_dict(state["actors"])
        self.critics.load_state_dict(state["critics"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        for m, s in zip(self.returns, state["returns"], strict=True):
            m.load(s)
        self.updates = int(state["updates"])


def gae(
    rew: np.ndarray,
    value: np.ndarray,
    next_value: np.ndarray,
    term: np.ndarray,
    chains: np.ndarray,
    gamma: float,
    lam: float,
) -> np.ndarray:
    """GAE(lambda) advantages (Schulman et al., 2016) of one agent's rows:
    A_t = delta_t + gamma lambda A_{t+1} along each chain, delta_t = r_t + gamma (1 - term_t)
    V(o_{t+1}) - V(o_t). `chains[r]`: the row after r in its episode, or -1 (the chain ends:
    at a termination nothing is bootstrapped, anywhere else V(o_{t+1}) is). Successors always
    come later in the rows, so one backward pass suffices."""
    delta = rew + gamma * (1.0 - term.astype(np.float64)) * next_value - value
    adv = np.zeros(len(rew), np.float64)
    for r in range(len(rew) - 1, -1, -1):
        nxt = chains[r]
        adv[r] = delta[r] + (gamma * lam * adv[nxt] if nxt >= 0 else 0.0)
    return adv


def clipped_surrogate(
    logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, clip: float
) -> tuple[torch.Tensor, dict[str, float]]:
    """-mean(min(r A, clip(r, 1 - clip, 1 + clip) A)), r = exp(logp - logp_old) (clip 0: the
    unclipped -mean(r A)); with the clipped fraction and the approximate KL (Schulman's k3)."""
    log_ratio = (logp - logp_old).clamp(-LOG_RATIO_BOUND, LOG_RATIO_BOUND)
    ratio = log_ratio.exp()
    if clip > 0:
        surrogate = torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv)
        clipped = ((ratio - 1).abs() > clip).float().mean().item()
    else:
        surrogate, clipped = ratio * adv, 0.0
    with torch.no_grad():
        kl = ((ratio - 1) - log_ratio).mean().item()
    return -surrogate.mean(), {"clip_fraction": clipped, "approx_kl": kl}


def value_error(
    v: torch.Tensor, v_old: torch.Tensor, target: torch.Tensor, clip: float, delta: float
) -> torch.Tensor:
    """The value loss: Huber (or with delta 0 squared) error to the target, and with `clip`
    the larger of it and the error of v held within v_old +- clip (PPO's value clipping)."""

    def err(x: torch.Tensor) -> torch.Tensor:
        if delta > 0:
            return F.huber_loss(x, target, reduction="none", delta=delta)
        return (x - target) ** 2

    loss = err(v)
    if clip > 0:
        loss = torch.max(loss, err(v_old + (v - v_old).clamp(-clip, clip)))
    return loss.mean()
