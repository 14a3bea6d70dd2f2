"""Acting: K envs stepped in lockstep with one batched inference per agent per step."""

from __future__ import annotations

import logging
import operator
import zlib
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Union

import numpy as np

from marl_zenoh import wire
from marl_zenoh.algorithms.base import Params, SubPolicies, TeamPolicy
from marl_zenoh.algorithms.kinds import policy_for
from marl_zenoh.config import ConfigError, EnvConfig
from marl_zenoh.exploration import Experts
from marl_zenoh.replay import Field, Transitions, blank, build, concat, select
from marl_zenoh.roster import Team
from marl_zenoh.specs import AgentSpec, EnvSpec, flatten_obs, left_mid_episode, make_env
from marl_zenoh.vmas_env import is_vmas, make_vmas, world_views

log = logging.getLogger("marl")


def team_seed(seed: int, index: int) -> int:
    """The seed of a run's index-th team (the first team keeps the run's own)."""
    return seed + 7919 * index


LOCAL = "local"
"""The rollout of an in-process run (LocalRun), beside its learner."""
EVALUATE = "evaluate"
"""Acting without training: the evaluator, `marl eval`, `marl play`, the library API's policy."""


def acting_seeds(run_seed: int, role: str) -> tuple[int, int]:
    """(own seed, shared seed) of a joint policy acting in `role`: LOCAL, EVALUATE or a worker's
    id. The own seed draws exploration noise and sub-policies; the shared one is what every
    worker of the run has alike (e.g. dqn's parameter noise, the same on all of them). Workers
    get distinct own seeds from their ids; the in-process rollout one apart from the
    learner's."""
    if role == EVALUATE:
        return run_seed, run_seed
    if role == LOCAL:
        return run_seed + 3, run_seed + 3
    return run_seed * 7919 + zlib.crc32(role.encode()) % 100_000, run_seed


def joint_policy(
    run_seed: int, spec: EnvSpec, teams: list[Team], role: str, sub_policy: int | None = None
) -> JointPolicy:
    """Every team's policy for a process acting in `role` (see acting_seeds): the one way
    every role builds it. Its experts (algo.expert) load at once unless it is EVALUATE's."""
    own, shared = acting_seeds(run_seed, role)
    policy = JointPolicy(spec, teams, own, sub_policy=sub_policy, run_seed=shared)
    if role != EVALUATE:
        policy.experts.load()
    return policy


class JointPolicy:
    """Every team's policy, acting together for all agents; weight swaps by version.

    `sub_policy`: teams with policy ensembles (algo.ensemble) act with that sub-policy only;
    None, the default, draws one per agent at every episode's start."""

    def __init__(
        self,
        spec: EnvSpec,
        teams: list[Team],
        seed: int,
        sub_policy: int | None = None,
        run_seed: int | None = None,
    ):
        self.spec = spec
        self.teams = teams
        self.policies: list[TeamPolicy] = [
            policy_for(spec, team, team_seed(seed, j)) for j, team in enumerate(teams)
        ]
        seeds = [team_seed(seed, j) for j in range(len(teams))]
        self.experts = Experts(teams, self.policies, seeds)  # algo.expert, loaded on first use
        if run_seed is not None:  # the seed all of a run's workers share (TeamPolicy)
            for j, policy in enumerate(self.policies):
                policy.shared_seed = team_seed(run_seed, j)
        self.version = -1  # no weights yet
        unfit = wire.weights_unfit(self.shapes())
        if unfit:
            raise ConfigError(f"the actors' weights would not fit one weights message: {unfit}")
        if sub_policy is not None:
            self.fix_sub_policy(sub_policy)

    def fix_sub_policy(self, k: int | None) -> None:
        """Ensemble teams (frozen ones too) act with sub-policy k (None: drawn per episode);
        a one-line ConfigError where a team has fewer. Teams of one policy are unchanged."""
        for policy in self.policies:
            if isinstance(policy, SubPolicies):
                policy.fix_sub_policy(k)

    def recorded(self) -> dict[str, list[np.ndarray | None]]:
        """Per extra field some team recorded at the last `act` (TeamPolicy.recorded), per
        agent the rows it recorded (None for agents of teams that record nothing there)."""
        out: dict[str, list[np.ndarray | None]] = {}
        for team, policy in zip(self.teams, self.policies, strict=True):
            for name, rows in policy.recorded().items():
                per_agent = out.setdefault(name, [None] * self.spec.n_agents)
                for i, r in zip(team.members, rows, strict=True):
                    per_agent[i] = r
        return out

    @property
    def trainable(self) -> dict[str, TeamPolicy]:
        return {t.name: p for t, p in zip(self.teams, self.policies, strict=True) if p.trainable}

    def shapes(self) -> dict[str, list[dict[str, tuple[int, ...]]]]:
        return {name: p.shapes() for name, p in self.trainable.items()}

    def load(self, params: dict[str, Params], version: int) -> None:
        for name, policy in self.trainable.items():
            policy.load(params[name])
        self.version = version

    def act(self, obs: list[np.ndarray], explore: bool) -> list[np.ndarray]:
        """Stored actions [K, act_dim_i] for every agent, from its team's policy or expert."""
        out: list[np.ndarray] = [np.empty(0)] * self.spec.n_agents
        for j, (team, policy) in enumerate(zip(self.teams, self.policies, strict=True)):
            own = [obs[i] for i in team.members]
            actions = self.experts.apply(j, own, policy.act(own, explore), explore)
            for i, a in zip(team.members, actions, strict=True):
                out[i] = a
        return out

    def episodes_ended(self, envs: np.ndarray) -> None:
        for p in self.policies:
            p.episodes_ended(envs)

    def set_progress(self, env_steps: int) -> None:
        for p in self.policies:
            p.set_progress(env_steps)

    def exploration(self) -> dict[str, dict[str, float]]:
        return self.experts.metrics()


