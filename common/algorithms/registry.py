"""Every kind of agent, registered once: its two classes, what it can act in, what it supports.

A kind is one module (its TeamPolicy and TeamLearner, see base.py) and one `register` line.
The classes are named by "module:Class" and imported on first use, so this module imports no
kind, and every table that lists kinds (config choices, the spaces a roster may give a kind,
the options a team may set, the library API's classes) is read from here.

Kinds of this package are registered at the bottom. Another package's kind registers itself
when its module is imported; a roster names it as "package.module:kind", which imports that
module in every process that reads the config (so a checkpoint naming one is code to run:
consent.py decides whether it may be imported).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from marl_zenoh import consent

SPACES = ("box", "discrete", "multidiscrete")
"""The action spaces a kind can act in: a Box, one categorical, one categorical per part."""
OPTIONS = ("ensemble", "infer_policies")
"""The paper's extensions a kind may support: policy ensembles, inferred policies."""
DATA = ("replay", "rollout")
"""Where a trainable kind learns from: uniform replay (off-policy), or a rollout queue of fresh
transitions used once and dropped (on-policy)."""


class UnknownKind(LookupError):
    """A kind that is not registered (or a 'module:kind' whose module does not register it)."""


@dataclass(frozen=True)
class Kind:
    name: str
    policy: str
    """Its TeamPolicy, as "package.module:Class"."""
    learner: str
    """Its TeamLearner, as "package.module:Class"."""
    trainable: bool
    """Whether it learns (and publishes weights); the others only act and answer for a'."""
    spaces: tuple[str, ...]
    """Of SPACES: the action spaces it can act in."""
    options: tuple[str, ...] = ()
    """Of OPTIONS: what a team of this kind may turn on."""
    extras: tuple[str, ...] = ()
    """Per-agent fields its policy records at acting time beyond the base transition
    (replay.FIELDS): e.g. "policy_index", the sub-policy that acted."""
    api: str = ""
    """Its class in the library API (marl_zenoh.MADDPG, ...); "" for none."""
    summary: str = ""
    """One line on what it is (the API class's docstring)."""
    interactive: bool = False
    """Played by a person through `marl play` (MPE movement only), never by a worker."""
    data: str = "replay"
    """Of DATA: the source its learner trains from (sources.ReplaySource or RolloutSource)."""
    config: str = "marl_zenoh.config:AlgoConfig"
    """Its settings, as "package.module:Class": a frozen dataclass extending config.AlgoConfig
    (the keys every kind reads) with the kind's own keys, their bounds in field metadata."""

    def classes(self) -> tuple[type, type]:
        """(policy class, learner class), imported now."""
        return _load(self.policy), _load(self.learner)

    def config_class(self) -> type:
        """Its settings class, imported now."""
        return _load(self.config) if self.trainable else _load(Kind.config)

    def trains_from_replay(self, algo: Mapping[str, Any]) -> bool:
        """Whether a team of this kind with these [algo] keys trains from replay: `data`, unless
        the kind lets a team choose (a `learn_from` setting, the table kinds')."""
        chooses = {f.name: f for f in fields(self.config_class())}.get("learn_from")
        if not self.trainable or chooses is None:
            return self.trainable and self.data == "replay"
        return algo.get("learn_from", chooses.default) == "replay"


_KINDS: dict[str, Kind] = {}


def register(kind: Kind) -> Kind:
    """Add a kind; a second kind of the same name is an error (two modules would disagree)."""
    unknown = [s for s in kind.spaces if s not in SPACES] + [
        o for o in kind.options if o not in OPTIONS
    ]
    if unknown or not kind.spaces or kind.data not in DATA:
        raise ValueError(
            f"kind {kind.name}: spaces from {SPACES}, options from {OPTIONS}, data from {DATA}"
        )
    old = _KINDS.get(kind.name)
    if old is not None and old != kind:
        raise ValueError(f"kind {kind.name!r} is registered twice, differently")
    _KINDS[kind.name] = kind
    return kind


def get(name: str) -> Kind:
    """The kind of this name; "package.module:kind" imports that module first. UnknownKind
    (one line, naming the known kinds) otherwise."""
    if ":" in name:
        module, _, short = name.partition(":")
        if short in _KINDS and _KINDS[short].policy.startswith(module + ":"):
            return _KINDS[short]  # registered by this process's own import: nothing new runs
        try:
            consent.import_named(module, name, f"kind = {name!r}")
        except consent.CodeRefused:
            raise
        except Exception as e:  # importing runs the module's code: any failure is its own
            why = f"{type(e).__name__}: {e}"
            if (
                isinstance(e, ModuleNotFoundError)
                and e.name
                and (module + ".").startswith(e.name + ".")
            ):
                # The module itself is not on this process's path (not a missing dependency).
                why += "; put the folder that holds it on PYTHONPATH"
            raise UnknownKind(f"{name!r}: cannot import {module} ({why})") from None
        if short not in _KINDS:
            raise UnknownKind(f"{name!r}: {module} registers no kind {short!r}")
        return _KINDS[short]
    if name not in _KINDS:
        raise UnknownKind(f"must be one of {', '.join(_KINDS)}, got {name!r}")
    return _KINDS[name]


