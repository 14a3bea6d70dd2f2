"""The kinds that never train, in every action space they claim: each answers for its a' in
a centralised critic's update."""

from __future__ import annotations

from pathlib import Path

import mpe2.simple_speaker_listener_v4 as sl
import numpy as np
import pytest

from marl_zenoh import MADDPG, MARL, Random, config
from marl_zenoh.algorithms import registry
from marl_zenoh.learner import LearnerCore, joint_update
from marl_zenoh.specs import AgentSpec, EnvSpec
from tests.helpers import random_transitions

SPACE_OF = {
    "box": AgentSpec("fixed_0", 6, 5, False),
    "discrete": AgentSpec("fixed_0", 6, 5, True),
    "multidiscrete": AgentSpec("fixed_0", 6, 5, True, nvec=(3, 2)),
}
SCRIPT = {
    "box": "tests.scripts:noop_box",
    "discrete": "tests.scripts:first_discrete",
    "multidiscrete": "tests.scripts:first_multidiscrete",
}


def spec_with(space: str) -> EnvSpec:
    return EnvSpec("toy", 25, (SPACE_OF[space], AgentSpec("critic_0", 4, 5, False)))


def run_config(kind: str, space: str, tmp_path: Path) -> config.RunConfig:
    team: dict[str, object] = {"agents": "fixed_0", "kind": kind}
    if kind == "scripted":
        team["function"] = SCRIPT[space]
    if kind == "frozen":  # a checkpoint of MADDPG agents of the same spaces, to play from
        trained = config.from_dict({"algo": {"hidden": 8}})
        path = tmp_path / "frozen.pt"
        LearnerCore(trained, spec_with(space), device="cpu").save(path)
        team["checkpoint"] = str(path)
    roster = {"fixed": team, "learns": {"agents": "critic_0", "kind": "maddpg"}}
    return config.from_dict({"algo": {"hidden": 8, "batch_size": 16}, "roster": roster})


CLAIMS = [(k.name, s) for k in registry.kinds() if not k.trainable for s in k.spaces]


@pytest.mark.parametrize(("kind", "space"), CLAIMS)
def test_every_fixed_kind_answers_in_every_space_it_claims(kind, space, tmp_path) -> None:
    spec = spec_with(space)
    core = LearnerCore(run_config(kind, space, tmp_path), spec, device="cpu")
    metrics = joint_update(core.learners, random_transitions(16, spec))
    assert metrics and all(np.isfinite(v) for v in metrics.values())


def test_random_with_categorical_actions_trains_beside_maddpg() -> None:
    """The newcomer's first try: a random speaker with Discrete actions, a MADDPG listener."""
    system = MARL(
        sl.parallel_env(continuous_actions=False),
        agents={"speaker_0": Random(), "listener_0": MADDPG()},
        algo={"hidden": 16, "batch_size": 64},
        learner={"learning_starts": 300, "samples_per_insert": 2.0},
        worker={"envs": 2},
    )
    system.learn(600, progress=False)
    assert system.updates > 0
