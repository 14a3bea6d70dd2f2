"""Acting: K envs stepped in lockstep with one batched inference per agent per step."""

from __future__ import annotations

import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from common.config import AlgoConfig, EnvConfig
from common.networks import as_actors, make_actors
from common.replay import Transitions, concat, select
from common.specs import EnvSpec, make_env


class Policy:
    """The decentralised actors mu_i(o_i) as used for acting, with weight swaps by version."""

    def __init__(self, spec: EnvSpec, algo: AlgoConfig, seed: int):
        self.spec = spec
        self.temperature = algo.temperature
        arch = {"layer_norm": algo.layer_norm, "obs_norm": algo.obs_norm}
        actors = make_actors(spec, algo.hidden, algo.box_head, None, **arch)
        self.actors = actors.requires_grad_(False)
        self.heads = as_actors(self.actors)  # the same modules, typed; weights load in place
        self.generator = torch.Generator()
        self.generator.manual_seed(seed)
        self.version = -1  # no weights yet

    def shapes(self) -> list[dict[str, tuple[int, ...]]]:
        return [{k: tuple(v.shape) for k, v in a.state_dict().items()} for a in self.actors]

    def load(self, arrays: list[dict[str, np.ndarray]], version: int) -> None:
        for actor, params in zip(self.actors, arrays, strict=True):
            actor.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in params.items()})
        self.version = version

    def act(self, obs: list[np.ndarray], explore: bool) -> list[np.ndarray]:
        """Soft actions [K, act_dim_i]: samples at the temperature, or without noise the
        deterministic softmax(logits) or sigmoid(logits)."""
        out = []
        with torch.no_grad():
            for actor, o in zip(self.heads, obs, strict=True):
                temperature = self.temperature if explore else None
                a = actor.action(actor(torch.from_numpy(o)), temperature, self.generator)
                out.append(a.numpy())
        return out


def env_actions(spec: EnvSpec, soft: list[np.ndarray]) -> list[np.ndarray]:
    """What the env receives and replay stores. Box agents take the soft vector; discrete ones an
    index: argmax of a Gumbel-perturbed softmax is an exact categorical sample, and the one-hot
    of what was executed is what the critic sees."""
    stored = []
    for agent, a in zip(spec.agents, soft, strict=True):
        if agent.discrete:
            stored.append(np.eye(agent.act_dim, dtype=np.float32)[np.argmax(a, axis=-1)])
        else:
            stored.append(a.astype(np.float32, copy=False))
    return stored


def env_seeds(seed: int, worker: str, n: int) -> list[int]:
    """Distinct, reproducible env seeds per (run seed, worker id, env index)."""
    ss = np.random.SeedSequence([seed, zlib.crc32(worker.encode())])
    return [int(s.generate_state(1)[0]) for s in ss.spawn(n)]


Measure = Callable[[Any], dict[str, float]]


@dataclass
class Episode:
    env: int  # index of the env in its VectorEnv
    ret: float  # summed over agents
    length: int
    measures: dict[str, float] = field(default_factory=dict)  # task measures at the last step


