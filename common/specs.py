"""What each agent observes and does, derived from the env once so all processes agree.

Observations of any Box, Discrete or MultiDiscrete space are flattened to one float vector
(categorical parts one-hot). Actions are stored in one representation every kind shares, the
one centralised critics see: a Box action as its position in the box, each component in [0, 1]
(low + u * (high - low) goes to the env; MPE's boxes are [0, 1], so there it is the action
itself); a Discrete action as a one-hot vector; a MultiDiscrete one as one one-hot per component,
concatenated.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from marl_zenoh import consent
from marl_zenoh.config import ConfigError, EnvConfig
from marl_zenoh.vmas_env import VmasParallel, is_vmas

_MPE_NAME = re.compile(r"^simple(_[a-z]+)*_v\d+$")


@dataclass(frozen=True)
class AgentSpec:
    name: str
    obs_dim: int
    act_dim: int
    """Width of the stored action: the Box's dimension, or the sum of the categorical sizes."""
    discrete: bool
    """True: categorical actions (Discrete, or MultiDiscrete with `nvec`); False: a Box."""
    nvec: tuple[int, ...] = ()
    """MultiDiscrete only: the size of each component (a Discrete action is one component)."""
    low: tuple[float, ...] = ()
    """Box only, where the box is not [0, 1]: its bounds (the env receives low + u (high - low))."""
    high: tuple[float, ...] = ()
    obs_space: dict[str, Any] | None = None
    """Only for observations that are not a flat Box: how to flatten them (see flatten_obs)."""

    @property
    def segments(self) -> tuple[int, ...]:
        """Sizes of the categorical parts of the stored action ((act_dim,) for Discrete)."""
        if not self.discrete:
            return ()
        return self.nvec or (self.act_dim,)

    @property
    def space_name(self) -> str:
        if self.nvec:
            return f"MultiDiscrete({list(self.nvec)})"
        if self.discrete:
            return f"Discrete({self.act_dim})"
        return f"Box({self.act_dim})"

    def to_env(self, stored: np.ndarray) -> Any:
        """What the env receives for one stored action (a row)."""
        return self.to_env_rows(stored[None])[0]

    def to_env_rows(self, stored: np.ndarray) -> list[Any]:
        """What the env receives for each row of stored actions [K, act_dim], in one pass."""
        if self.nvec:
            parts = split_segments(stored, self.nvec)
            picks = np.stack([np.argmax(p, axis=-1) for p in parts], axis=1)
            return list(picks.astype(np.int64))
        if self.discrete:
            return np.argmax(stored, axis=-1).tolist()
        if self.low:
            low, high = np.asarray(self.low, np.float32), np.asarray(self.high, np.float32)
            return list(low + stored * (high - low))
        return list(stored)

    def from_env(self, action: Any) -> np.ndarray:
        """The stored form of an env action (what scripted policies and humans return)."""
        out = np.zeros(self.act_dim, np.float32)
        if self.discrete:
            picks = np.atleast_1d(np.asarray(action, np.int64)).ravel()
            if picks.size != len(self.segments):
                raise ValueError(f"{self.name}: {action!r} is not an action of {self.space_name}")
            start = 0
            for n, k in zip(self.segments, picks, strict=True):
                if not 0 <= k < n:
                    raise ValueError(f"{self.name}: {action!r} outside {self.space_name}")
                out[start + k] = 1.0
                start += n
            return out
        a = np.asarray(action, np.float32).ravel()
        if a.size != self.act_dim:
            raise ValueError(f"{self.name}: action of size {a.size}, expected {self.act_dim}")
        if self.low:
            low, high = np.asarray(self.low, np.float32), np.asarray(self.high, np.float32)
            a = (a - low) / (high - low)
        return np.clip(a, 0.0, 1.0)

    def to_dict(self) -> dict[str, Any]:
        # Keys beyond the first four only where they apply: MPE specs keep their digests.
        d: dict[str, Any] = {
            "name": self.name,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "discrete": self.discrete,
        }
        if self.nvec:
            d["nvec"] = list(self.nvec)
        if self.low:
            d["low"], d["high"] = list(self.low), list(self.high)
        if self.obs_space is not None:
            d["obs_space"] = self.obs_space
        return d


