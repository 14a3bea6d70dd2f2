"""marl_zenoh: multi-agent RL (MADDPG and friends) in one process or over a Zenoh bus.

The library API (`from marl_zenoh import MARL, MADDPG, DQN`) lives in marl_zenoh.api and is
imported on first use, so the services importing this package do not pay for it.
"""

from typing import Any

from marl_zenoh.algorithms import registry

_API = ("MARL", "Agent", *(k.api for k in registry.kinds() if k.api))
__all__ = [*_API, "ConfigError"]


def __getattr__(name: str) -> Any:
    if name in _API:
        from marl_zenoh import api

        return getattr(api, name)
    if name == "ConfigError":
        from marl_zenoh.config import ConfigError

        return ConfigError
    raise AttributeError(f"module 'marl_zenoh' has no attribute {name!r}")
