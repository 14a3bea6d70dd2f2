"""Mixed runs through the real processes: every shipped config through `marl up`, and the
paper's mixed match (a DDPG adversary against MADDPG good agents) trained team by team."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from marl_zenoh import bus, config
from marl_zenoh.algorithms import registry
from tests.helpers import ROOT, status, wait_for

pytestmark = pytest.mark.process  # every test here runs `marl up`

# Tiny budgets: every config trains for a few thousand transitions on 2 cores.
SMALL = [
    "algo.hidden=16", "algo.batch_size=64", "replay.capacity=20000",
    "learner.learning_starts=400", "learner.samples_per_insert=4.0",
    "learner.insert_slack=1000", "learner.metrics_every_s=0.5", "learner.checkpoint_every_s=0",
    "worker.envs=2", "worker.batch_transitions=50", "eval.episodes=4", "eval.every_s=1.0",
]  # fmt: skip
# simple_tag_mappo has a test of its own below.
CONFIGS = sorted(c for c in (ROOT / "configs").glob("*.toml") if c.stem != "simple_tag_mappo")


def up(config: Path, run_dir: Path, endpoint: str, *extra: str) -> subprocess.Popen[str]:
    sets = [a for s in SMALL for a in ("--set", s)]
    cmd = [sys.executable, "-m", "marl_zenoh.services.cli",
           "up", "--config", str(config), "--workers",
           "1", "--run-dir", str(run_dir), "--listen", endpoint, "--every", "1", *sets,
           *extra]  # fmt: skip
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)  # fmt: skip


def finish(proc: subprocess.Popen[str], timeout: float = 180) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return out


def last_record(run_dir: Path) -> dict[str, Any]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return dict(json.loads(lines[-1]))


def small_rollouts(path: Path) -> list[str]:
    """--set arguments giving the config's on-policy teams small batches (the key exists only
    for those kinds, so it goes where each team takes it)."""
    cfg = config.load(path)
    teams = dict(cfg.roster) or {"": config.TeamConfig(("*",), cfg.algo.name)}
    out = []
    for name, team in teams.items():
        kind = registry.get(team.kind)
        if kind.data == "rollout":
            where = f"roster.{name}" if name else "algo"
            out += ["--set", f"{where}.rollout_rows=500"]
            if "epochs" in config.field_bounds(kind.config_class()):  # ppo's; tables have none
                out += ["--set", f"{where}.epochs=2"]
    return out


@pytest.mark.parametrize("config", CONFIGS, ids=[c.stem for c in CONFIGS])
def test_every_shipped_config_trains_through_up(config: Path, tmp_path: Path, endpoint: str):
    run_dir = tmp_path / "run"
    # One sample per transition: a few updates of every team are the point, not many.
    extra = ["--set", "learner.samples_per_insert=1.0", *small_rollouts(config)]
    proc = up(config, run_dir, endpoint, "--set", "learner.max_env_steps=1500", *extra)
    out = finish(proc)
    assert proc.returncode == 0, out
    record = last_record(run_dir)
    assert record["updates"] > 0 and record["transitions"] >= 1500, record
    assert record["gaps"] == 0 and record["rejected"] == {}, record
    assert all(r is not None for r in record["return_recent"].values()), record


def test_mixed_match_trains_each_team_with_its_kind(tmp_path: Path, endpoint: str) -> None:
    """configs/simple_adversary.toml: the adversary's DDPG critic sees only itself, the good
    agents' MADDPG critics see everyone; both teams train and publish, the status shows each
    team's kind and return, and an evaluation reports both sides' success."""
    run_dir = tmp_path / "run"
    proc = up(ROOT / "configs/simple_adversary.toml", run_dir, endpoint, "--eval",
              "--set", "learner.max_env_steps=6000")  # fmt: skip
    session = None
    try:
        session = bus.open_client(bus.Link((endpoint,), wait_s=30))

        def trained() -> dict[str, Any] | None:
            st = status(session)
            ok = st and st["updates"] > 20 and all(st["return_recent"].values())
            return st if ok else None

        st = wait_for(trained, 120, "both teams' returns and updates")
    finally:
        if session is not None:
            session.close()
    out = finish(proc)
    assert proc.returncode == 0, out
    assert st["teams"] == {
        "adversary": {"kind": "ddpg", "agents": ["adversary_0"]},
        "good": {"kind": "maddpg", "agents": ["agent_0", "agent_1"]},
    }
    assert set(st["return_recent"]) == {"adversary", "good"} and st["return_recent_total"] < 0
    assert "return(100) adversary" in out and " good " in out
    # The window of the last record may hold no update (the budget can end right after one).
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    losses = next(r["losses"] for r in reversed(records) if r["losses"])
    assert {"adversary_0/critic_loss", "agent_0/actor_loss", "agent_1/critic_loss"} <= set(losses)
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert set(state["policies"]) == {"adversary", "good"}
    first_layer = {t: state["teams"][t]["critics"]["0.0.net.0.weight"].shape[1]
                   for t in ("adversary", "good")}  # fmt: skip
    assert first_layer == {"adversary": 8 + 5, "good": 8 + 5 + 2 * (10 + 5)}
    evals = [json.loads(x) for x in (run_dir / "eval.jsonl").read_text().splitlines()]
    assert evals and {"good_success", "adversary_success"} <= set(evals[-1])
    assert set(evals[-1]["teams"]) == {"adversary", "good"}


def test_on_policy_predators_and_off_policy_prey_share_one_learner(
    tmp_path: Path, endpoint: str
) -> None:
    """configs/simple_tag_mappo.toml through `marl up`: the MAPPO predators train from their
    rollout queue and the MADDPG prey from replay in one learner; the status, metrics and
    TensorBoard show the queue; the checkpoint evaluates and renders, and resumes."""
    config_path = ROOT / "configs/simple_tag_mappo.toml"
    run_dir = tmp_path / "run"
    quick = ["--set", "roster.predators.rollout_rows=500", "--set", "roster.predators.epochs=2"]
    proc = up(config_path, run_dir, endpoint, "--eval", "--set", "learner.max_env_steps=3000",
              *quick)  # fmt: skip
    out = finish(proc)
    assert proc.returncode == 0, out
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    last = records[-1]
    queue = last["rollouts"]["predators"]
    assert queue["used"] >= 1000 and queue["dropped"].get("full", 0) == 0, queue
    losses: dict[str, float] = {}
    for r in records:
        losses.update(r["losses"])
    ppo = ("clip_fraction", "approx_kl", "entropy", "explained_variance", "value_loss")
    wanted = {*(f"adversary_0/{k}" for k in ppo), "agent_0/critic_loss"}
    assert wanted <= set(losses), sorted(losses)
    assert "dropped" in out  # the progress line counts the queue's drops
    assert any((run_dir / "tb" / "learner").iterdir())
    evals = [json.loads(x) for x in (run_dir / "eval.jsonl").read_text().splitlines()]
    assert evals and "touches" in evals[-1] and set(evals[-1]["teams"]) == {"predators", "prey"}
    gif = tmp_path / "tag.gif"
    shown = subprocess.run(
        [sys.executable, "-m", "marl_zenoh.services.cli", "eval", "--checkpoint",
         str(run_dir / "checkpoint.pt"), "--episodes", "2", "--render", str(gif)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert shown.returncode == 0, shown.stderr
    assert gif.stat().st_size > 0
    before = last["updates"]
    proc = up(config_path, run_dir, endpoint, "--resume", "--set",
              "learner.max_env_steps=4000", *quick)  # fmt: skip
    out = finish(proc)
    assert proc.returncode == 0, out
    again = last_record(run_dir)
    assert again["updates"] > before and again["rollouts"]["predators"]["used"] > 0
