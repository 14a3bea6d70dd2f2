"""A kind of agent written outside the package: advantage-weighted regression (AWR, Peng et al.,
2019) for Box actions, trained off-policy from the run's replay. docs/writing-a-kind.md walks
through this file.

Each member has a deterministic actor mu(o) = sigmoid(net(o)), which is already the stored
action form ([0, 1] per component), and a value function V(o) with a target copy. One update on
a replay batch:

- V(o) regresses toward y = r + gamma^m (1 - terminated) V'(o'), m the env steps the transition
  spans (algo.n_step);
- the actor regresses toward the replayed action a, each row weighted by
  min(exp((y - V(o)) / beta), MAX_WEIGHT): actions that did better than expected are imitated
  more, and beta sets how much more.

Workers explore with Gaussian noise of algo.noise_sigma (and its schedule) around mu(o).

From a config (every process that reads it imports this module, so the folder holding
examples/ must be on PYTHONPATH: `PYTHONPATH=. marl up ...` from the repository root):

    [roster.speaker]
    agents = "speaker_0"
    kind = "examples.awr_kind:awr"
    beta = 0.5

From Python, `AWR()` below is its class, used like MADDPG(): `python -m examples.awr_kind`
trains an AWR speaker beside a MADDPG listener on speaker-listener and prints the result.
"""

from __future__ import annotations

import argparse
import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from marl_zenoh.algorithms import registry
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
from marl_zenoh.algorithms.training import lr_scale, optimizer_step, scaled_lrs, soft_update
from marl_zenoh.api import Agent
from marl_zenoh.config import AlgoConfig, ConfigError, bounded
from marl_zenoh.exploration import noisy, sigma
from marl_zenoh.networks import mlp
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec

MAX_WEIGHT = 20.0  # AWR's weight clip: one lucky row cannot outweigh the batch


@dataclass(frozen=True)
class AWRConfig(AlgoConfig):
    """config.AlgoConfig (hidden, actor_lr, critic_lr, gamma, tau, noise_sigma, ...) and the key
    awr adds, with its bounds: a config, --set or AWR(beta=...) outside them is refused."""

    beta: float = bounded(1.0, gt=0)
    """Temperature of the advantage weights exp(A / beta): smaller imitates only the best
    actions, larger imitates every replayed action alike."""


def check_supported(spec: EnvSpec, team: Team) -> None:
    """The settings awr does not implement, refused in one line before anything starts."""
    cfg, where = settings(team, AWRConfig), f"team {team.name} (kind awr)"
    if cfg.exploration not in ("", "gaussian"):
        raise ConfigError(f"{where}: awr explores with Gaussian noise; leave algo.exploration "
                          f"empty or 'gaussian', not {cfg.exploration!r}")  # fmt: skip
    if cfg.share_params or cfg.obs_norm:
        raise ConfigError(
            f"{where}: awr neither shares parameters nor normalises observations; set "
            "algo.share_params and algo.obs_norm false"
        )


def actors(spec: EnvSpec, team: Team, cfg: AWRConfig) -> nn.ModuleList:
    """One actor per member; the learner's and the workers' are built alike, so the weights the
    learner hands out (policy_arrays) load into the workers' (TeamPolicy.load)."""
    return nn.ModuleList(mlp(spec.agents[i].obs_dim, spec.agents[i].act_dim, cfg.hidden,
                             cfg.layer_norm) for i in team.members)  # fmt: skip