def env_seeds(seed: int, worker: str, n: int) -> list[int]:
    """Distinct, reproducible env seeds per (run seed, worker id, env index)."""
    ss = np.random.SeedSequence([seed, zlib.crc32(worker.encode())])
    return [int(s.generate_state(1)[0]) for s in ss.spawn(n)]


@dataclass
class Episode:
    env: int  # index of the env in its VectorEnv
    ret: float  # summed over agents
    length: int
    measures: dict[str, float] = field(default_factory=dict)  # task measures at the end
    agent_returns: tuple[float, ...] = ()  # per agent, spec order


def transitions_of_step(
    spec: EnvSpec,
    obs: list[np.ndarray],
    actions: list[np.ndarray],
    rew: np.ndarray,
    next_obs: list[np.ndarray],
    term: np.ndarray,
    trunc: np.ndarray,
) -> Transitions:
    """One step of K envs as transitions: per agent [K, ...] observations and stored actions,
    rewards and terminations [K, n_agents], truncations [K]; the acting version, span and the
    kinds' extras left blank for Rollout to fill."""
    index = {a.name: i for i, a in enumerate(spec.agents)}
    stepped: dict[str, Any] = {
        "obs": tuple(obs),
        "act": tuple(actions),
        "rew": tuple(rew[:, i] for i in range(spec.n_agents)),
        "next_obs": tuple(next_obs),
        "term": tuple(term[:, i] for i in range(spec.n_agents)),
        "trunc": trunc,
        "env": np.arange(len(trunc), dtype=np.uint16),
    }

    def column(f: Field, agent: AgentSpec | None) -> Any:
        if f.name not in stepped:
            return blank(f, len(trunc), agent)
        value = stepped[f.name]
        return value[index[agent.name]] if agent is not None else value

    return build(spec, column)


Envs = Union["VectorEnv", "VmasEnvs"]  # K envs in lockstep: what Rollout and evaluation step


def open_envs(cfg: EnvConfig, spec: EnvSpec, seeds: list[int], measure: Any = None) -> Envs:
    """K envs in lockstep, one per seed: PettingZoo envs (VectorEnv) or one VMAS batch."""
    if is_vmas(cfg.name):
        return VmasEnvs(cfg, spec, seeds, measure)
    return VectorEnv(cfg, spec, seeds, measure)


