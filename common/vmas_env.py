"""VMAS scenarios (the MPE tasks and more, simulated in torch, many envs per call).

A config names one as `env.name = "vmas:simple_spread"` (the optional extra: `pip install -e
'.[vmas]'`); `env.options` go to `vmas.make_env` (e.g. `n_agents = 3`, `continuous_actions =
false`, `device = "cuda"`; `device` defaults to "cpu"). Workers, evaluation and the library
API step `worker.envs` envs as one batch (rollout.VmasEnvs); `VmasParallel` is one env of a
batch as a PettingZoo ParallelEnv, which the EnvSpec, its probe episode, rendering and `marl
play` read. Episodes end by truncation at `env.max_cycles` (VMAS's `max_steps`) or by a
scenario's own termination. VMAS's physics, observations and reward scales are its own, not
mpe2's: its figures are not comparable with mpe2's (simple_spread observes 14 numbers per agent
in VMAS, 18 in mpe2).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
from gymnasium import spaces

from marl_zenoh.config import ConfigError, EnvConfig

VMAS = "vmas:"


def is_vmas(name: str) -> bool:
    return name.startswith(VMAS)


def make_vmas(cfg: EnvConfig, num_envs: int, seed: int) -> Any:
    """The VMAS environment of `num_envs` envs a config names; one-line errors."""
    try:
        import vmas
    except ImportError:
        raise ConfigError(
            "a vmas env needs the vmas extra: pip install -e '.[vmas]' (or pip install vmas)"
        ) from None
    options = dict(cfg.options)
    device = options.pop("device", "cpu")
    try:
        return vmas.make_env(
            cfg.name[len(VMAS) :],
            num_envs=num_envs,
            device=device,
            max_steps=cfg.max_cycles,
            seed=seed,
            terminated_truncated=True,
            **options,
        )
    except Exception as e:  # an unknown scenario or option, a device torch lacks: the user's
        raise ConfigError(
            f"env {cfg.name!r}: vmas could not make it ({type(e).__name__}: {e})"
        ) from None


def gymnasium_space(space: Any) -> Any:
    """A gymnasium space for VMAS's gym one (the EnvSpec reads gymnasium's)."""
    kind = type(space).__name__
    if kind == "Box":
        low, high = np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)
        return spaces.Box(low, high, space.shape)
    if kind == "Discrete":
        return spaces.Discrete(int(space.n))
    if kind == "MultiDiscrete":
        return spaces.MultiDiscrete(np.asarray(space.nvec))
    raise ConfigError(f"vmas space {space} is not one this package acts in")


def world_views(world: Any, envs: Any) -> dict[int, Any]:
    """Env j of a VMAS batch in mpe2's names, for each j in `envs`: an object whose
    `world.agents` and `world.landmarks` carry `state.p_pos`, `size`, `adversary`, `goal_a` and
    `goal_b` (where the scenario has them), so evaluation's task measures read a VMAS env as
    they read an mpe2 one."""
    entities = [*world.agents, *world.landmarks]
    pos = [e.state.pos.detach().cpu().numpy() for e in entities]
    index = {id(e): i for i, e in enumerate(entities)}
    views = {}
    for j in envs:
        made = [
            SimpleNamespace(
                state=SimpleNamespace(p_pos=pos[i][j]),
                size=float(getattr(e.shape, "radius", 0.0)),
                adversary=bool(getattr(e, "adversary", False)),
            )
            for i, e in enumerate(entities)
        ]
        for e, view in zip(entities, made, strict=True):
            # VMAS names a one-goal scenario's target `goal` (adversary, push): mpe2's goal_a.
            targets = (
                getattr(e, "goal_a", None) or getattr(e, "goal", None),
                getattr(e, "goal_b", None),
            )
            view.goal_a, view.goal_b = (None if t is None else made[index[id(t)]] for t in targets)
        agents = made[: len(world.agents)]
        views[int(j)] = SimpleNamespace(
            world=SimpleNamespace(agents=agents, landmarks=made[len(world.agents) :])
        )
    return views


class VmasParallel:
    """One VMAS env (a batch of one) as a PettingZoo ParallelEnv."""

    def __init__(self, cfg: EnvConfig, render_mode: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(
                f"env {cfg.name!r} draws rgb_array frames only (marl eval --render), not "
                f"{render_mode!r}: playing by hand (marl play) needs an mpe2 env"
            )
        import torch

        self.torch = torch
        self.env = make_vmas(cfg, 1, 0)
        self.possible_agents = [a.name for a in self.env.agents]
        self.agents = list(self.possible_agents)
        self.spaces = {
            a.name: (gymnasium_space(o), gymnasium_space(act))
            for a, o, act in zip(
                self.env.agents, self.env.observation_space, self.env.action_space, strict=True
            )
        }
        self.render_mode = render_mode
        self.metadata = {"name": cfg.name, "render_modes": ["rgb_array"], "render_fps": 10}

    def observation_space(self, agent: str) -> Any:
        return self.spaces[agent][0]

    def action_space(self, agent: str) -> Any:
        return self.spaces[agent][1]

    def _obs(self, per_agent: list[Any]) -> dict[str, np.ndarray]:
        return {n: x[0].cpu().numpy() for n, x in zip(self.possible_agents, per_agent, strict=True)}

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        obs = self.env.reset(seed=seed)
        return self._obs(obs), {n: {} for n in self.possible_agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        device = self.env.device
        acts = [self.torch.as_tensor(np.asarray(actions[n])[None], device=device)
                for n in self.possible_agents]  # fmt: skip
        obs, rew, term, trunc, _ = self.env.step(acts)
        names = self.possible_agents
        done = bool(term[0]), bool(trunc[0])
        return (
            self._obs(obs),
            {n: float(r[0]) for n, r in zip(names, rew, strict=True)},
            dict.fromkeys(names, done[0]),
            dict.fromkeys(names, done[1] and not done[0]),
            {n: {} for n in names},
        )

    def render(self) -> Any:
        return self.env.render(mode="rgb_array", env_index=0)

    def close(self) -> None:
        pass