class AWRPolicy(TeamPolicy):
    """Acting, on workers and the evaluator: mu(o), with Gaussian noise when exploring."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        check_supported(spec, team)
        self.cfg = settings(team, AWRConfig)
        self.networks = actors(spec, team, self.cfg).requires_grad_(False)

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        out = []
        with torch.no_grad():
            for net, o in zip(self.networks, obs, strict=True):
                a = torch.sigmoid(net(torch.as_tensor(o, dtype=torch.float32))).numpy()
                if explore:
                    a = noisy(a, self.rng.normal(0.0, sigma(self.cfg, self.env_steps), a.shape))
                out.append(a.astype(np.float32, copy=False))
        return out

    def exploration(self) -> dict[str, float]:
        return {"noise_sigma": sigma(self.cfg, self.env_steps)}


class AWRLearner(TeamLearner):
    """Training, in the learner: the actors, the value functions and their targets."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device):
        super().__init__(spec, team, seed, device)
        check_supported(spec, team)
        cfg = self.cfg = settings(team, AWRConfig)
        torch.manual_seed(seed)
        self.actors = actors(spec, team, cfg).to(device)
        self.values = nn.ModuleList(mlp(spec.agents[i].obs_dim, 1, cfg.hidden, cfg.layer_norm)
                                    for i in self.members).to(device)  # fmt: skip
        self.target_values = copy.deepcopy(self.values).requires_grad_(False)
        self.actor_opt = adam(self.actors.parameters(), cfg.actor_lr)
        self.value_opt = adam(self.values.parameters(), cfg.critic_lr)

    def _act(self, obs: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        with torch.no_grad():
            return [torch.sigmoid(net(obs[i])) for net, i in zip(self.actors, self.members,
                                                                 strict=True)]  # fmt: skip

    # What the other teams' centralised critics ask of this team: a' on o', and a on o.
    def next_actions(self, batch: Batch) -> list[torch.Tensor]:
        return self._act(batch.next_obs)

    def current_actions(self, batch: Batch) -> list[torch.Tensor]:
        return self._act(batch.obs)

    def update(
        self, batch: Batch, next_actions: Sequence[torch.Tensor], current: CurrentActions
    ) -> dict[str, float]:
        cfg, scale = self.cfg, lr_scale(self.cfg, self.updates)
        scaled_lrs(((self.actor_opt, cfg.actor_lr), (self.value_opt, cfg.critic_lr)), scale)
        discount = cfg.gamma**batch.steps
        value_loss = actor_loss = torch.zeros((), device=self.device)
        weights = []
        for m, i in enumerate(self.members):
            with torch.no_grad():
                v_next = self.target_values[m](batch.next_obs[i]).squeeze(-1)
                y = batch.rew[i] + discount * (1.0 - batch.term[i]) * v_next
            v = self.values[m](batch.obs[i]).squeeze(-1)
            advantage = ((y - v.detach()) / cfg.beta).clamp(max=math.log(MAX_WEIGHT))
            weight = torch.exp(advantage)
            error = ((torch.sigmoid(self.actors[m](batch.obs[i])) - batch.act[i]) ** 2).sum(-1)
            value_loss = value_loss + ((v - y) ** 2).mean()
            actor_loss = actor_loss + (weight * error).mean()
            weights.append(weight.mean())
        optimizer_step(self.value_opt, value_loss, self.values.parameters(), cfg.grad_clip)
        optimizer_step(self.actor_opt, actor_loss, self.actors.parameters(), cfg.grad_clip)
        soft_update(self.target_values, self.values, cfg.tau)
        self.updates += 1
        return {"value_loss": value_loss.item(), "actor_loss": actor_loss.item(),
                "weight": torch.stack(weights).mean().item()}  # fmt: skip

    def policy_arrays(self) -> Params:
        return arrays_of(list(self.actors))

    def state_dict(self) -> dict[str, Any]:
        return {"actors": self.actors.state_dict(), "values": self.values.state_dict(),
                "target_values": self.target_values.state_dict(),
                "actor_opt": self.actor_opt.state_dict(), "value_opt": self.value_opt.state_dict(),
                "updates": self.updates}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("actors", "values", "target_values", "actor_opt", "value_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.updates = int(state["updates"])


# The classes by their import path, so that every process imports the same ones: a run started
# as `python -m examples.awr_kind` runs this file as __main__, and imports it again by this name.
HERE = "examples.awr_kind"
registry.register(registry.Kind(
    "awr", f"{HERE}:AWRPolicy", f"{HERE}:AWRLearner", trainable=True, spaces=("box",),
    summary="Advantage-weighted regression (Peng et al., 2019) for Box actions, off-policy.",
    config=f"{HERE}:AWRConfig",
))  # fmt: skip


class AWR(Agent):
    """Advantage-weighted regression for Box actions, as MARL(agents={...: AWR(beta=0.5)})."""

    kind = f"{HERE}:awr"


def main() -> None:
    import mpe2.simple_speaker_listener_v4 as sl

    from marl_zenoh import MADDPG, MARL

    ap = argparse.ArgumentParser(description="An AWR speaker beside a MADDPG listener.")
    ap.add_argument("--timesteps", type=int, default=200_000)
    ap.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    a = ap.parse_args()
    system = MARL(
        sl.parallel_env(continuous_actions=True),
        agents={"speaker_0": AWR(beta=0.5), "listener_0": MADDPG()},
        seed=0,
        learner={"learning_starts": min(25_600, a.timesteps // 2)},
    )
    system.learn(total_timesteps=a.timesteps)
    result = system.test(episodes=a.episodes)
    print(f"return {result['return']:.2f}, listener on its goal in {result['reach']:.0%}")


if __name__ == "__main__":
    main()