class VectorEnv:
    """K PettingZoo parallel envs; finished envs reset at once, the real final obs kept."""

    def __init__(self, cfg: EnvConfig, spec: EnvSpec, seeds: list[int], measure: Any = None):
        """`measure`: a task's measures (evaluation.TaskMeasure): called with the env at an
        episode's end, and its `per_step` and `ever` parts after every step, summed over the
        episode or their largest value in it."""
        self.spec = spec
        self.names = [a.name for a in spec.agents]
        self.name_set = set(self.names)
        # A dict's values in spec order, as a tuple (itemgetter of one key gives the value)
        get = operator.itemgetter(*self.names)
        self.per_agent = get if len(self.names) > 1 else lambda d: (get(d),)
        self.measure = measure
        self.envs = [make_env(cfg) for _ in seeds]
        self.seeds = seeds
        self.returns = np.zeros((len(seeds), spec.n_agents))
        self.lengths = np.zeros(len(seeds), np.int64)
        self.obs: list[np.ndarray] = []
        # Per-episode accumulators of a task measure (e.g. touches over the episode).
        self.running: list[dict[str, float]] = [{} for _ in seeds]
        self.cut_logged = False

    @property
    def n(self) -> int:
        return len(self.envs)

    def reset(self) -> list[np.ndarray]:
        per_env = [env.reset(seed=s)[0] for env, s in zip(self.envs, self.seeds, strict=True)]
        self.obs = self._stack(per_env)
        return self.obs

    def _stack(self, per_env: list[dict[str, Any]]) -> list[np.ndarray]:
        """Per agent, the envs' observations as one float32 array [K, obs_dim]; ConfigError
        naming the env, the agent and both shapes for one that does not fit its space."""
        out = []
        for a in self.spec.agents:
            try:
                x = (
                    np.array([o[a.name] for o in per_env], np.float32).reshape(len(per_env), -1)
                    if a.obs_space is None  # a flat Box (MPE): no flattening to do
                    else np.stack([flatten_obs(a, o[a.name]) for o in per_env]).astype(np.float32)
                )
            except (ValueError, TypeError, IndexError):
                x = None
            if x is None or x.shape[1] != a.obs_dim:
                raise self._misfit(a, per_env)
            out.append(x)
        return out

    def _misfit(self, agent: AgentSpec, per_env: list[dict[str, Any]]) -> ConfigError:
        shapes = sorted({str(np.shape(o[agent.name])) for o in per_env})
        return ConfigError(
            f"env {self.spec.env}: agent {agent.name}'s observation has shape "
            f"{' or '.join(shapes)}, where its observation space "
            f"({self.envs[0].observation_space(agent.name)}) gives {agent.obs_dim} numbers"
        )

    def step(self, actions: list[np.ndarray]) -> tuple[Transitions, list[Episode]]:
        """One step of every env with stored-form actions: the transitions and the episodes
        that finished with it."""
        spec, names = self.spec, self.names
        next_obs, rew, term, trunc = [], [], [], []
        finished: list[Episode] = []
        rows = [agent.to_env_rows(a) for agent, a in zip(spec.agents, actions, strict=True)]
        per_env = [dict(zip(names, acts, strict=True)) for acts in zip(*rows, strict=True)]
        for k, env in enumerate(self.envs):
            o, r, te, tr, _ = env.step(per_env[k])
            if not o.keys() >= self.name_set:
                raise left_mid_episode(spec.env, [n for n in names if n not in o], self.lengths[k])
            if self.measure is not None:
                running = self.running[k]
                if self.measure.per_step is not None:
                    for key, v in self.measure.per_step(env.unwrapped).items():
                        running[key] = running.get(key, 0.0) + v
                if self.measure.ever is not None:
                    for key, v in self.measure.ever(env.unwrapped).items():
                        running[key] = max(running.get(key, 0.0), v)
            next_obs.append(o)
            rew.append(self.per_agent(r))
            term.append(self.per_agent(te))
            trunc.append(all(self.per_agent(tr)))
        rew_a = np.asarray(rew, np.float32)
        term_a = np.asarray(term, np.bool_)
        trunc_a = np.asarray(trunc, np.bool_)
        self.returns += rew_a
        self.lengths += 1
        # An env that ignores max_cycles is cut there, as a truncation: an episode is never
        # longer than the spec says (the learner refuses such batches).
        cut = (self.lengths >= spec.max_cycles) & ~trunc_a & ~term_a.all(axis=1)
        if cut.any():
            trunc_a |= cut
            if not self.cut_logged:
                self.cut_logged = True
                log.warning(
                    "env %s runs episodes past env.max_cycles = %d: each is cut there as a "
                    "truncation (set env.max_cycles to the env's own horizon to keep it)",
                    spec.env,
                    spec.max_cycles,
                )
        done = term_a.all(axis=1) | trunc_a
        stacked = self._stack(next_obs)
        t = transitions_of_step(spec, self.obs, actions, rew_a, stacked, term_a, trunc_a)
        ended = [int(x) for x in np.flatnonzero(done)]
        if ended:  # the next step starts from the reset envs' first observations
            stacked = [x.copy() for x in stacked]
        for j in ended:
            measures = self.measure(self.envs[j].unwrapped) if self.measure else {}
            measures.update(self.running[j])
            self.running[j] = {}
            per_agent = tuple(float(x) for x in self.returns[j])
            finished.append(
                Episode(j, float(sum(per_agent)), int(self.lengths[j]), measures, per_agent)
            )
            self.returns[j] = 0.0
            self.lengths[j] = 0
            first = self._stack([self.envs[j].reset()[0]])
            for x, row in zip(stacked, first, strict=True):
                x[j] = row[0]
        self.obs = stacked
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
            every = idx.size == len(t)  # the usual case: no copies
            first = self.window[-m] if every else select(self.window[-m], idx)
            last = t if every else select(t, idx)
            rew = [np.zeros(idx.size, np.float32) for _ in t.rew]
            for k in range(m):
                for i, r in enumerate(self.window[-m + k].rew):
                    rew[i] += np.float32(self.gamma**k) * (r if every else r[idx])
            ends = {"next_obs": last.next_obs, "term": last.term, "trunc": last.trunc}
            # the rest (obs, act, version, ...) as the first step's; not _replace: Transitions'
            # own __len__ counts rows, which NamedTuple._make would mistake for fields
            fields: dict[str, Any] = {**first._asdict(), **ends, "rew": tuple(rew)}
            parts.append(Transitions(**{**fields, "steps": np.full(idx.size, m, np.uint8)}))
        self.age[done] = 0
        if len(parts) == 1:
            return parts[0]
        return concat(parts) if parts else select(t, slice(0, 0))


