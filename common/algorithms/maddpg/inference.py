"""Inferred policies (the paper's section 4.2, algo.infer_policies): member i's approximation
mu_hat_ij of every other agent j its critic sees, learnt from o_j and the a_j replay holds by
maximum likelihood with an entropy bonus; a target copy's mu_hat'_ij(o'_j) is a'_j in i's
critic target."""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import nn

from marl_zenoh.algorithms.base import Batch
from marl_zenoh.algorithms.maddpg.settings import MADDPGConfig
from marl_zenoh.networks import Normalised, mlp, soft_action, straight_through
from marl_zenoh.specs import AgentSpec, EnvSpec

# The inferred Box policies' log-std bounds: on actions in [0, 1], from nearly exact to wider
# than the box.
LOG_STD_MIN, LOG_STD_MAX = -5.0, 0.0
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class InferredPolicy(Normalised):
    """mu_hat_ij: agent j's policy as agent i models it, from j's observation (section 4.2).

    For a categorical agent the logits of its categorical (one per MultiDiscrete component),
    whose log-likelihood of a stored one-hot action is exact. For a Box agent a Gaussian over
    the stored action in [0, 1]: mean sigmoid(m) and a log-std per component, clamped to
    [LOG_STD_MIN, LOG_STD_MAX]; any stored action has a finite density, also at the box's
    edges where a scripted, clipped or human action sits. Its a' for a critic target is, like a
    maddpg actor's, a Gumbel-softmax sample at the loss temperature (categorical; with
    straight_through its one-hot) or for a Box agent the Gaussian's mean.
    """

    def __init__(
        self,
        agent: AgentSpec,
        hidden: int,
        *,
        layer_norm: bool = False,
        obs_norm: bool = False,
        hard: bool = False,
    ):
        super().__init__(agent.obs_dim, obs_norm)
        self.discrete = agent.discrete
        self.parts = list(agent.segments)
        self.segments = agent.segments if len(agent.segments) > 1 else ()  # soft_action's form
        self.hard = hard
        width = agent.act_dim if agent.discrete else 2 * agent.act_dim
        self.net = mlp(agent.obs_dim, width, hidden, layer_norm)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(self.normalise(obs))

    def gaussian(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A Box agent's mean in [0, 1] and clamped log-std."""
        m, log_std = out.chunk(2, dim=-1)
        return torch.sigmoid(m), log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def _log_probs(self, out: torch.Tensor) -> list[torch.Tensor]:
        return [torch.log_softmax(p, dim=-1) for p in torch.split(out, self.parts, dim=-1)]

    def _parts(self, act: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return torch.split(act, self.parts, dim=-1)

    def log_prob(self, out: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """log mu_hat(act | o) per row: summed over components (a density for Box)."""
        if self.discrete:
            pairs = zip(self._parts(act), self._log_probs(out), strict=True)
            return torch.stack([(a * lp).sum(-1) for a, lp in pairs]).sum(0)
        mean, log_std = self.gaussian(out)
        z = (act - mean) / log_std.exp()
        return (-0.5 * z**2 - log_std - HALF_LOG_2PI).sum(-1)

    def entropy(self, out: torch.Tensor) -> torch.Tensor:
        """The entropy of mu_hat(. | o) per row (differential for Box)."""
        if self.discrete:
            return torch.stack([-(lp.exp() * lp).sum(-1) for lp in self._log_probs(out)]).sum(0)
        _, log_std = self.gaussian(out)
        return (log_std + 0.5 + HALF_LOG_2PI).sum(-1)

    def kl(self, out: torch.Tensor, probs: torch.Tensor) -> torch.Tensor:
        """KL(p || mu_hat(. | o)) per row for a categorical agent whose policy's probabilities
        are `probs` (a one-hot for a deterministic one)."""
        pairs = zip(self._parts(probs), self._log_probs(out), strict=True)
        return torch.stack([(torch.xlogy(p, p) - p * lp).sum(-1) for p, lp in pairs]).sum(0)

    def action(
        self, out: torch.Tensor, temperature: float | None, generator: torch.Generator | None
    ) -> torch.Tensor:
        """a' in stored form (see the class)."""
        if not self.discrete:
            return self.gaussian(out)[0]
        soft = soft_action(out, temperature, generator, self.segments)
        return straight_through(soft, self.segments) if self.hard else soft


def as_inferred(modules: nn.ModuleList) -> list[InferredPolicy]:
    out = [m for m in modules if isinstance(m, InferredPolicy)]
    assert len(out) == len(modules), "not a list of inferred policies"
    return out


def pair_label(spec: EnvSpec, i: int, j: int) -> str:
    """The metrics' prefix for member i's approximation of agent j."""
    return f"{spec.agents[i].name}/infer_{spec.agents[j].name}"


def update_inferred(
    batch: Batch,
    infer_of: Mapping[tuple[int, int], InferredPolicy],
    opt: torch.optim.Optimizer,
    cfg: MADDPGConfig,
    spec: EnvSpec,
) -> dict[str, float]:
    """One maximum-likelihood step of every approximation on the latest transitions' (o_j,
    a_j) (algo.infer_window; else the batch's), with the entropy bonus; each network's
    gradient clipped on its own."""
    data = batch.recent if batch.recent is not None else batch
    metrics: dict[str, float] = {}
    losses = []
    for (i, j), net in infer_of.items():
        out = net(data.obs[j])
        log_lik, entropy = net.log_prob(out, data.act[j]).mean(), net.entropy(out).mean()
        losses.append(-log_lik - cfg.infer_entropy * entropy)
        label = pair_label(spec, i, j)
        metrics[f"{label}/log_lik"] = log_lik.item()
        metrics[f"{label}/entropy"] = entropy.item()
    opt.zero_grad(set_to_none=True)
    torch.stack(losses).sum().backward()
    clip = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
    for module in infer_of.values():
        nn.utils.clip_grad_norm_(module.parameters(), clip)
    opt.step()
    return metrics


def inferred_next(
    batch: Batch,
    target_infer_of: Mapping[tuple[int, int], InferredPolicy],
    temperature: float | None,
    generator: torch.Generator | None,
    spec: EnvSpec,
) -> tuple[dict[tuple[int, int], torch.Tensor], dict[str, float]]:
    """a'_j = mu_hat'_ij(o'_j) for every pair, and how far each is from j's policy where
    the learner knows it (batch.next_policy): a categorical agent's "kl", KL(pi_j ||
    mu_hat'_ij), a Box agent's "action_mse" between mu_hat'_ij's mean and j's action."""
    out: dict[tuple[int, int], torch.Tensor] = {}
    metrics: dict[str, float] = {}
    known: dict[int, torch.Tensor] = {}
    with torch.no_grad():
        for (i, j), net in target_infer_of.items():
            raw = net(batch.next_obs[j])
            out[(i, j)] = net.action(raw, temperature, generator)
            if j not in batch.next_policy:
                continue
            if j not in known:
                known[j] = batch.next_policy[j]()
            label = pair_label(spec, i, j)
            if net.discrete:
                metrics[f"{label}/kl"] = net.kl(raw, known[j]).mean().item()
            else:
                mse = ((net.gaussian(raw)[0] - known[j]) ** 2).mean()
                metrics[f"{label}/action_mse"] = mse.item()
    return out, metrics
