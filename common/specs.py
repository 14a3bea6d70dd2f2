"""What each agent observes and does, derived from the env once so all processes agree."""

from __future__ import annotations

import hashlib
import importlib
import json
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from common.config import ConfigError, EnvConfig

_MPE_NAME = re.compile(r"^simple(_[a-z]+)*_v\d+$")


@dataclass(frozen=True)
class AgentSpec:
    name: str
    obs_dim: int
    act_dim: int
    discrete: bool
    """True: the env takes an integer in [0, act_dim); False: a Box(0, 1) vector."""


@dataclass(frozen=True)
class EnvSpec:
    env: str
    max_cycles: int
    agents: tuple[AgentSpec, ...]

    @property
    def n_agents(self) -> int:
        return len(self.agents)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.agents)

    def to_dict(self) -> dict[str, Any]:
        return {
            "env": self.env,
            "max_cycles": self.max_cycles,
            "agents": [
                {"name": a.name, "obs_dim": a.obs_dim, "act_dim": a.act_dim, "discrete": a.discrete}
                for a in self.agents
            ],
        }

    def digest(self) -> str:
        """A short fingerprint sent with weights so a worker on another spec refuses them."""
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def make_env(cfg: EnvConfig) -> Any:
    """A PettingZoo ParallelEnv with continuous (Box) or discrete actions."""
    name = cfg.name
    kwargs = dict(cfg.options)
    if ":" in name:
        module_name, factory_name = name.split(":", 1)
        try:
            factory = getattr(importlib.import_module(module_name), factory_name)
        except (ImportError, AttributeError) as e:
            raise ConfigError(f"env.name {name!r}: cannot load {factory_name!r} ({e})") from None
        kwargs.setdefault("max_cycles", cfg.max_cycles)
        return factory(**kwargs)
    if not _MPE_NAME.match(name):
        raise ConfigError(
            f"unknown env {name!r}: use an mpe2 scenario such as simple_speaker_listener_v4, "
            "or 'module:factory' for another PettingZoo parallel env"
        )
    try:
        module = importlib.import_module(f"mpe2.{name}")
    except ImportError:
        raise ConfigError(f"unknown env {name!r}: mpe2 has no scenario by that name") from None
    kwargs.setdefault("continuous_actions", True)
    try:
        return module.parallel_env(max_cycles=cfg.max_cycles, **kwargs)
    except TypeError as e:
        raise ConfigError(f"env.options for {name!r}: {e}") from None


def spec_from_env(env: Any, cfg: EnvConfig) -> EnvSpec:
    agents = []
    for name in env.possible_agents:
        obs_space = env.observation_space(name)
        act_space = env.action_space(name)
        if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
            raise ConfigError(f"agent {name}: observations must be a flat Box, got {obs_space}")
        if isinstance(act_space, spaces.Discrete):
            agents.append(AgentSpec(name, int(obs_space.shape[0]), int(act_space.n), True))
        elif isinstance(act_space, spaces.Box) and len(act_space.shape) == 1:
            if not (np.all(act_space.low == 0.0) and np.all(act_space.high == 1.0)):
                raise ConfigError(
                    f"agent {name}: Box actions must lie in [0, 1] (MPE's action vectors), "
                    f"got {act_space}"
                )
            agents.append(AgentSpec(name, int(obs_space.shape[0]), int(act_space.shape[0]), False))
        else:
            raise ConfigError(f"agent {name}: unsupported action space {act_space}")
    return EnvSpec(cfg.name, cfg.max_cycles, tuple(agents))


def env_spec(cfg: EnvConfig) -> EnvSpec:
    env = make_env(cfg)
    try:
        return spec_from_env(env, cfg)
    finally:
        env.close()
