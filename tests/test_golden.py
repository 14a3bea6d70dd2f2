"""Behaviour that must not move when the code is restructured: every kind's first updates on a
fixed batch and seed, recorded once in tests/golden/first_updates.json.

Each case trains one roster for three joint updates on the same random batch and compares
every metric and, per trainable team, every learner-state tensor's sum and sum of squares
with the record, to float rounding (the stacked-critic path reorders sums). Record anew
(only for a change meant to alter the numbers, said in its commit) with
`GOLDEN_RECORD=1 .venv/bin/python -m pytest tests/test_golden.py`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from marl_zenoh import config
from marl_zenoh.learner import LearnerCore, joint_update
from marl_zenoh.specs import AgentSpec, EnvSpec
from tests.helpers import random_transitions

RECORD = Path(__file__).parent / "golden" / "first_updates.json"
BOX = EnvSpec(
    "simple_speaker_listener_v4",
    25,
    (AgentSpec("speaker_0", 3, 3, False), AgentSpec("listener_0", 11, 5, False)),
)
CATEGORICAL = EnvSpec(
    "simple_speaker_listener_v4",
    25,
    (AgentSpec("speaker_0", 3, 3, True), AgentSpec("listener_0", 11, 5, True)),
)
SPREAD = EnvSpec(
    "simple_spread_v3", 25, tuple(AgentSpec(f"agent_{i}", 18, 5, False) for i in range(3))
)
SMALL = {"hidden": 16, "batch_size": 32}

CASES: dict[str, tuple[EnvSpec, dict[str, Any]]] = {
    "maddpg": (BOX, {"algo": {**SMALL}}),
    "maddpg-loop-critics": (BOX, {"algo": {**SMALL, "batch_critics": False}}),
    "maddpg-softmax-joint": (
        BOX,
        {"algo": {**SMALL, "box_head": "softmax", "others_actions": "joint"}},
    ),
    "maddpg-categorical-st": (
        CATEGORICAL,
        {"algo": {**SMALL, "discrete_relaxation": "straight_through"}},
    ),
    "maddpg-shared": (
        SPREAD,
        {"algo": {**SMALL, "share_params": True, "layer_norm": True, "obs_norm": True}},
    ),
    "maddpg-ensemble": (BOX, {"algo": {**SMALL, "ensemble": 3}}),
    "maddpg-infer": (BOX, {"algo": {**SMALL, "infer_policies": True, "infer_window": 0}}),
    "ddpg": (BOX, {"algo": {**SMALL, "name": "ddpg"}}),
    "matd3": (BOX, {"algo": {**SMALL, "name": "matd3"}}),
    "sac-all": (BOX, {"algo": {**SMALL, "name": "sac"}}),
    "sac-own-categorical": (CATEGORICAL, {"algo": {**SMALL, "name": "sac", "critic_input": "own"}}),
    "dqn": (CATEGORICAL, {"algo": {**SMALL, "name": "dqn", "hysteresis": 0.5}}),
    "dqn-and-maddpg": (
        CATEGORICAL,
        {
            "algo": SMALL,
            "roster": {
                "speaker": {"agents": "speaker_0", "kind": "dqn"},
                "listener": {"agents": "listener_0", "kind": "maddpg"},
            },
        },
    ),
    "random-and-matd3": (
        BOX,
        {
            "algo": SMALL,
            "roster": {
                "speaker": {"agents": "speaker_0", "kind": "random"},
                "listener": {"agents": "listener_0", "kind": "matd3"},
            },
        },
    ),
}


def tensors(obj: Any, where: str = "") -> dict[str, torch.Tensor]:
    if isinstance(obj, torch.Tensor):
        return {where: obj}
    out: dict[str, torch.Tensor] = {}
    if isinstance(obj, dict):
        for k in sorted(obj, key=str):
            out.update(tensors(obj[k], f"{where}/{k}"))
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            out.update(tensors(v, f"{where}/{i}"))
    return out


def first_updates(spec: EnvSpec, data: dict[str, Any]) -> dict[str, Any]:
    torch.manual_seed(0)
    cfg = config.from_dict({"seed": 0, **data})
    core = LearnerCore(cfg, spec, device="cpu")
    sample = random_transitions(32, spec, seed=1, ensemble=cfg.algo.ensemble)
    metrics: dict[str, float] = {}
    for _ in range(3):
        metrics = joint_update(core.learners, sample, recent=sample if core.infers else None)
    state = {}
    for learner in core.trainable:
        for name, t in tensors(learner.state_dict()).items():
            if t.is_floating_point():
                x = t.detach().double()
                state[f"{learner.team.name}{name}"] = [float(x.sum()), float((x * x).sum())]
    return {"metrics": {k: float(v) for k, v in sorted(metrics.items())}, "state": state}


@pytest.mark.parametrize("case", sorted(CASES))
def test_first_updates_match_the_record(case: str, one_torch_thread: None) -> None:
    got = first_updates(*CASES[case])
    if os.environ.get("GOLDEN_RECORD"):
        record = json.loads(RECORD.read_text()) if RECORD.exists() else {}
        record[case] = got
        RECORD.write_text(json.dumps(dict(sorted(record.items())), indent=1) + "\n")
        pytest.skip("recorded")
    want = json.loads(RECORD.read_text())[case]
    assert sorted(got["metrics"]) == sorted(want["metrics"])
    assert sorted(got["state"]) == sorted(want["state"])
    for key, value in want["metrics"].items():
        assert np.isclose(got["metrics"][key], value, rtol=1e-4, atol=1e-6), key
    for key, (total, squares) in want["state"].items():
        assert np.allclose(got["state"][key], [total, squares], rtol=1e-4, atol=1e-5), key
