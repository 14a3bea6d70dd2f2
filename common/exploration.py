"""Exploration processes and their schedules. Schedules are functions of the run's global env
step (the learner's inserted transitions, sent to workers with the weights), so every worker
of a run explores alike however many there are."""

from __future__ import annotations

import math

import numpy as np

from marl_zenoh.config import AlgoConfig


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
