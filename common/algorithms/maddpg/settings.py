"""The settings of maddpg, ddpg and matd3: config.AlgoConfig and the keys these kinds add."""

from __future__ import annotations

from dataclasses import dataclass

from marl_zenoh.config import AlgoConfig, bounded


@dataclass(frozen=True)
class MADDPGConfig(AlgoConfig):
    """config.AlgoConfig and the keys maddpg, ddpg and matd3 add."""

    logit_reg: float = bounded(1e-3, ge=0)
    """Weight of mean(logits^2) in the actor loss (the reference code's regulariser)."""
    temperature: float = bounded(1.0, gt=0)
    """Temperature of sampled (soft) actions: Gumbel-softmax, or for the sigmoid head its
    two-class analogue, the relaxed Bernoulli sigmoid((logits + logistic noise) / T)."""
    discrete_relaxation: str = bounded("soft", choices=("soft", "straight_through"))
    """Categorical actions in the losses: "soft", Gumbel-softmax samples inside
    the simplex (the paper's code); "straight_through", their one-hot in the forward pass with
    the soft sample's gradient, like the one-hot actions replay stores."""
    gumbel_in_loss: bool = True
    """Sampled actions in the actor loss and critic target (the paper's code); False: the
    deterministic actions evaluation acts with, the noise only for exploration."""
    batch_critics: bool = True
    """Run a team's critics of one shape (and MATD3's twins) as one stack,
    a batched matmul per layer instead of a loop over agents, with the same arithmetic. It
    applies where the team has several critics of one input size and its groups are alike in
    size (unshared centralised critics: always). On the development CPU: 19% more updates/s
    with three 128-unit critics, none with two 256-unit ones (docs/speed.md). False: one
    critic at a time."""
    ou_theta: float = bounded(0.15, ge=0, le=1)
    """exploration = "ou": mean reversion per step, x <- x + theta (mu - x) + sigma N(0, 1),
    the noise reset each episode ..."""
    ou_mu: float = 0.0
    """... toward this long-run mean."""
    infer_entropy: float = bounded(1e-3, ge=0)
    """Weight of the entropy bonus in the inferred policies' loss (the paper's 1e-3)."""
