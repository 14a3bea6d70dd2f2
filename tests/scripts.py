"""Scripted policies for the tests ('tests.scripts:NAME' in a roster), and one that breaks."""

import numpy as np

CALLS = {"n": 0}


def still(obs: np.ndarray) -> np.ndarray:
    """An MPE mover that never moves (Box(5): no force along x or y)."""
    CALLS["n"] += 1
    return np.zeros(5, np.float32)


def chase_first(obs: np.ndarray) -> np.ndarray:
    """simple_adversary's adversary: straight at the first good agent (obs[4:6] is its
    position relative to the adversary)."""
    dx, dy = float(obs[4]), float(obs[5])
    return np.array([0.0, max(-dx, 0), max(dx, 0), max(-dy, 0), max(dy, 0)], np.float32)


def toward_first(obs: np.ndarray) -> int:
    """simple_adversary's adversary with Discrete(5) moves: along the larger of the first good
    agent's relative x and y (1 -x, 2 +x, 3 -y, 4 +y)."""
    dx, dy = float(obs[4]), float(obs[5])
    if abs(dx) > abs(dy):
        return 2 if dx > 0 else 1
    return 4 if dy > 0 else 3


def bad_action(obs: np.ndarray) -> str:
    return "left"


raise_on_import = None


def noop_box(obs: np.ndarray) -> np.ndarray:
    """Box(5) and wider movers: no force (the first component is MPE's no-op)."""
    return np.eye(5, dtype=np.float32)[0]


def first_discrete(obs: np.ndarray) -> int:
    return 0


def first_multidiscrete(obs: np.ndarray) -> list[int]:
    return [0, 0]
