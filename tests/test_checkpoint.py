"""Checkpoints are data: damaged bytes, wrong shapes and code to import are refused in one
line, by `marl eval`, resume, frozen agents and MARL.load alike."""

from __future__ import annotations

import re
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


def test_a_checkpoint_inside_a_checkpoint_runs_no_code_without_consent(tmp_path: Path) -> None:
    """A's frozen team plays checkpoint C; C's roster names a module to import. `marl eval` of
    A, MARL.load(A) and a worker whose config names C refuse it in one line naming C, and
    import it only when the user consents."""
    import subprocess
    import sys

    from tests.helpers import ROOT, assert_clean_error, marl

    opponent = sl_checkpoint(tmp_path / "c")
    roster = {
        "speaker": {"agents": "speaker_0", "kind": "frozen", "checkpoint": str(opponent)},
        "listener": {"agents": "listener_0", "kind": "maddpg"},
    }
    cfg = config.from_dict({"algo": {"hidden": 8}, "roster": roster})
    outer = tmp_path / "a.pt"
    LearnerCore(cfg, env_spec(cfg.env), device="cpu").save(outer)
    state = torch.load(opponent, weights_only=True)
    state["config"]["roster"] = {"all": {"agents": "*", "kind": "no_such_module_xyz:kind"}}
    torch.save(state, opponent)  # C now names code

    refusal = f"error: {opponent} names code to import (kind = 'no_such_module_xyz:kind')"
    assert_clean_error(marl("eval", "--checkpoint", str(outer), "--episodes", "1"), refusal)
    allowed = marl("eval", "--checkpoint", str(outer), "--episodes", "1", "--allow-code")
    assert_clean_error(allowed, "no_such_module_xyz")  # tried, and it does not exist
    with pytest.raises(ConfigError, match=re.escape(refusal[7:])):
        MARL.load(outer)
    with pytest.raises(ConfigError, match="no_such_module_xyz") as e:
        MARL.load(outer, allow_code=True)
    assert "pass allow_code=True" not in str(e.value)

    own = tmp_path / "a.toml"
    own.write_text(
        '[algo]\nhidden = 8\n[roster.speaker]\nagents = "speaker_0"\nkind = "frozen"\n'
        f'checkpoint = "{opponent}"\n[roster.listener]\nagents = "listener_0"\nkind = "maddpg"\n'
    )
    worker = [sys.executable, "-m", "marl_zenoh.services.cli", "worker", "--config", str(own),
              "--connect", "tcp/127.0.0.1:9", "--id", "w0"]  # fmt: skip
    out = subprocess.run(worker, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert_clean_error(out, refusal)


def test_this_packages_own_code_needs_no_consent() -> None:
    from marl_zenoh import consent

    with consent.scope(False), consent.reading("someone's.pt"):
        consent.check("marl_zenoh.algorithms.maddpg:MADDPG", "kind = ...")
        with pytest.raises(consent.CodeRefused, match=r"someone's\.pt names code to import"):
            consent.check("marl_zenoh_evil.x:y", "kind = 'marl_zenoh_evil.x:y'")
