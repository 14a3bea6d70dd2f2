"""A small PettingZoo ParallelEnv that is not MPE, for the tests: the spaces MPE lacks.

"matcher" sees a target as one-hot parts (a Box) and answers with a MultiDiscrete([3, 2])
action: +1 for each component it matches. "pointer" sees the target's first part as a
Discrete observation and answers in Box([-1, -1], [1, 1]): it is paid -|a - (part - 1, 0)|.
New targets every step; episodes are truncated at max_cycles. Loaded by the processes as
'tests.envs:matching' (the project root is on their path).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv


class Matching(ParallelEnv):  # type: ignore[misc]
    metadata: ClassVar[dict[str, Any]] = {"name": "matching_v0", "render_modes": []}

    def __init__(self, max_cycles: int = 10):
        self.possible_agents = ["matcher_0", "pointer_0"]
        self.agents = list(self.possible_agents)
        self.max_cycles = max_cycles
        self._spaces = {
            "matcher_0": (spaces.Box(0.0, 1.0, (5,), np.float32), spaces.MultiDiscrete([3, 2])),
            "pointer_0": (spaces.Discrete(3), spaces.Box(-1.0, 1.0, (2,), np.float32)),
        }
        self.rng = np.random.default_rng()
        self.target = np.zeros(2, np.int64)
        self.t = 0

    def observation_space(self, agent: str) -> Any:
        return self._spaces[agent][0]

    def action_space(self, agent: str) -> Any:
        return self._spaces[agent][1]

    def _obs(self) -> dict[str, Any]:
        box = np.zeros(5, np.float32)
        box[self.target[0]] = 1.0
        box[3 + self.target[1]] = 1.0
        return {"matcher_0": box, "pointer_0": int(self.target[0])}

    def _draw(self) -> None:
        self.target = np.array([self.rng.integers(3), self.rng.integers(2)])

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.t = 0
        self._draw()
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        pick = np.asarray(actions["matcher_0"]).astype(np.int64)
        point = np.asarray(actions["pointer_0"], np.float64)
        want = np.array([self.target[0] - 1.0, 0.0])
        rewards = {
            "matcher_0": float((pick == self.target).sum()),
            "pointer_0": -float(np.abs(point - want).sum()),
        }
        self.t += 1
        self._draw()
        done = self.t >= self.max_cycles
        trunc = {a: done for a in self.agents}
        return (
            self._obs(),
            rewards,
            {a: False for a in self.agents},
            trunc,
            {a: {} for a in self.agents},
        )

    def close(self) -> None:
        pass


def matching(max_cycles: int = 10) -> Matching:
    return Matching(max_cycles)


class Leaving(Matching):
    """Matching, except that pointer_0 leaves the episode after `leave_at` steps (it is done
    and gone from the dicts, as PettingZoo envs whose agents die do)."""

    def __init__(self, max_cycles: int = 10, leave_at: int = 3):
        super().__init__(max_cycles)
        self.leave_at = leave_at

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        out = super().step(actions)
        if self.t >= self.leave_at:
            self.agents = ["matcher_0"]
            return tuple({k: v for k, v in d.items() if k in self.agents} for d in out)  # type: ignore[return-value]
        return out


def leaving(max_cycles: int = 10) -> Leaving:
    return Leaving(max_cycles)


def speaker_listener(max_cycles: int = 25) -> Any:
    """An mpe2 scenario made by a factory, as a user wraps one."""
    import mpe2.simple_speaker_listener_v4 as sl

    return sl.parallel_env(max_cycles=max_cycles, continuous_actions=False)


class Flaky(Matching):
    """Matching whose matcher sees a NaN at the second step of every 4th episode and, in the
    3rd episode, one finite but huge value (1e20): an env with a bug, as users' envs have."""

    def __init__(self, max_cycles: int = 10):
        super().__init__(max_cycles)
        self.episode = 0

    def reset(self, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        self.episode += 1
        return super().reset(seed, options)

    def _obs(self) -> dict[str, Any]:
        obs = super()._obs()
        if self.t == 2 and self.episode % 4 == 0:
            obs["matcher_0"][0] = np.nan
        if self.t == 1 and self.episode == 3:
            obs["matcher_0"][1] = 1e20
        return obs


def flaky(max_cycles: int = 10) -> Flaky:
    return Flaky(max_cycles)


class OwnHorizon(Matching):
    """Matching with a horizon of its own (15 steps) whatever max_cycles says, as envs not
    written for this package have."""

    def __init__(self, max_cycles: int = 10):
        super().__init__(15)


def own_horizon(max_cycles: int = 10) -> OwnHorizon:
    return OwnHorizon(max_cycles)


class Misshapen(Matching):
    """Matching whose matcher sees 6 numbers from the 4th step on, where its space says 5."""

    def _obs(self) -> dict[str, Any]:
        obs = super()._obs()
        if self.t >= 3:
            obs["matcher_0"] = np.zeros(6, np.float32)
        return obs


def misshapen(max_cycles: int = 10) -> Misshapen:
    return Misshapen(max_cycles)
