"""What a user sees when something is wrong: one clear line and an exit code, no traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import assert_clean_error, free_port, marl, status, wait_for

pytestmark = pytest.mark.process  # every test here runs `marl` as a process


def test_missing_config_file() -> None:
    out = marl("learner", "--config", "nope.toml", "--connect", "tcp/127.0.0.1:1")
    assert_clean_error(out, "marl learner: error: config file nope.toml not found")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[algo]\nactor_lr = "fast"\n', "algo.actor_lr must be float, got 'fast'"),
        ("[env]\nname = 'pong_v3'\n", "unknown env 'pong_v3'"),
        ("[learner]\nsamples_per_insert = 0\n", "learner.samples_per_insert must be > 0"),
        (
            '[env]\nname = "simple_adversary_v3"\n[roster.a]\nagents = "agent_*"\nkind = "ddpg"\n',
            "agent(s) adversary_0 of simple_adversary_v3 in no team of the roster (teams: a)",
        ),
        ('[roster.a]\nagents = "*"\nkind = "magic"\n', "roster.a.kind must be one of maddpg"),
        (
            '[roster.a]\nagents = "*"\nkind = "scripted"\nfunction = "nowhere.mod:act"\n',
            "roster.a: cannot import 'nowhere.mod:act' (ModuleNotFoundError",
        ),
        (
            '[roster.a]\nagents = "*"\nkind = "frozen"\ncheckpoint = "missing.pt"\n',
            "checkpoint missing.pt not found",
        ),
        ('[roster.a]\nagents = "*"\nkind = "human"\n', "team a is human: a person plays"),
        (
            '[roster.a]\nagents = "*"\nkind = "dqn"\n',
            "agent speaker_0: kind dqn (team a) cannot act in Box(3); kinds that can: maddpg",
        ),
    ],
)
def test_bad_config_stops_up_before_anything_starts(
    tmp_path: Path, text: str, message: str
) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    out = marl("up", "--config", str(cfg), "--run-dir", str(tmp_path / "run"))
    assert_clean_error(out, message)
    assert not (tmp_path / "run").exists()


def test_unknown_override_key(small_config: Path) -> None:
    out = marl("worker", "--config", str(small_config), "--connect", "tcp/127.0.0.1:1",
               "--set", "worker.env=3")  # fmt: skip
    assert_clean_error(out, "unknown key 'worker.env'")


def test_no_router_to_reach(small_config: Path) -> None:
    out = marl("worker", "--config", str(small_config), "--wait", "1",
               "--connect", f"tcp/127.0.0.1:{free_port()}")  # fmt: skip
    assert_clean_error(out, "cannot reach a Zenoh router at tcp/127.0.0.1:")
    assert ".rs:" not in out.stderr  # Zenoh's Rust source location says nothing to a user


def test_bad_checkpoint(tmp_path: Path) -> None:
    assert_clean_error(marl("eval", "--checkpoint", str(tmp_path / "x.pt")), "not found")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert_clean_error(marl("eval", "--checkpoint", str(junk)), "not a readable checkpoint")


def test_existing_run_dir_needs_resume(tmp_path: Path, small_config: Path) -> None:
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"")
    out = marl("up", "--config", str(small_config), "--run-dir", str(tmp_path / "run"))
    assert_clean_error(out, "already holds a run: pass --resume")


def test_resume_without_a_checkpoint_fails_before_anything_starts(
    tmp_path: Path, small_config: Path
) -> None:
    run_dir = tmp_path / "run"
    out = marl("up", "--config", str(small_config), "--run-dir", str(run_dir), "--resume")
    assert_clean_error(out, f"--resume: no checkpoint at {run_dir / 'checkpoint.pt'}")
    assert "router" not in out.stdout and not (run_dir / "logs").exists()


def test_worker_for_another_env_refuses_the_weights(procs, router, client, endpoint,
                                                    small_config, tmp_path) -> None:  # fmt: skip
    procs("learner", ["learner", "--config", str(small_config), "--connect", endpoint,
                      "--run-dir", str(tmp_path / "run")])  # fmt: skip
    wait_for(lambda: status(client), 60, "the learner")
    other = tmp_path / "other.toml"
    other.write_text('[env]\nname = "simple_v3"\n')
    w = procs("wrong", ["worker", "--config", str(other), "--connect", endpoint, "--id", "x"])
    assert w.wait(60) == 1
    assert "trains another env spec" in w.output()
    assert "Traceback" not in w.output()


def test_checkpoint_code_needs_allow_code(tmp_path: Path) -> None:
    """A checkpoint is data: one whose stored config names code to import is refused unless
    the user passes --allow-code (the checkpoint is read first, nothing imported)."""
    import torch

    ckpt = tmp_path / "evil.pt"
    torch.save({"format": 2, "config": {"env": {"name": "torch.hub:load"}}}, ckpt)
    out = marl("eval", "--checkpoint", str(ckpt))
    assert_clean_error(out, "names code to import (env.name = 'torch.hub:load'): pass --allow-code")
    scripted = tmp_path / "scripted.pt"
    roster = {"a": {"agents": "*", "kind": "scripted", "function": "os:system"}}
    torch.save({"format": 2, "config": {"roster": roster}}, scripted)
    assert_clean_error(marl("eval", "--checkpoint", str(scripted)), "roster.a.function")
    # A truncated checkpoint is one line too.
    torch.save({"format": 2, "config": {}, "x": torch.zeros(10_000)}, ckpt)
    ckpt.write_bytes(ckpt.read_bytes()[:20_000])
    assert_clean_error(marl("eval", "--checkpoint", str(ckpt)), "not a readable checkpoint")
