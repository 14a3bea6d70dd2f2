"""Small Markov games shipped with the package, as PettingZoo parallel envs: Littman's soccer
(`marl_zenoh.envs.soccer:parallel_env`) and repeated matrix games
(`marl_zenoh.envs.matrix:matching_pennies`, `:rock_paper_scissors`, `:prisoners_dilemma`).

A config names one as `env.name = "marl_zenoh.envs.soccer:parallel_env"`. A factory whose game
is zero-sum between two sides says so with an attribute `zero_sum`: a function of the agents'
names returning the two sides (tuples of names). The kind minimaxq reads it (`zero_sum_sides`)
to know whom it plays against; another package's env may declare the same.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Sequence
from typing import Any

OWN = "marl_zenoh.envs."
"""This package's games: their modules are this package's code, imported freely."""


def declare_zero_sum(
    sides: Callable[[Sequence[str]], tuple[tuple[str, ...], tuple[str, ...]]],
) -> Callable[[Any], Any]:
    """A decorator for an env factory: its game is zero-sum between the two sides `sides`
    names from the agents' names."""

    def mark(factory: Any) -> Any:
        factory.zero_sum = sides
        return factory

    return mark


def factory_of(env_name: str) -> Any:
    """The factory a "module:factory" env name names, without importing code this process has
    not imported already (a name read from a checkpoint must not run new code), except this
    package's own games. None where it is not at hand."""
    module_name, sep, attr = env_name.partition(":")
    if not sep:
        return None
    module = sys.modules.get(module_name)
    if module is None and module_name.startswith(OWN):
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            return None
    return getattr(module, attr, None) if module is not None else None


def zero_sum_sides(
    env_name: str, agents: Sequence[str]
) -> tuple[tuple[int, ...], tuple[int, ...]] | None:
    """The two sides (agent indices) of a game its factory declares zero-sum, or None."""
    sides = getattr(factory_of(env_name), "zero_sum", None)
    if sides is None:
        return None
    a, b = sides(list(agents))
    index = {name: i for i, name in enumerate(agents)}
    return tuple(index[n] for n in a), tuple(index[n] for n in b)