class VmasEnvs:
    """K envs of one VMAS environment in lockstep: VectorEnv's interface (reset, step, close,
    n, obs), each step one batched torch call."""

    def __init__(self, cfg: EnvConfig, spec: EnvSpec, seeds: list[int], measure: Any = None):
        import torch

        self.torch = torch
        self.spec = spec
        self.measure = measure  # evaluation.TaskMeasure, read through vmas_env.world_views
        self.running: list[dict[str, float]] = [{} for _ in seeds]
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
        ended = np.flatnonzero(term_a | trunc_a)
        measures = self._measures(ended) if self.measure is not None else {}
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
        for j in ended:
            per_agent = tuple(float(x) for x in self.returns[j])
            finished.append(Episode(int(j), float(sum(per_agent)), int(self.lengths[j]),
                                    measures.get(int(j), {}), per_agent))  # fmt: skip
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

    def _measures(self, ended: np.ndarray) -> dict[int, dict[str, float]]:
        """The task measures after this step: per-step and ever parts folded into each env's
        running ones, and the episodes that ended here with their final measures."""
        m = self.measure
        each = m.per_step is not None or m.ever is not None
        views = world_views(self.env.world, range(self.n) if each else ended)
        for j, view in views.items():
            running = self.running[j]
            for key, v in (m.per_step(view) if m.per_step else {}).items():
                running[key] = running.get(key, 0.0) + v
            for key, v in (m.ever(view) if m.ever else {}).items():
                running[key] = max(running.get(key, 0.0), v)
        out = {}
        for j in ended:
            out[int(j)] = {**m(views[int(j)]), **self.running[j]}
            self.running[j] = {}
        return out

    def close(self) -> None:
        pass


class Rollout:
    """A joint policy acting in a VectorEnv with exploration; yields stamped transitions."""

    def __init__(self, venv: Envs, policy: JointPolicy, n_step: int = 1, gamma: float = 1.0):
        self.venv = venv
        self.policy = policy
        self.fold = NStep(n_step, gamma)
        self.most = venv.n * n_step  # the most transitions one step can yield
        self.steps = 0  # joint transitions produced
        venv.reset()

    def step(self) -> tuple[Transitions, list[Episode]]:
        actions = self.policy.act(self.venv.obs, explore=True)
        extras = self.policy.recorded()  # before episodes_ended draws the next sub-policies
        t, episodes = self.venv.step(actions)
        for name, per_agent in extras.items():
            for column, rows in zip(getattr(t, name), per_agent, strict=True):
                if rows is not None:
                    column[:] = rows
        if episodes:
            ended = np.zeros(self.venv.n, np.bool_)
            ended[[e.env for e in episodes]] = True
            self.policy.episodes_ended(ended)
        t.version[:] = self.policy.version
        t = self.fold.push(t)
        self.steps += len(t)
        return t, episodes
