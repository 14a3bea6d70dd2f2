"""Test builders derived from the transition schema (marl_zenoh.replay.FIELDS) and the roster."""

from __future__ import annotations

from typing import Any

import numpy as np

from marl_zenoh import config
from marl_zenoh.algorithms.maddpg import MADDPG
from marl_zenoh.learner import joint_update
from marl_zenoh.replay import Field, Transitions, build
from marl_zenoh.roster import Team, resolve
from marl_zenoh.specs import AgentSpec, EnvSpec


def random_transitions(n: int, spec: EnvSpec, seed: int = 0, ensemble: int = 1) -> Transitions:
    """n random but well-formed joint transitions: every field of the schema filled with values
    of its kind (soft actions in the simplex, 1-3 step spans, some terminations, sub-policy
    indices below `ensemble`: all 0 by default)."""
    rng = np.random.default_rng(seed)

    def make(f: Field, agent: AgentSpec | None) -> np.ndarray:
        shape = f.shape(n, agent)
        if f.name == "act":
            x = rng.random(shape).astype(np.float32)
            return x / x.sum(axis=1, keepdims=True)
        if f.name == "steps":
            return rng.integers(1, 4, n).astype(np.uint8)
        if f.name == "version":
            return np.zeros(n, np.int64)
        if f.name == "policy_index":
            return (
                rng.integers(0, ensemble, n).astype(np.uint8)
                if ensemble > 1
                else np.zeros(n, np.uint8)
            )
        if f.boolean:
            return rng.random(shape) < (0.2 if f.per_agent else 0.1)
        return rng.normal(size=shape).astype(np.float32)

    return build(spec, make)


def teams(spec: EnvSpec, roster: dict[str, Any] | None = None, **algo: Any) -> list[Team]:
    """The teams of a run on `spec` with these [algo] settings (and roster, if given)."""
    cfg = config.from_dict({"algo": algo, "roster": roster or {}})
    return resolve(cfg, spec)


def maddpg(spec: EnvSpec, seed: int = 0, **algo: Any) -> MADDPG:
    """A maddpg (or algo name=...) learner of every agent of `spec`."""
    return MADDPG(spec, teams(spec, **algo)[0], seed)


def update(learner: Any, sample: Transitions) -> dict[str, float]:
    """One update of a learner that owns every agent."""
    return joint_update([learner], sample)
