"""The roster: which agents form which team, and each team's kind and settings.

A team is the unit of acting and learning. Without a roster the run has one team, "all", in
which every agent is of algo.name (MADDPG by default).
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
from dataclasses import dataclass

from marl_zenoh.algorithms import registry
from marl_zenoh.config import AlgoConfig, ConfigError, RunConfig, TeamConfig, team_algo
from marl_zenoh.specs import AgentSpec, EnvSpec

DEFAULT_TEAM = "all"

# The algo keys that fix what a team's weights mean: a checkpoint or a worker must agree on them.
ARCHITECTURE = ("name", "hidden", "box_head", "share_params", "layer_norm", "obs_norm", "ensemble")


def space_kind(agent: AgentSpec) -> str:
    if agent.nvec:
        return "multidiscrete"
    return "discrete" if agent.discrete else "box"


def can_act(kind: registry.Kind, spec: EnvSpec, agent: int) -> bool:
    """Whether a kind can act for this agent: in its space, and for a person (through `marl
    play`) only MPE movement."""
    a = spec.agents[agent]
    if space_kind(a) not in kind.spaces:
        return False
    if not kind.interactive:
        return True
    mpe = ":" not in spec.env
    return mpe and not a.nvec and (a.act_dim == 5 if a.discrete else a.act_dim >= 5)


@dataclass(frozen=True)
class Team:
    name: str
    kind: str
    members: tuple[int, ...]
    """Agent indices in spec order."""
    algo: AlgoConfig
    """[algo] with the team's own settings on top."""
    config: TeamConfig
    """The roster entry (function, checkpoint, source for the non-trainable kinds)."""

    @property
    def trainable(self) -> bool:
        return registry.get(self.kind).trainable

    def describe(self) -> dict[str, object]:
        """What must agree between a learner, its workers and its checkpoints."""
        d: dict[str, object] = {"kind": self.kind, "members": list(self.members)}
        if self.trainable:
            d["arch"] = {k: getattr(self.algo, k) for k in ARCHITECTURE}
        return d


def resolve(cfg: RunConfig, spec: EnvSpec) -> list[Team]:
    """The run's teams in the order of their first agent; every agent in exactly one team.
    Raises ConfigError (one line) for an agent in no team or two, a pattern that matches no
    agent, or a space the team's kind cannot act in."""
    roster = dict(cfg.roster) or {DEFAULT_TEAM: TeamConfig(agents=("*",), kind=cfg.algo.name)}
    owner: dict[int, str] = {}
    members: dict[str, list[int]] = {}
    for name, entry in roster.items():
        members[name] = []
        for pattern in entry.agents:
            hits = [i for i, a in enumerate(spec.agents) if fnmatch.fnmatchcase(a.name, pattern)]
            if not hits:
                raise ConfigError(
                    f"roster.{name}: {pattern!r} matches no agent of {spec.env} "
                    f"(agents: {', '.join(spec.names)})"
                )
            for i in hits:
                if owner.get(i, name) != name:
                    raise ConfigError(
                        f"agent {spec.agents[i].name} is in two teams: {owner[i]} and {name}"
                    )
                owner[i] = name
                if i not in members[name]:
                    members[name].append(i)
    lost = [a.name for i, a in enumerate(spec.agents) if i not in owner]
    if lost:
        raise ConfigError(
            f"agent(s) {', '.join(lost)} of {spec.env} in no team of the roster "
            f"(teams: {', '.join(roster)})"
        )
    teams = []
    for name, entry in roster.items():
        kind = registry.get(entry.kind)
        for i in members[name]:
            if space_kind(spec.agents[i]) not in kind.spaces:
                able = [k.name for k in registry.kinds() if can_act(k, spec, i)]
                raise ConfigError(
                    f"agent {spec.agents[i].name}: kind {entry.kind} (team {name}) cannot act in "
                    f"{spec.agents[i].space_name}; kinds that can: {', '.join(able)}"
                    f"{_discrete_hint(spec, spec.agents[i], kind)}"
                )
        algo = team_algo(cfg, entry)
        teams.append(Team(name, entry.kind, tuple(sorted(members[name])), algo, entry))
    return sorted(teams, key=lambda t: t.members[0])


def _discrete_hint(spec: EnvSpec, agent: AgentSpec, kind: registry.Kind) -> str:
    """How to give a kind of categorical actions only the Discrete form of an mpe2 agent's Box:
    a config's mpe2 scenario has Box actions unless its options say otherwise (specs.make_env),
    where mpe2's own parallel_env() is discrete."""
    mpe2 = ":" not in spec.env or spec.env.startswith("mpe2.")
    if not mpe2 or space_kind(agent) != "box" or "discrete" not in kind.spaces:
        return ""
    return (
        "; mpe2 gives Discrete actions with [env.options] continuous_actions = false "
        "(continuous_actions=False in Python)"
    )


def digest(spec: EnvSpec, teams: list[Team]) -> str:
    """The env spec's fingerprint extended with the roster: weights for another roster (teams,
    kinds, members, architectures) are refused."""
    text = json.dumps(
        {"spec": spec.to_dict(), "teams": {t.name: t.describe() for t in teams}}, sort_keys=True
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]
