"""Checkpoints are data: damaged bytes, wrong shapes and code to import are refused in one
line, by `marl eval`, resume, frozen agents and MARL.load alike."""

from __future__ import annotations

import zipfile
from pathlib import Path

import pytest
import torch

from marl_zenoh import MARL, ConfigError, checkpoint, config
from marl_zenoh.learner import LearnerCore, joint_update, policy_from_checkpoint
from marl_zenoh.specs import AgentSpec, EnvSpec, env_spec
from tests.helpers import random_transitions

SPEC = EnvSpec("toy", 25, (AgentSpec("a_0", 6, 5, False), AgentSpec("b_0", 4, 5, False)))


def saved(tmp_path: Path) -> Path:
    cfg = config.from_dict({"algo": {"hidden": 8}})
    spec = SPEC
    core = LearnerCore(cfg, spec, device="cpu")
    joint_update(core.learners, random_transitions(16, spec))
    path = tmp_path / "c.pt"
    core.save(path)
    return path


def test_damaged_tensor_bytes_in_an_intact_file_are_refused(tmp_path: Path) -> None:
    path = saved(tmp_path)
    assert checkpoint.load(path)["digest"]
    with zipfile.ZipFile(path) as z:  # the stored bytes of the largest tensor
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
        assert info.compress_type == zipfile.ZIP_STORED
    raw = bytearray(path.read_bytes())
    name_len, extra_len = (int.from_bytes(raw[info.header_offset + k : info.header_offset + k + 2],
                                          "little") for k in (26, 28))  # fmt: skip
    start = info.header_offset + 30 + name_len + extra_len
    raw[start : start + 16] = b"\xff" * 16  # NaN float32s
    path.write_bytes(bytes(raw))
    assert torch.load(path, weights_only=True)  # torch itself reads it without complaint
    with pytest.raises(ConfigError, match=r"damaged checkpoint .*checksum") as err:
        checkpoint.load(path)
    assert "\n" not in str(err.value)


def test_a_checkpoint_without_a_digest_is_checked_for_finite_weights(tmp_path: Path) -> None:
    path = saved(tmp_path)
    state = torch.load(path, weights_only=True)
    del state["digest"]
    next(iter(state["policies"]["all"][0].values())).fill_(float("nan"))
    torch.save(state, path)
    with pytest.raises(ConfigError, match=r"damaged checkpoint .*not finite"):
        checkpoint.load(path)


def sl_checkpoint(tmp_path: Path, **algo: object) -> Path:
    cfg = config.from_dict({"algo": {"hidden": 8, **algo}})
    path = tmp_path / "sl.pt"
    LearnerCore(cfg, env_spec(cfg.env), device="cpu").save(path)
    return path


def test_a_wrongly_shaped_tensor_is_one_line_naming_it(tmp_path: Path) -> None:
    path = sl_checkpoint(tmp_path)
    state = torch.load(path, weights_only=True)
    member = state["policies"]["all"][0]
    name = next(iter(member))
    member[name] = torch.zeros(3, 3)
    state["teams"]["all"]["actors"] = {k: torch.zeros(2) for k in state["teams"]["all"]["actors"]}
    state["digest"] = checkpoint.tensor_digest(state)  # well-formed, only the shape is wrong
    torch.save(state, path)
    with pytest.raises(ConfigError, match=rf"team all's 0\.{name} has shape \(3, 3\)") as err:
        policy_from_checkpoint(path)  # marl eval
    assert "\n" not in str(err.value)
    cfg = config.from_dict({"algo": {"hidden": 8}})
    with pytest.raises(ConfigError, match=r"team all's saved state does not fit .*size mismatch"):
        LearnerCore(cfg, env_spec(cfg.env), device="cpu").load(path)  # --resume
    frozen = config.from_dict({"roster": {"f": {"agents": "*", "kind": "frozen",
                                                "checkpoint": str(path)}}})  # fmt: skip
    with pytest.raises(ConfigError, match=rf"team all's 0\.{name} has shape"):
        LearnerCore(frozen, env_spec(frozen.env), device="cpu")


def test_marl_load_runs_no_code_a_checkpoint_names_unless_allowed(tmp_path: Path) -> None:
    path = sl_checkpoint(tmp_path)
    state = torch.load(path, weights_only=True)
    state["config"]["env"]["name"] = "tarfile:open"
    torch.save(state, path)
    with pytest.raises(ConfigError, match=r"names code to import \(env.name = 'tarfile:open'\)"):
        MARL.load(path)
    with pytest.raises(ConfigError, match="tarfile:open"):  # allowed, it is tried (and fails)
        MARL.load(path, allow_code=True)