def split_segments(x: np.ndarray, sizes: tuple[int, ...]) -> list[np.ndarray]:
    """The last axis cut into consecutive parts of these sizes."""
    return np.split(x, np.cumsum(sizes)[:-1], axis=-1)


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
            "agents": [a.to_dict() for a in self.agents],
        }

    def digest(self) -> str:
        """A short fingerprint sent with weights so a worker on another spec refuses them."""
        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def make_env(cfg: EnvConfig) -> Any:
    """A PettingZoo ParallelEnv (mpe2 scenarios with Box actions unless options say otherwise)."""
    name = cfg.name
    kwargs = dict(cfg.options)
    if is_vmas(name):  # one env of a VMAS batch, for the spec, rendering and marl play
        return VmasParallel(cfg, kwargs.pop("render_mode", None))
    if ":" in name:
        module_name, factory_name = name.split(":", 1)
        try:
            module = consent.import_named(module_name, name, f"env.name = {name!r}")
            factory = getattr(module, factory_name)
        except consent.CodeRefused:
            raise
        except (ImportError, AttributeError) as e:
            raise ConfigError(f"env.name {name!r}: cannot load {factory_name!r} ({e})") from None
        kwargs.setdefault("max_cycles", cfg.max_cycles)
        try:
            env = factory(**kwargs)
        except Exception as e:  # the factory is the user's code: any failure is theirs to see
            raise ConfigError(
                f"env {name!r}: the factory failed ({type(e).__name__}: {e})"
            ) from None
        if not all(hasattr(env, k) for k in ("possible_agents", "reset", "step", "action_space")):
            raise ConfigError(f"env {name!r}: the factory did not return a PettingZoo ParallelEnv")
        return env
    if not _MPE_NAME.match(name):
        raise ConfigError(
            f"unknown env {name!r}: use an mpe2 scenario such as simple_speaker_listener_v4, "
            "or 'module:factory' for another PettingZoo parallel env"
        )
    try:
        module = importlib.import_module(f"mpe2.{name}")
    except ImportError:
        raise ConfigError(f"unknown env {name!r}: {_other_versions(name)}") from None
    kwargs.setdefault("continuous_actions", True)
    try:
        return module.parallel_env(max_cycles=cfg.max_cycles, **kwargs)
    except TypeError as e:
        raise ConfigError(f"env.options for {name!r}: {e}") from None


def _other_versions(name: str) -> str:
    """What the installed mpe2 has in place of a scenario it lacks, and the mpe2 releases this
    package's configs and results were made on (its declared requirement)."""
    import pkgutil
    from importlib import metadata

    import mpe2

    base = name.rsplit("_v", 1)[0]
    have = sorted(
        m.name for m in pkgutil.iter_modules(mpe2.__path__) if m.name.rsplit("_v", 1)[0] == base
    )
    try:
        version = metadata.version("mpe2")
        wanted = next(
            (r for r in metadata.requires("marl-zenoh") or [] if r.startswith("mpe2")), "mpe2"
        )
    except metadata.PackageNotFoundError:  # pragma: no cover - run from a source tree
        version, wanted = "?", "mpe2"
    if not have:
        return f"mpe2 {version} has no scenario by that name"
    return (
        f"mpe2 {version} has {', '.join(have)} instead; this project's configs and results are "
        f"made for {wanted} (pip install '{wanted}')"
    )


def _obs_layout(name: str, space: Any) -> tuple[int, dict[str, Any] | None]:
    """(flat width, how to flatten) of an observation space; None: a flat Box, as it comes."""
    if isinstance(space, spaces.Box):
        if len(space.shape) == 1:
            return int(space.shape[0]), None
        return int(np.prod(space.shape)), {"box": list(space.shape)}
    if isinstance(space, spaces.Discrete):
        return int(space.n), {"discrete": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.MultiDiscrete) and len(space.nvec.shape) == 1:
        nvec = [int(n) for n in space.nvec]
        return sum(nvec), {"multidiscrete": nvec}
    raise ConfigError(
        f"agent {name}: observations must be Box, Discrete or MultiDiscrete, got {space}"
    )


