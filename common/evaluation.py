"""Evaluation of policies without exploration noise on fixed seeds: returns per agent, per team
and summed, and each task's own measures (the paper's, for the competitive scenarios).

Every measure is read from the env's world state: `final` measures at the episode's last
step, `per_step` ones summed over the episode (e.g. predator-prey touches), `ever` ones 1 when
they held at some step of it (e.g. a deception agent touched the target on the way).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from marl_zenoh.config import EnvConfig
from marl_zenoh.rollout import Episode, JointPolicy, VectorEnv, open_envs
from marl_zenoh.specs import EnvSpec
from marl_zenoh.vmas_env import VMAS, is_vmas


def _dist(a: Any, b: Any) -> float:
    return float(np.linalg.norm(a.state.p_pos - b.state.p_pos))


def _touch(a: Any, b: Any) -> bool:
    return _dist(a, b) < a.size + b.size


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


def _sides(env: Any) -> tuple[list[Any], list[Any]]:
    agents = env.world.agents
    return [a for a in agents if not a.adversary], [a for a in agents if a.adversary]


def adversary_measures(env: Any) -> dict[str, float]:
    """Physical deception: good agents' success, some good agent touching the target landmark
    at the end; the adversary's, the adversary touching it."""
    good, bad = _sides(env)
    goal = good[0].goal_a
    return {
        "good_success": float(any(_touch(a, goal) for a in good)),
        "adversary_success": float(any(_touch(a, goal) for a in bad)),
        "good_distance": min(_dist(a, goal) for a in good),
        "adversary_distance": min(_dist(a, goal) for a in bad),
    }


def adversary_ever(env: Any) -> dict[str, float]:
    """Physical deception, at every step: some good agent (or the adversary) on the target.
    Beside the final measures, this tells reaching the target from holding it."""
    good, bad = _sides(env)
    goal = good[0].goal_a
    return {
        "good_reached": float(any(_touch(a, goal) for a in good)),
        "adversary_reached": float(any(_touch(a, goal) for a in bad)),
    }


def push_measures(env: Any) -> dict[str, float]:
    """Keep-away: the good agent's success, touching its target at the end; the adversary's,
    being nearer the target than the good agent (it holds the place)."""
    good, bad = _sides(env)
    goal = good[0].goal_a
    nearest_bad = min(_dist(a, goal) for a in bad)
    return {
        "good_success": float(_touch(good[0], goal)),
        "adversary_success": float(nearest_bad < _dist(good[0], goal)),
        "good_distance": _dist(good[0], goal),
    }


def crypto_measures(env: Any) -> dict[str, float]:
    """Covert communication: Bob's and Eve's reconstruction success, their last message's
    largest component naming the goal colour (a silent listener fails)."""
    world = env.world
    out = {}
    for name, agent in (("bob", world.agents[1]), ("eve", world.agents[0])):
        goal = agent.goal_a.color if agent.goal_a is not None else world.agents[1].goal_a.color
        said = agent.state.c
        ok = bool(np.any(said != 0)) and int(np.argmax(said)) == int(np.argmax(goal))
        out[f"{name}_success"] = float(ok)
    return out


def reference_measures(env: Any) -> dict[str, float]:
    """Each agent wants the other at a landmark: reach is the share of agents whose partner
    touches the landmark it should."""
    agents = env.world.agents
    return {"reach": float(np.mean([_touch(a.goal_a, a.goal_b) for a in agents]))}


def touches(env: Any) -> dict[str, float]:
    """Predator-prey (and world_comm): predator-prey contacts this step."""
    good, bad = _sides(env)
    return {"touches": float(sum(_touch(p, q) for p in bad for q in good))}


@dataclass(frozen=True)
class TaskMeasure:
    final: Callable[[Any], dict[str, float]] | None = None
    per_step: Callable[[Any], dict[str, float]] | None = None
    ever: Callable[[Any], dict[str, float]] | None = None

    def __call__(self, env: Any) -> dict[str, float]:
        return self.final(env) if self.final else {}


TASKS: dict[str, TaskMeasure] = {
    "simple_speaker_listener": TaskMeasure(speaker_listener_measures),
    "simple_spread": TaskMeasure(spread_measures),
    "simple_adversary": TaskMeasure(adversary_measures, ever=adversary_ever),
    "simple_push": TaskMeasure(push_measures),
    "simple_crypto": TaskMeasure(crypto_measures),
    "simple_reference": TaskMeasure(reference_measures),
    "simple_tag": TaskMeasure(per_step=touches),
    "simple_world_comm": TaskMeasure(per_step=touches),
    "simple_v": TaskMeasure(simple_measures),
}


def task_measure(env_name: str) -> TaskMeasure | None:
    """The measures of the scenario an env name names, mpe2's or VMAS's (read through
    vmas_env.world_views). VMAS's crypto keeps its messages otherwise: it has none."""
    if is_vmas(env_name):
        env_name = env_name[len(VMAS) :]
        if env_name.startswith("simple_crypto"):
            return None
        if env_name == "simple":  # mpe2 calls it simple_v3
            return TASKS["simple_v"]
    return next((m for prefix, m in TASKS.items() if env_name.startswith(prefix)), None)


def evaluate(
    policy: JointPolicy, cfg: EnvConfig, spec: EnvSpec, episodes: int, seed: int
) -> dict[str, Any]:
    """Mean returns over `episodes` episodes, episode i on seed + i, without exploration noise:
    summed over agents ("return"), per agent and per team, with the task's measures.

    All episodes run in lockstep, one env each, so the result depends only on the policies.
    """
    venv = open_envs(cfg, spec, [seed + i for i in range(episodes)])
    venv.measure = task_measure(cfg.name)
    if isinstance(venv, VectorEnv) and venv.measure is None:
        # By the scenario's own name, so an mpe2 env made by a 'module:factory' is measured too.
        own = str(getattr(venv.envs[0], "metadata", {}).get("name", ""))
        venv.measure = task_measure(own)
    try:
        venv.reset()
        first: dict[int, Episode] = {}  # the first episode of each env: the one on its seed
        while len(first) < episodes:
            _, finished = venv.step(policy.act(venv.obs, explore=False))
            for e in finished:
                first.setdefault(e.env, e)
    finally:
        venv.close()
    done = list(first.values())
    per_agent = np.array([e.agent_returns for e in done])  # [episodes, agents]
    result: dict[str, Any] = {
        "episodes": episodes,
        "return": float(np.mean([e.ret for e in done])),
        "return_std": float(np.std([e.ret for e in done])),
        "agents": {a.name: float(per_agent[:, i].mean()) for i, a in enumerate(spec.agents)},
        "teams": {
            t.name: float(per_agent[:, list(t.members)].sum(axis=1).mean()) for t in policy.teams
        },
        # Spreads over the episodes beside the means above (population std, as return_std).
        "agents_std": {a.name: float(per_agent[:, i].std()) for i, a in enumerate(spec.agents)},
        "teams_std": {
            t.name: float(per_agent[:, list(t.members)].sum(axis=1).std()) for t in policy.teams
        },
    }
    for key in done[0].measures:
        result[key] = float(np.mean([e.measures[key] for e in done]))
    return result