class VectorEnv:
    """K PettingZoo parallel envs; finished envs reset at once, the real final obs kept."""

    def __init__(
        self, cfg: EnvConfig, spec: EnvSpec, seeds: list[int], measure: Measure | None = None
    ):
        self.spec = spec
        self.measure = measure
        self.envs = [make_env(cfg) for _ in seeds]
        self.seeds = seeds
        self.returns = np.zeros(len(seeds))
        self.lengths = np.zeros(len(seeds), np.int64)
        self.obs: list[np.ndarray] = []

    @property
    def n(self) -> int:
        return len(self.envs)

    def reset(self) -> list[np.ndarray]:
        per_env = [env.reset(seed=s)[0] for env, s in zip(self.envs, self.seeds, strict=True)]
        self.obs = self._stack(per_env)
        return self.obs

    def _stack(self, per_env: list[dict[str, Any]]) -> list[np.ndarray]:
        return [
            np.stack([np.asarray(o[a.name], np.float32) for o in per_env]) for a in self.spec.agents
        ]

    def step(self, actions: list[np.ndarray]) -> tuple[Transitions, list[Episode]]:
        """One step of every env: the transitions and the episodes that finished with it."""
        spec = self.spec
        next_obs, rew, term, trunc = [], [], [], []
        finished: list[Episode] = []
        for k, env in enumerate(self.envs):
            act = {}
            for i, agent in enumerate(spec.agents):
                a = actions[i][k]
                act[agent.name] = int(np.argmax(a)) if agent.discrete else a
            o, r, te, tr, _ = env.step(act)
            missing = [a.name for a in spec.agents if a.name not in o]
            if missing:
                raise RuntimeError(
                    f"env {spec.env}: agents {missing} left mid-episode; only envs whose agents "
                    "all stay until the episode ends are supported"
                )
            next_obs.append(o)
            rew.append([float(r[a.name]) for a in spec.agents])
            term.append([bool(te[a.name]) for a in spec.agents])
            trunc.append(all(bool(tr[a.name]) for a in spec.agents))
        rew_a = np.asarray(rew, np.float32)
        term_a = np.asarray(term, np.bool_)
        trunc_a = np.asarray(trunc, np.bool_)
        done = term_a.all(axis=1) | trunc_a
        self.returns += rew_a.sum(axis=1)
        self.lengths += 1
        t = Transitions(
            obs=tuple(self.obs),
            act=tuple(actions),
            rew=tuple(rew_a[:, i] for i in range(spec.n_agents)),
            next_obs=tuple(self._stack(next_obs)),
            term=tuple(term_a[:, i] for i in range(spec.n_agents)),
            trunc=trunc_a,
            version=np.zeros(self.n, np.int64),
            steps=np.ones(self.n, np.uint8),
        )
        new_obs = list(next_obs)
        for j in (int(x) for x in np.flatnonzero(done)):
            measures = self.measure(self.envs[j].unwrapped) if self.measure else {}
            finished.append(Episode(j, float(self.returns[j]), int(self.lengths[j]), measures))
            self.returns[j] = 0.0
            self.lengths[j] = 0
            new_obs[j] = self.envs[j].reset()[0]
        self.obs = self._stack(new_obs)
        return t, finished

    def close(self) -> None:
        for env in self.envs:
            env.close()


class NStep:
    """Folds the 1-step transitions of K lockstep envs into n-step ones.

    The transition of step t becomes (o_t, a_t, sum_k gamma^k r_{t+k}, o_{t+m}, the end's
    termination, steps = m) with m = n, or fewer where the episode ends first; it comes out m
    steps later, exactly once.
    """

    def __init__(self, n: int, gamma: float):
        self.n, self.gamma = n, gamma
        self.window: deque[Transitions] = deque(maxlen=n)  # the last n steps, oldest first
        self.age = np.zeros(0, np.int64)  # per env: steps of its current episode, capped at n

    def push(self, t: Transitions) -> Transitions:
        if self.n == 1:
            return t
        if len(self.age) != len(t):
            self.age = np.zeros(len(t), np.int64)
        self.window.append(t)
        self.age = np.minimum(self.age + 1, self.n)
        done = np.all(t.term, axis=0) | t.trunc
        parts = []
        for m in range(1, len(self.window) + 1):  # the transitions that began m steps back
            idx = np.flatnonzero((m <= self.age) & ((m == self.n) | done))
            if not idx.size:
                continue
            first = self.window[-m]
            rew = [np.zeros(idx.size, np.float32) for _ in t.rew]
            for k in range(m):
                for i, r in enumerate(self.window[-m + k].rew):
                    rew[i] += np.float32(self.gamma**k) * r[idx]
            parts.append(
                Transitions(
                    obs=tuple(o[idx] for o in first.obs),
                    act=tuple(a[idx] for a in first.act),
                    rew=tuple(rew),
                    next_obs=tuple(o[idx] for o in t.next_obs),
                    term=tuple(x[idx] for x in t.term),
                    trunc=t.trunc[idx],
                    version=first.version[idx],
                    steps=np.full(idx.size, m, np.uint8),
                )
            )
        self.age[done] = 0
        return concat(parts) if parts else select(t, slice(0, 0))


class Rollout:
    """A policy acting in a VectorEnv with exploration; yields stamped transitions."""

    def __init__(self, venv: VectorEnv, policy: Policy, n_step: int = 1, gamma: float = 1.0):
        self.venv = venv
        self.policy = policy
        self.fold = NStep(n_step, gamma)
        self.most = venv.n * n_step  # the most transitions one step can yield
        self.steps = 0  # joint transitions produced
        venv.reset()

    def step(self) -> tuple[Transitions, list[Episode]]:
        soft = self.policy.act(self.venv.obs, explore=True)
        actions = env_actions(self.policy.spec, soft)
        t, episodes = self.venv.step(actions)
        t.version[:] = self.policy.version
        t = self.fold.push(t)
        self.steps += len(t)
        return t, episodes
