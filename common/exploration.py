"""Exploration processes and their schedules, and algo.expert: a hand-written policy acting
in a team's place while it explores. Schedules are functions of the run's global env step (the
learner's inserted transitions, sent to workers with the weights), so every worker of a run
explores alike however many there are."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from marl_zenoh.algorithms.base import TeamPolicy
from marl_zenoh.algorithms.scripted import load_function
from marl_zenoh.config import AlgoConfig
from marl_zenoh.roster import Team
from marl_zenoh.specs import AgentSpec


def linear(start: float, final: float, steps: int, t: int) -> float:
    """start, moving linearly to final over `steps`, then final (steps 0: start for ever)."""
    if steps <= 0:
        return start
    return start + (final - start) * min(t / steps, 1.0)


def exponential(start: float, final: float, steps: int, t: int) -> float:
    """start * (final / start)^(t / steps): reaches final at `steps`, then stays there."""
    if steps <= 0 or start <= 0 or final <= 0:
        return linear(start, final, steps, t)
    return start * (final / start) ** min(t / steps, 1.0)


def epsilon(cfg: AlgoConfig, t: int) -> float:
    path = exponential if cfg.epsilon_decay == "exponential" else linear
    return path(cfg.epsilon_start, cfg.epsilon_final, cfg.epsilon_decay_steps, t)


def expert_probability(cfg: AlgoConfig, t: int) -> float:
    """The chance that an env's step takes algo.expert's actions (0 without an expert)."""
    if not cfg.expert:
        return 0.0
    path = exponential if cfg.expert_decay == "exponential" else linear
    return path(cfg.expert_start, cfg.expert_final, cfg.expert_decay_steps, t)


def sigma(cfg: AlgoConfig, t: int) -> float:
    return linear(cfg.noise_sigma, cfg.noise_sigma_final, cfg.noise_decay_steps, t)


class OrnsteinUhlenbeck:
    """Temporally correlated noise, one process per env and action component (Uhlenbeck and
    Ornstein, 1930; DDPG's choice, Lillicrap et al., 2016): x <- x + theta (mu - x) + sigma e,
    e ~ N(0, 1), with x set back to mu when an env's episode ends."""

    def __init__(self, envs: int, dim: int, theta: float, mu: float, rng: np.random.Generator):
        self.theta, self.mu, self.rng = theta, mu, rng
        self.x = np.full((envs, dim), mu, np.float64)

    def sample(self, scale: float) -> np.ndarray:
        noise = self.rng.standard_normal(self.x.shape)
        self.x += self.theta * (self.mu - self.x) + scale * noise
        return self.x.astype(np.float32)

    def reset(self, envs: np.ndarray) -> None:
        self.x[envs] = self.mu


def noisy(action: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """An action in [0, 1]^d with noise added, kept inside the box."""
    return np.clip(action + noise, 0.0, 1.0).astype(np.float32)


def categorical_entropy_target(sizes: tuple[int, ...]) -> float:
    """A reachable entropy for categorical policies: 60% of the uniform one, per component."""
    return float(sum(0.6 * math.log(n) for n in sizes))


class Expert:
    """A team's algo.expert while it explores: in each env, with probability
    expert_probability(t) at the run's env step t, every member's action is the function's
    (one observation in, one action out as the env takes it: a scripted team's signature) in
    the stored form, and the team's policy is told (TeamPolicy.substituted). The coins come
    from a generator of their own, so the policy's own draws are those it makes without one."""

    def __init__(
        self, fn: Callable[[np.ndarray], Any], agents: Sequence[AgentSpec], cfg: AlgoConfig,
        seed: int, where: str,
    ):  # fmt: skip
        self.fn, self.agents, self.cfg, self.where = fn, list(agents), cfg, where
        self.rng = np.random.default_rng((seed, 1))

    def probability(self, t: int) -> float:
        return expert_probability(self.cfg, t)

    def apply(
        self, policy: TeamPolicy, obs: Sequence[np.ndarray], chosen: list[np.ndarray]
    ) -> list[np.ndarray]:
        """The actions the team takes: `chosen` (its policy's, stored form, per member) with
        the expert's in the envs its coins pick."""
        p = self.probability(policy.env_steps)
        if p <= 0.0 or not obs:
            return chosen
        rows = self.rng.random(len(obs[0])) < p
        if not rows.any():
            return chosen
        taken = [a.copy() for a in chosen]
        for agent, o, a in zip(self.agents, obs, taken, strict=True):
            for k in np.flatnonzero(rows):
                a[k] = self._stored(agent, o[k])
        policy.substituted(obs, chosen, taken, rows)
        return taken

    def _stored(self, agent: AgentSpec, row: np.ndarray) -> np.ndarray:
        try:
            return agent.from_env(self.fn(row))
        except ValueError as e:
            raise RuntimeError(
                f"{self.where}.expert: {self.cfg.expert} returned a bad action: {e}"
            ) from None


def expert_for(team: Team, agents: Sequence[AgentSpec], seed: int) -> Expert | None:
    """The team's Expert, its function imported (with consent: consent.import_named, as a
    scripted team's); None for a team without one or of a kind that never trains (those
    ignore [algo]; config.py refuses an expert in their own roster entry)."""
    if not team.trainable or not team.algo.expert:
        return None
    where = f"roster.{team.name}" if "expert" in team.config.algo else "algo"
    fn = load_function(team.algo.expert, where, "expert")
    return Expert(fn, agents, team.algo, seed, where)


class Experts:
    """The experts of a joint policy's teams (one per team, None for a team without one),
    imported on first use: a process that never explores needs none of them."""

    def __init__(self, teams: Sequence[Team], policies: Sequence[TeamPolicy], seeds: list[int]):
        self.teams, self.policies, self.seeds = list(teams), list(policies), seeds
        self.loaded: list[Expert | None] | None = None

    def load(self) -> list[Expert | None]:
        if self.loaded is None:
            self.loaded = [expert_for(t, p.agents, s) for t, p, s in
                           zip(self.teams, self.policies, self.seeds, strict=True)]  # fmt: skip
        return self.loaded

    def apply(
        self, j: int, obs: Sequence[np.ndarray], chosen: list[np.ndarray], explore: bool
    ) -> list[np.ndarray]:
        """Team j's actions as taken: those its policy `chosen`, and while exploring its
        expert's where the expert's coins say (Expert.apply)."""
        expert = self.load()[j] if explore else None
        return chosen if expert is None else expert.apply(self.policies[j], obs, chosen)

    def metrics(self) -> dict[str, dict[str, float]]:
        """Each team's exploration values (TeamPolicy.exploration), with its expert's
        probability ("expert") where one is loaded."""
        out = {t.name: p.exploration() for t, p in zip(self.teams, self.policies, strict=True)}
        for team, policy, expert in zip(self.teams, self.policies, self.loaded or [], strict=False):
            if expert is not None:
                chance = expert.probability(policy.env_steps)
                out[team.name] = {**out[team.name], "expert": chance}
        return out
