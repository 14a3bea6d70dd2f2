"""Kind "scripted": a Python function of one observation, returning one action as the env
takes it; the same function for every member, called once per member and env."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from marl_zenoh import consent
from marl_zenoh.algorithms.fixed import FixedPolicy
from marl_zenoh.config import ConfigError
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec


def load_function(path: str, where: str, key: str = "function") -> Callable[[np.ndarray], Any]:
    """'package.module:function' imported, named by `where`.`key` (a scripted team's function,
    an expert); a one-line ConfigError if it does not import."""
    module_name, _, name = path.partition(":")
    if not module_name or not name:
        raise ConfigError(f"{where}: {key} {path!r} must look like 'package.module:function'")
    try:
        fn = getattr(consent.import_named(module_name, path, f"{where}.{key} = {path!r}"), name)
    except consent.CodeRefused:
        raise
    except Exception as e:  # an import runs arbitrary module code: any error is the user's
        raise ConfigError(f"{where}: cannot import {path!r} ({type(e).__name__}: {e})") from None
    if not callable(fn):
        raise ConfigError(f"{where}: {path!r} is not callable")
    return fn


class ScriptedPolicy(FixedPolicy):
    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        self.fn = load_function(team.config.function, f"roster.{team.name}")

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        out = []
        for agent, o in zip(self.agents, obs, strict=True):
            rows = []
            for row in o:
                try:
                    rows.append(agent.from_env(self.fn(row)))
                except ValueError as e:
                    raise RuntimeError(
                        f"scripted team {self.team.name}: {self.team.config.function} returned "
                        f"a bad action: {e}"
                    ) from None
            out.append(np.stack(rows) if rows else np.zeros((0, agent.act_dim), np.float32))
        return out

    def known(self, member: int, action: torch.Tensor) -> Callable[[], torch.Tensor] | None:
        return lambda: action  # deterministic: the action is the policy at o'