def kinds() -> tuple[Kind, ...]:
    """Every registered kind, in registration order."""
    return tuple(_KINDS.values())


def names(trainable: bool | None = None) -> tuple[str, ...]:
    return tuple(k.name for k in _KINDS.values() if trainable is None or k.trainable == trainable)


def _load(path: str) -> Any:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


_ALGO = "marl_zenoh.algorithms"
_MADDPG = (f"{_ALGO}.maddpg:DeterministicActors", f"{_ALGO}.maddpg:MADDPG")
_FIXED = f"{_ALGO}.fixed:FixedLearner"
_MADDPG_CONFIG = f"{_ALGO}.maddpg.settings:MADDPGConfig"
_ENSEMBLE = ("policy_index",)  # the sub-policy that acted, per agent
# fmt: off
register(Kind("maddpg", *_MADDPG, True, SPACES, OPTIONS, _ENSEMBLE, "MADDPG",
              "Decentralised actors, one centralised critic per agent (Lowe et al., 2017).",
              config=_MADDPG_CONFIG))
register(Kind("ddpg", *_MADDPG, True, SPACES, ("ensemble",), _ENSEMBLE, "DDPG",
              "Independent DDPG: each critic sees only its own agent's observation and action.",
              config=_MADDPG_CONFIG))
register(Kind("matd3", *_MADDPG, True, SPACES, OPTIONS, _ENSEMBLE, "MATD3",
              "MADDPG with twin critics, clipped double-Q targets and delayed actor updates.",
              config=_MADDPG_CONFIG))
register(Kind("dqn", f"{_ALGO}.dqn:GreedyQ", f"{_ALGO}.dqn:DQN", True,
              ("discrete", "multidiscrete"), (), (), "DQN",
              "Independent double DQN with a target network, for categorical actions.",
              config=f"{_ALGO}.dqn:DQNConfig"))
register(Kind("sac", f"{_ALGO}.sac:StochasticActors", f"{_ALGO}.sac:SAC", True,
              ("box", "discrete"), (), (), "SAC",
              "Soft actor-critic, temperature tuned automatically; centralised or local critic.",
              config=f"{_ALGO}.sac:SACConfig"))
register(Kind("ippo", f"{_ALGO}.ppo:SampledActors", f"{_ALGO}.ppo:PPO", True, SPACES, (),
              ("logp",), "IPPO", "Independent PPO: clipped surrogate, GAE, a value function of "
              "the agent's own observation.", data="rollout", config=f"{_ALGO}.ppo:PPOConfig"))
register(Kind("mappo", f"{_ALGO}.ppo:SampledActors", f"{_ALGO}.ppo:PPO", True, SPACES, (),
              ("logp",), "MAPPO", "PPO with a centralised value function of every agent's "
              "observation (Yu et al., 2022).", data="rollout", config=f"{_ALGO}.ppo:PPOConfig"))
register(Kind("random", f"{_ALGO}.random:RandomPolicy", _FIXED, False, SPACES, (), (), "Random",
              "Uniform over the agent's action space; never trains."))
register(Kind("scripted", f"{_ALGO}.scripted:ScriptedPolicy", _FIXED, False, SPACES, (), (),
              "Scripted", "A Python function of one observation returning one action."))
register(Kind("frozen", f"{_ALGO}.frozen:FrozenPolicy", _FIXED, False, SPACES, (), _ENSEMBLE,
              "Frozen", "An agent's actor from a checkpoint of this project, never trained."))
register(Kind("human", f"{_ALGO}.human:HumanPolicy", _FIXED, False, ("box", "discrete"),
              summary="A person at the keyboard, through marl play.", interactive=True))
# fmt: on
# The table kinds (tabular.py): Discrete or MultiDiscrete observations, Discrete actions; each
# transition learned from once, in the order it arrived (the rollout queue), unless a team sets
# learn_from = "replay" (measured slower at equal wall time: docs/results.md).
_TABLES = f"{_ALGO}.tabular:TabularConfig"
# fmt: off
register(Kind("qlearning", f"{_ALGO}.qlearning:QTablePolicy", f"{_ALGO}.qlearning:QLearning",
              True, ("discrete",), (), (), "QLearning", "Tabular Q-learning, independent of "
              "the other agents.", data="rollout", config=_TABLES))
register(Kind("minimaxq", f"{_ALGO}.minimaxq:MaximinPolicy", f"{_ALGO}.minimaxq:MinimaxQ", True,
              ("discrete",), (), (), "MinimaxQ", "Minimax-Q (Littman, 1994): Q over both "
              "sides' actions, the maximin policy by linear programming.", data="rollout",
              config=_TABLES))
register(Kind("phc", f"{_ALGO}.phc:HillClimbingPolicy", f"{_ALGO}.phc:PHC", True, ("discrete",),
              (), (), "PHC", "Policy hill-climbing, or WoLF-PHC with wolf=True (Bowling & "
              "Veloso, 2002).", data="rollout", config=f"{_ALGO}.phc:PHCConfig"))
# fmt: on
