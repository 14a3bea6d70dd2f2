"""`marl play`: one person drives one agent with the arrow keys in the mpe2 window while the
others act from a checkpoint or their kinds; prints each episode's per-team returns.

The window is mpe2's own (render_mode "human", pygame). Keys are read from pygame's event
queue between steps: an arrow held down moves the agent that way, none held is a no-op.
Headless (tests, servers), SDL's dummy video driver works the same with posted key events.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from marl_zenoh import checkpoint as ckpt
from marl_zenoh.algorithms.human import HumanPolicy
from marl_zenoh.config import ConfigError, RunConfig, TeamConfig
from marl_zenoh.rollout import EVALUATE, JointPolicy, joint_policy
from marl_zenoh.roster import Team, resolve
from marl_zenoh.services.runtime import StopFlag
from marl_zenoh.specs import EnvSpec, env_spec, flatten_obs, make_env

KEYS = {"left": "K_LEFT", "right": "K_RIGHT", "up": "K_UP", "down": "K_DOWN"}


def with_human(spec: EnvSpec, teams: list[Team], agent: str) -> list[Team]:
    """The run's teams with `agent` taken out of its own into a team "human" of its own."""
    if agent not in spec.names:
        raise ConfigError(f"--human {agent!r}: {spec.env} has agents {', '.join(spec.names)}")
    index = spec.names.index(agent)
    out = []
    for team in teams:
        members = tuple(i for i in team.members if i != index)
        if members:
            out.append(dataclasses.replace(team, members=members))
    human = Team("human", "human", (index,), teams[0].algo, TeamConfig((agent,), "human"))
    return sorted([*out, human], key=lambda t: t.members[0])


def load_others(policy: JointPolicy, path: Path) -> None:
    """Every trainable team's actors from a checkpoint of the same env, agent by agent."""
    state = ckpt.load(path)
    if state["spec"] != policy.spec.to_dict():
        raise ConfigError(f"{path}: a checkpoint for another env than this config's")
    _, _, saved = ckpt.saved_run(path, state)
    per_agent = {}
    for team in saved:
        if team.trainable:
            params = ckpt.policy_arrays(state, team.name)
            per_agent.update({i: (team, p) for i, p in zip(team.members, params, strict=True)})
    arrays = {}
    for name, p in policy.trainable.items():
        for i in p.team.members:
            if i not in per_agent or per_agent[i][0].kind != p.team.kind:
                raise ConfigError(
                    f"{path}: holds no {p.team.kind} actor for {policy.spec.names[i]} "
                    "(was it trained with this roster?)"
                )
        arrays[name] = [per_agent[i][1] for i in p.team.members]
    policy.load(arrays, int(state["counters"]["version"]))


def run(
    cfg: RunConfig,
    agent: str,
    checkpoint: Path | None,
    episodes: int,
    between_steps: Callable[[int, Any], None] | None = None,
) -> dict[str, list[float]]:
    """Play `episodes` episodes; returns each team's return per episode (and prints them).
    `between_steps(step, env)` runs before the keys are read at every step (tests post keys)."""
    import pygame

    stop = StopFlag().install()
    spec = env_spec(cfg.env)
    teams = with_human(spec, resolve(cfg, spec), agent)
    policy = joint_policy(cfg.seed, spec, teams, EVALUATE)
    if checkpoint is not None:
        load_others(policy, checkpoint)
    human = next(p for p in policy.policies if isinstance(p, HumanPolicy))
    env = make_env(
        dataclasses.replace(cfg.env, options={**cfg.env.options, "render_mode": "human"})
    )
    pygame.display.init()  # the keyboard's events need the video system before the first frame
    codes = {getattr(pygame, code): name for name, code in KEYS.items()}
    results: dict[str, list[float]] = {t.name: [] for t in teams}
    print(f"you are {agent}: arrow keys move, none held waits; Esc or closing the window quits",
          flush=True)  # fmt: skip
    step = 0
    try:
        for episode in range(episodes):
            obs, _ = env.reset(seed=cfg.eval.seed + episode)
            returns = np.zeros(spec.n_agents)
            done = False
            while not done and not stop:
                if between_steps is not None:
                    between_steps(step, env)
                for event in pygame.event.get():
                    if event.type == pygame.QUIT or (
                        event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE
                    ):
                        stop.set("the player quit")
                    elif event.type in (pygame.KEYDOWN, pygame.KEYUP) and event.key in codes:
                        held = event.type == pygame.KEYDOWN
                        (human.held.add if held else human.held.discard)(codes[event.key])
                stacked = [flatten_obs(a, obs[a.name])[None] for a in spec.agents]
                actions = policy.act(stacked, explore=False)
                act = {a.name: a.to_env(actions[i][0]) for i, a in enumerate(spec.agents)}
                obs, rew, term, trunc, _ = env.step(act)
                returns += [float(rew[a.name]) for a in spec.agents]
                done = all(term[a.name] or trunc[a.name] for a in spec.agents)
                step += 1
            if not done:
                break
            line = "  ".join(f"{t.name} {returns[list(t.members)].sum():.2f}" for t in teams)
            for t in teams:
                results[t.name].append(float(returns[list(t.members)].sum()))
            print(f"episode {episode + 1}: {line}", flush=True)
    finally:
        env.close()
    return results


def run_cli(cfg: RunConfig, agent: str, checkpoint: str | None, episodes: int) -> int:
    run(cfg, agent, Path(checkpoint) if checkpoint else None, episodes)
    return 0


def key_event(name: str, down: bool) -> Any:
    """A pygame key event for an arrow ("left", ...), as the keyboard would post it."""
    import pygame

    kind = pygame.KEYDOWN if down else pygame.KEYUP
    return pygame.event.Event(kind, key=getattr(pygame, KEYS[name]))
