"""The kinds that never train: random, scripted, frozen and human. They act on workers and send
their transitions like any agent; in the learner they only answer for their next actions a',
which the centralised critics of the trainable teams need."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from marl_zenoh.algorithms.base import Batch, TeamLearner, TeamPolicy, uniform_actions
from marl_zenoh.config import ConfigError
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec


class RandomPolicy(TeamPolicy):
    """Uniform over each member's action space, explore or not."""

    trainable = False

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        return [uniform_actions(a, len(o), self.rng) for a, o in zip(self.agents, obs, strict=True)]


def load_function(path: str, where: str) -> Callable[[np.ndarray], Any]:
    """'package.module:function' imported; a one-line ConfigError if it does not import."""
    module_name, _, name = path.partition(":")
    if not module_name or not name:
        raise ConfigError(f"{where}: function {path!r} must look like 'package.module:function'")
    try:
        fn = getattr(importlib.import_module(module_name), name)
    except Exception as e:  # an import runs arbitrary module code: any error is the user's
        raise ConfigError(f"{where}: cannot import {path!r} ({type(e).__name__}: {e})") from None
    if not callable(fn):
        raise ConfigError(f"{where}: {path!r} is not callable")
    return fn


class ScriptedPolicy(TeamPolicy):
    """A Python function of one observation, returning one action as the env takes it; the
    same function for every member, called once per member and env."""

    trainable = False

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        self.fn = load_function(team.config.function, f"roster.{team.name}")

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        out = []
        for agent, o in zip(self.agents, obs, strict=True):
            rows = []
            for row in o:
                try:
                    rows.append(agent.from_env(self.fn(row)))
                except ValueError as e:
                    raise RuntimeError(
                        f"scripted team {self.team.name}: {self.team.config.function} returned "
                        f"a bad action: {e}"
                    ) from None
            out.append(np.stack(rows) if rows else np.zeros((0, agent.act_dim), np.float32))
        return out


class FrozenPolicy(TeamPolicy):
    """Each member plays an actor from a checkpoint of this project, without noise: by default
    the checkpoint's agent of the same name, or the one `source` names. A policy ensemble's
    sub-policy is drawn per episode as in training (or fixed with fix_sub_policy)."""

    trainable = False

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        from marl_zenoh.checkpoint import frozen_policy  # the checkpoint module builds policies

        where = f"roster.{team.name}"
        self.players = [
            frozen_policy(team.config.checkpoint, team.config.source or agent.name, agent, where,
                          seed + p)
            for p, agent in enumerate(self.agents)
        ]  # fmt: skip

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        return [player.act([o], explore=False)[0] for player, o in zip(self.players, obs,
                                                                        strict=True)]  # fmt: skip

    def episodes_ended(self, envs: np.ndarray) -> None:
        for player in self.players:
            player.episodes_ended(envs)

    def sub_policies(self) -> list[np.ndarray] | None:
        chosen = [player.sub_policies() for player in self.players]
        if all(c is None for c in chosen):
            return None
        rows = next(c[0] for c in chosen if c is not None).shape
        return [c[0] if c is not None else np.zeros(rows, np.uint8) for c in chosen]

    def choose(self, index: Sequence[np.ndarray]) -> None:
        for player, i in zip(self.players, index, strict=True):
            player.choose([i])

    def fix_sub_policy(self, k: int | None) -> None:
        for player in self.players:
            player.fix_sub_policy(k)


# Arrow keys to MPE's movement components: 1 is -x, 2 +x, 3 -y, 4 +y, 0 no-op (the same order
# for Box and Discrete actions in mpe2).
ARROWS = {"left": 1, "right": 2, "down": 3, "up": 4}


class HumanPolicy(TeamPolicy):
    """A person at the keyboard, through `marl play`: the arrow keys held now move the agent
    (no key held: no-op). `held` is set by whoever reads the keyboard."""

    trainable = False

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        for agent in self.agents:
            if agent.nvec or agent.act_dim < 5 or (agent.discrete and agent.act_dim != 5):
                raise ConfigError(
                    f"agent {agent.name}: a human drives MPE movement (Box(5+) or Discrete(5) "
                    f"actions), not {agent.space_name}"
                )
        self.held: set[str] = set()

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        out = []
        for agent, o in zip(self.agents, obs, strict=True):
            a = np.zeros((len(o), agent.act_dim), np.float32)
            pressed = [ARROWS[k] for k in sorted(self.held) if k in ARROWS]
            if agent.discrete:  # one movement: the first key held, or no-op
                a[:, pressed[0] if pressed else 0] = 1.0
            elif pressed:
                a[:, pressed] = 1.0
            else:
                a[:, 0] = 1.0
            out.append(a)
        return out


class FixedLearner(TeamLearner):
    """A team that never trains, in the learner: a' from its own policy (a uniform sample for
    random, the function for scripted, the checkpoint's actor for frozen: with an ensemble the
    sub-policy that acted in the row). A human cannot be asked what they would have done: a'
    is the action they took in the sampled transition, since a held key usually stays held for
    the next step; a team inferring the others' policies (algo.infer_policies) takes its own
    approximation instead.

    For those inferred policies' metrics, Batch.next_policy gets what is known of each
    member's policy at o': a uniform categorical (random, categorical actions), the action
    itself (scripted and frozen act deterministically), nothing for a human or a random Box."""

    trainable = False

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device):
        super().__init__(spec, team, seed, device)
        self.policy: TeamPolicy | None = None
        if team.kind != "human":
            self.policy = policy_class(team.kind)(spec, team, seed)

    def _ask(self, batch: Batch, obs: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        if self.policy is None:
            return [batch.act[i] for i in self.members]
        self.policy.choose([batch.policy_index[i].cpu().numpy() for i in self.members])
        actions = self.policy.act([obs[i].cpu().numpy() for i in self.members], explore=False)
        return [torch.as_tensor(a, device=self.device) for a in actions]

    def next_actions(self, batch: Batch) -> list[torch.Tensor]:
        out = self._ask(batch, batch.next_obs)
        for i, a in zip(self.members, out, strict=True):
            known = self._known(i, a)
            if known is not None:
                batch.next_policy[i] = known
        return out

    def _known(self, agent: int, action: torch.Tensor) -> Callable[[], torch.Tensor] | None:
        spec = self.spec.agents[agent]
        if self.team.kind in ("scripted", "frozen"):
            return lambda: action
        if self.team.kind == "random" and spec.discrete:
            sizes = torch.tensor(spec.segments, device=action.device)
            uniform = torch.repeat_interleave(1.0 / sizes.to(action.dtype), sizes)
            return lambda: uniform.expand_as(action)
        return None

    def current_actions(self, batch: Batch) -> list[torch.Tensor]:
        return self._ask(batch, batch.obs)


def policy_class(kind: str) -> type[TeamPolicy]:
    return {
        "random": RandomPolicy,
        "scripted": ScriptedPolicy,
        "frozen": FrozenPolicy,
        "human": HumanPolicy,
    }[kind]
