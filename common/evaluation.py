"""Evaluation of actors without exploration noise on fixed seeds, with each task's own measures."""

from __future__ import annotations

from typing import Any

import numpy as np

from common.config import EnvConfig
from common.rollout import Episode, Measure, Policy, VectorEnv, env_actions
from common.specs import EnvSpec


def _dist(a: Any, b: Any) -> float:
    return float(np.linalg.norm(a.state.p_pos - b.state.p_pos))


def speaker_listener_measures(env: Any) -> dict[str, float]:
    """Final listener-goal distance; reach: the listener touches its goal landmark."""
    speaker = env.world.agents[0]
    listener, goal = speaker.goal_a, speaker.goal_b
    d = _dist(listener, goal)
    return {"distance": d, "reach": float(d < listener.size + goal.size)}


def spread_measures(env: Any) -> dict[str, float]:
    """Sum over landmarks of the nearest agent's distance; reach: share of landmarks covered."""
    near = [min(_dist(a, lm) for a in env.world.agents) for lm in env.world.landmarks]
    return {"distance": float(sum(near)), "reach": float(np.mean([d < 0.1 for d in near]))}


def simple_measures(env: Any) -> dict[str, float]:
    agent, landmark = env.world.agents[0], env.world.landmarks[0]
    d = _dist(agent, landmark)
    return {"distance": d, "reach": float(d < agent.size + landmark.size)}


def task_measure(env_name: str) -> Measure | None:
    for prefix, fn in (
        ("simple_speaker_listener", speaker_listener_measures),
        ("simple_spread", spread_measures),
        ("simple_v", simple_measures),
    ):
        if env_name.startswith(prefix):
            return fn
    return None


def evaluate(
    policy: Policy, cfg: EnvConfig, spec: EnvSpec, episodes: int, seed: int
) -> dict[str, Any]:
    """Mean summed return over `episodes` episodes, episode i on seed + i, deterministic actions
    (the head's softmax or sigmoid of the logits, no noise).

    All episodes run in lockstep, one env each, so the result depends only on the weights.
    """
    venv = VectorEnv(cfg, spec, [seed + i for i in range(episodes)], task_measure(cfg.name))
    try:
        venv.reset()
        first: dict[int, Episode] = {}  # the first episode of each env: the one on its seed
        while len(first) < episodes:
            actions = env_actions(spec, policy.act(venv.obs, explore=False))
            _, finished = venv.step(actions)
            for e in finished:
                first.setdefault(e.env, e)
    finally:
        venv.close()
    done = list(first.values())
    result: dict[str, Any] = {
        "episodes": episodes,
        "return": float(np.mean([e.ret for e in done])),
        "return_std": float(np.std([e.ret for e in done])),
    }
    for key in done[0].measures:
        result[key] = float(np.mean([e.measures[key] for e in done]))
    return result
