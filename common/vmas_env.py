"""VMAS scenarios (the MPE tasks and more, simulated in torch) as one batch of envs.

A config names one as `env.name = "vmas:simple_spread"` (the optional extra: `pip install -e
'.[vmas]'`); `env.options` go to `vmas.make_env` (e.g. `n_agents = 3`, `continuous_actions =
false`, `device = "cuda"`; `device` defaults to "cpu"). A worker's `worker.envs` envs are one
VMAS environment of that many envs, stepped as one batch: `VmasEnvs` has VectorEnv's interface
(rollout.py), so acting, the stored action form, transitions and episodes are the same for
every kind. Episodes end by truncation at `env.max_cycles` (VMAS's `max_steps`) or by a
scenario's own termination; a finished env is reset on its own, its real final observation
kept. VMAS's physics, observations and reward scales are its own, not mpe2's: its figures are
not comparable with mpe2's (simple_spread observes 14 numbers per agent in VMAS, 18 in mpe2).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from marl_zenoh.config import EnvConfig
from marl_zenoh.replay import Transitions
from marl_zenoh.specs import AgentSpec, EnvSpec, make_vmas
from marl_zenoh.steps import Episode, transitions_of_step


class VmasEnvs:
    """K envs of one VMAS environment in lockstep: VectorEnv's interface (reset, step, close,
    n, obs), each step one batched torch call."""

    def __init__(self, cfg: EnvConfig, spec: EnvSpec, seeds: list[int], measure: Any = None):
        import torch

        self.torch = torch
        self.spec = spec
        self.measure = None  # the task measures are mpe2's; VMAS reports its own in infos
        self.env = make_vmas(cfg, len(seeds), seeds[0])
        self.device = self.env.device
        self.returns = np.zeros((len(seeds), spec.n_agents))
        self.lengths = np.zeros(len(seeds), np.int64)
        self.obs: list[np.ndarray] = []

    @property
    def n(self) -> int:
        return int(self.env.num_envs)

    def _numpy(self, per_agent: list[Any]) -> list[np.ndarray]:
        return [x.detach().cpu().numpy().astype(np.float32, copy=False) for x in per_agent]

    def _actions(self, agent: AgentSpec, stored: np.ndarray) -> Any:
        if agent.discrete:
            return self.torch.as_tensor(np.argmax(stored, axis=-1), device=self.device)
        if agent.low:
            low, high = np.asarray(agent.low, np.float32), np.asarray(agent.high, np.float32)
            stored = low + stored * (high - low)
        return self.torch.as_tensor(stored, device=self.device)

    def reset(self) -> list[np.ndarray]:
        self.obs = self._numpy(self.env.reset())
        self.returns[:] = 0.0
        self.lengths[:] = 0
        return self.obs

    def step(self, actions: list[np.ndarray]) -> tuple[Transitions, list[Episode]]:
        spec = self.spec
        acts = [self._actions(a, x) for a, x in zip(spec.agents, actions, strict=True)]
        obs, rew, term, trunc, _ = self.env.step(acts)
        next_obs = self._numpy(obs)
        rew_a = np.stack(self._numpy(rew), axis=1)
        term_a = term.detach().cpu().numpy().astype(np.bool_)
        trunc_a = trunc.detach().cpu().numpy().astype(np.bool_) & ~term_a
        self.returns += rew_a
        self.lengths += 1
        t = transitions_of_step(
            spec,
            self.obs,
            actions,
            rew_a,
            next_obs,
            np.repeat(term_a[:, None], spec.n_agents, axis=1),
            trunc_a,
        )
        finished: list[Episode] = []
        ended = np.flatnonzero(term_a | trunc_a)
        for j in ended:
            per_agent = tuple(float(x) for x in self.returns[j])
            finished.append(Episode(int(j), float(sum(per_agent)), int(self.lengths[j]), {},
                                    per_agent))  # fmt: skip
        if len(ended) == self.n:  # lockstep episodes all end at max_cycles: one batched reset
            next_obs = self._numpy(self.env.reset())
        elif len(ended):
            next_obs = [x.copy() for x in next_obs]
            for j in ended:
                first = self._numpy(self.env.reset_at(int(j)))  # every env's, j's new
                for x, row in zip(next_obs, first, strict=True):
                    x[j] = row[j]
        self.returns[ended] = 0.0
        self.lengths[ended] = 0
        self.obs = next_obs
        return t, finished

    def close(self) -> None:
        pass
