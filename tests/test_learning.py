"""A short, real learning check: MADDPG on simple_v3 goes from random to near the oracle.

Levels on the 100 evaluation seeds (summed return, 25 steps): uniform random -36.5, a
hand-written PD controller to the landmark -6.2.
"""

import pytest

from marl_zenoh import config
from marl_zenoh.evaluation import evaluate
from marl_zenoh.learner import learn

pytestmark = pytest.mark.learning

RANDOM, ORACLE = -36.5, -6.2


def test_maddpg_learns_simple() -> None:
    cfg = config.from_dict({
        "env": {"name": "simple_v3"},
        "algo": {"batch_size": 256, "hidden": 64},
        "learner": {"learning_starts": 2000, "samples_per_insert": 20.0},
    })  # fmt: skip
    trained = learn(cfg, 25_000, envs=4)
    first = sum(e.ret for e in trained.episodes[:40]) / 40
    assert first < -25, "the start should look random"
    result = evaluate(trained.policy, cfg.env, trained.core.spec, 100, cfg.eval.seed)
    score = (result["return"] - RANDOM) / (ORACLE - RANDOM)
    assert score > 0.8, f"eval return {result['return']:.2f} (normalised {score:.2f})"
    assert result["reach"] > 0.8
