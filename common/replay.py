"""Joint multi-agent replay: a ring buffer of preallocated numpy arrays.

Each agent has its own observation and action width; one index addresses the same joint
transition in every agent's arrays, so a sample is consistent across agents.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from common.specs import EnvSpec


class Transitions(NamedTuple):
    """n joint transitions; per-agent fields are tuples in spec order."""

    obs: tuple[np.ndarray, ...]  # [n, obs_dim_i] float32
    act: tuple[np.ndarray, ...]  # [n, act_dim_i] float32 (one-hot for discrete agents)
    rew: tuple[np.ndarray, ...]  # [n] float32
    next_obs: tuple[np.ndarray, ...]  # [n, obs_dim_i] float32: the real next obs, never a reset's
    term: tuple[np.ndarray, ...]  # [n] bool: terminated (no bootstrap)
    trunc: np.ndarray  # [n] bool: the episode was cut by the time limit (bootstrap through it)
    version: np.ndarray  # [n] int64: weight version of the policy that chose the action
    steps: np.ndarray  # [n] uint8: env steps the transition spans (n-step returns; 1 plain)

    def __len__(self) -> int:
        return int(self.trunc.shape[0])


def concat(parts: list[Transitions]) -> Transitions:
    def cat(arrays: tuple[np.ndarray, ...]) -> np.ndarray:
        return np.concatenate(arrays, axis=0)

    agents = range(len(parts[0].obs))

    def per_agent(field: str) -> tuple[np.ndarray, ...]:
        return tuple(cat(tuple(getattr(p, field)[i] for p in parts)) for i in agents)

    return Transitions(
        obs=per_agent("obs"),
        act=per_agent("act"),
        rew=per_agent("rew"),
        next_obs=per_agent("next_obs"),
        term=per_agent("term"),
        trunc=cat(tuple(p.trunc for p in parts)),
        version=cat(tuple(p.version for p in parts)),
        steps=cat(tuple(p.steps for p in parts)),
    )


def select(t: Transitions, idx: np.ndarray | slice) -> Transitions:
    """The transitions at `idx` (an index array or a slice)."""
    return Transitions(
        obs=tuple(a[idx] for a in t.obs),
        act=tuple(a[idx] for a in t.act),
        rew=tuple(a[idx] for a in t.rew),
        next_obs=tuple(a[idx] for a in t.next_obs),
        term=tuple(a[idx] for a in t.term),
        trunc=t.trunc[idx],
        version=t.version[idx],
        steps=t.steps[idx],
    )


class JointReplay:
    def __init__(self, spec: EnvSpec, capacity: int):
        self.spec = spec
        self.capacity = capacity
        self.obs = [np.zeros((capacity, a.obs_dim), np.float32) for a in spec.agents]
        self.act = [np.zeros((capacity, a.act_dim), np.float32) for a in spec.agents]
        self.rew = [np.zeros(capacity, np.float32) for _ in spec.agents]
        self.next_obs = [np.zeros((capacity, a.obs_dim), np.float32) for a in spec.agents]
        self.term = [np.zeros(capacity, np.bool_) for _ in spec.agents]
        self.trunc = np.zeros(capacity, np.bool_)
        self.version = np.zeros(capacity, np.int64)
        self.steps = np.ones(capacity, np.uint8)
        self.pos = 0  # next slot to write
        self.size = 0
        self.added = 0  # transitions ever added

    def __len__(self) -> int:
        return self.size

    def add(self, t: Transitions) -> None:
        n = len(t)
        if n > self.capacity:  # only the newest `capacity` survive anyway
            t = select(t, slice(n - self.capacity, n))
            self.added += n - self.capacity
            n = self.capacity
        idx = (self.pos + np.arange(n)) % self.capacity
        for i in range(self.spec.n_agents):
            self.obs[i][idx] = t.obs[i]
            self.act[i][idx] = t.act[i]
            self.rew[i][idx] = t.rew[i]
            self.next_obs[i][idx] = t.next_obs[i]
            self.term[i][idx] = t.term[i]
        self.trunc[idx] = t.trunc
        self.version[idx] = t.version
        self.steps[idx] = t.steps
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.added += n

    def sample_indices(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform indices, shared by all agents."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay")
        return rng.integers(0, self.size, size=n)

    def gather(self, idx: np.ndarray) -> Transitions:
        k = range(self.spec.n_agents)
        return Transitions(
            obs=tuple(self.obs[i][idx] for i in k),
            act=tuple(self.act[i][idx] for i in k),
            rew=tuple(self.rew[i][idx] for i in k),
            next_obs=tuple(self.next_obs[i][idx] for i in k),
            term=tuple(self.term[i][idx] for i in k),
            trunc=self.trunc[idx],
            version=self.version[idx],
            steps=self.steps[idx],
        )

    def sample(self, n: int, rng: np.random.Generator) -> Transitions:
        return self.gather(self.sample_indices(n, rng))

    # Save/restore as a plain .npz (no pickle).
    def save(self, path: Path) -> None:
        arrays: dict[str, np.ndarray] = {
            "trunc": self.trunc[: self.size],
            "version": self.version[: self.size],
            "steps": self.steps[: self.size],
            "meta": np.array([self.pos, self.size, self.added, self.capacity], np.int64),
        }
        for i in range(self.spec.n_agents):
            for name in ("obs", "act", "rew", "next_obs", "term"):
                arrays[f"{name}_{i}"] = getattr(self, name)[i][: self.size]
        np.savez(path, **arrays)  # type: ignore[arg-type]

    def load(self, path: Path) -> None:
        with np.load(path, allow_pickle=False) as data:
            pos, size, added, capacity = (int(x) for x in data["meta"])
            if capacity != self.capacity:
                raise ValueError(
                    f"replay capacity {capacity} in {path} != configured {self.capacity}"
                )
            for i in range(self.spec.n_agents):
                for name in ("obs", "act", "rew", "next_obs", "term"):
                    getattr(self, name)[i][:size] = data[f"{name}_{i}"]
            self.trunc[:size] = data["trunc"]
            self.version[:size] = data["version"]
            # replays saved before n-step returns hold 1-step transitions only
            self.steps[:size] = data.get("steps", 1)
        self.pos, self.size, self.added = pos, size, added