def flatten_obs(agent: AgentSpec, obs: Any) -> np.ndarray:
    """One observation as the flat float32 vector every network sees."""
    layout = agent.obs_space
    if layout is None:
        return np.asarray(obs, np.float32)
    if "box" in layout:
        return np.asarray(obs, np.float32).ravel()
    out = np.zeros(agent.obs_dim, np.float32)
    if "discrete" in layout:
        out[int(obs) - layout["start"]] = 1.0
        return out
    start = 0
    for n, k in zip(layout["multidiscrete"], np.asarray(obs).ravel(), strict=True):
        out[start + int(k)] = 1.0
        start += n
    return out


def agent_spec(name: str, obs_space: Any, act_space: Any) -> AgentSpec:
    obs_dim, layout = _obs_layout(name, obs_space)
    if isinstance(act_space, spaces.Discrete):
        if act_space.start != 0:
            raise ConfigError(f"agent {name}: Discrete actions must start at 0, got {act_space}")
        return AgentSpec(name, obs_dim, int(act_space.n), True, obs_space=layout)
    if isinstance(act_space, spaces.MultiDiscrete) and len(act_space.nvec.shape) == 1:
        if np.any(getattr(act_space, "start", 0) != 0):
            raise ConfigError(f"agent {name}: MultiDiscrete actions must start at 0")
        nvec = tuple(int(n) for n in act_space.nvec)
        return AgentSpec(name, obs_dim, sum(nvec), True, nvec=nvec, obs_space=layout)
    if isinstance(act_space, spaces.Box) and len(act_space.shape) == 1:
        low, high = act_space.low.astype(np.float64), act_space.high.astype(np.float64)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
            raise ConfigError(f"agent {name}: Box actions need finite bounds, got {act_space}")
        unit = bool(np.all(low == 0.0) and np.all(high == 1.0))
        bounds = ((), ()) if unit else (tuple(low.tolist()), tuple(high.tolist()))
        return AgentSpec(name, obs_dim, int(act_space.shape[0]), False, (), *bounds, layout)
    raise ConfigError(
        f"agent {name}: unsupported action space {act_space} (Box, Discrete or MultiDiscrete)"
    )


def spec_from_env(env: Any, cfg: EnvConfig) -> EnvSpec:
    agents = [
        agent_spec(name, env.observation_space(name), env.action_space(name))
        for name in env.possible_agents
    ]
    return EnvSpec(cfg.name, cfg.max_cycles, tuple(agents))


def left_mid_episode(env: str, gone: list[str], step: int) -> ConfigError:
    return ConfigError(
        f"env {env}: agent(s) {', '.join(gone)} left the episode at step {int(step) + 1}; "
        "every agent must stay until the episode ends (all truncated or terminated together)"
    )


def _probe_episode(env: Any, spec: EnvSpec) -> None:
    """One episode of uniform actions, so an env whose agents leave mid-episode (which the
    joint replay cannot hold) is refused before anything starts, not after minutes."""
    names = set(spec.names)
    env.reset(seed=0)
    for step in range(spec.max_cycles):
        actions = {a.name: env.action_space(a.name).sample() for a in spec.agents}
        obs, _, term, trunc, _ = env.step(actions)
        if not obs.keys() >= names:
            raise left_mid_episode(spec.env, [n for n in spec.names if n not in obs], step)
        if all(term.get(n, False) or trunc.get(n, False) for n in names):
            return


def env_spec(cfg: EnvConfig) -> EnvSpec:
    """The spec of the env `cfg` makes, after one probe episode that checks it fits."""
    env = make_env(cfg)
    try:
        spec = spec_from_env(env, cfg)
        _probe_episode(env, spec)
        return spec
    finally:
        env.close()
