"""A kind is one module and one registration: this file defines a kind (a policy, a learner and
a `register` line) and trains it beside MADDPG through `marl up`, whose processes import it
by the roster's "tests.test_toy_kind:toy"."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from marl_zenoh.algorithms import registry
from marl_zenoh.algorithms.base import (
    Batch,
    CurrentActions,
    Params,
    TeamLearner,
    TeamPolicy,
    adam,
    arrays_of,
)
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec


def linear_actors(spec: EnvSpec, team: Team) -> nn.ModuleList:
    return nn.ModuleList(nn.Linear(spec.agents[i].obs_dim, spec.agents[i].act_dim)
                         for i in team.members)  # fmt: skip


class ToyPolicy(TeamPolicy):
    """Box actions sigmoid(W o + b), with uniform noise when exploring."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        self.networks = linear_actors(spec, team)

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        out = []
        with torch.no_grad():
            for net, o in zip(self.networks, obs, strict=True):
                a = torch.sigmoid(net(torch.as_tensor(o))).numpy()
                if explore:
                    a = np.clip(a + self.rng.uniform(-0.2, 0.2, a.shape), 0, 1)
                out.append(a.astype(np.float32))
        return out


class ToyLearner(TeamLearner):
    """Behaviour cloning of the actions replay holds: a real gradient step per update."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device):
        super().__init__(spec, team, seed, device)
        torch.manual_seed(seed)
        self.actors = linear_actors(spec, team).to(device)
        self.opt = adam(self.actors.parameters(), 1e-2)

    def _act(self, obs: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        with torch.no_grad():
            return [torch.sigmoid(n(obs[i])) for n, i in zip(self.actors, self.members,
                                                               strict=True)]  # fmt: skip

    def next_actions(self, batch: Batch) -> list[torch.Tensor]:
        return self._act(batch.next_obs)

    def current_actions(self, batch: Batch) -> list[torch.Tensor]:
        return self._act(batch.obs)

    def update(self, batch: Batch, next_actions: Sequence[torch.Tensor],
               current: CurrentActions) -> dict[str, float]:  # fmt: skip
        loss = sum(((torch.sigmoid(n(batch.obs[i])) - batch.act[i]) ** 2).mean()
                   for n, i in zip(self.actors, self.members, strict=True))  # fmt: skip
        self.opt.zero_grad()
        loss.backward()  # type: ignore[union-attr]
        self.opt.step()
        self.updates += 1
        return {"toy_loss": float(loss)}

    def policy_arrays(self) -> Params:
        return arrays_of(list(self.actors))

    def state_dict(self) -> dict[str, Any]:
        return {"actors": self.actors.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actors.load_state_dict(state["actors"])
        self.updates = int(state["updates"])


# By its import path (pytest may import this file under another name).
HERE = "tests.test_toy_kind"
registry.register(registry.Kind("toy", f"{HERE}:ToyPolicy", f"{HERE}:ToyLearner", True, ("box",)))


@pytest.mark.process
def test_a_kind_defined_here_trains_beside_maddpg_through_marl_up(
    procs, small_config: Path, tmp_path: Path
) -> None:
    config = tmp_path / "toy.toml"
    config.write_text(
        small_config.read_text()
        + """
[roster.speaker]
agents = "speaker_0"
kind = "tests.test_toy_kind:toy"
[roster.listener]
agents = "listener_0"
kind = "maddpg"
"""
    )
    run_dir = tmp_path / "run"
    up = procs("up", ["up", "--config", str(config), "--run-dir", str(run_dir), "--workers", "1",
                      "--set", "learner.max_env_steps=3000"])  # fmt: skip
    assert up.wait(180) == 0, up.output()[-3000:]
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert any("speaker/toy_loss" in r["losses"] for r in records)
    assert records[-1]["gaps"] == 0 and records[-1]["rejected"] == {}
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["teams"]["speaker"]["updates"] > 0
    fresh = ToyLearner(*_spec_and_team(state), torch.device("cpu"))
    trained = state["policies"]["speaker"][0]
    assert not torch.equal(trained["weight"], fresh.actors[0].weight.detach())


def _spec_and_team(state: dict[str, Any]) -> tuple[EnvSpec, Team, int]:
    from marl_zenoh import checkpoint
    from marl_zenoh.rollout import team_seed

    cfg, spec, teams = checkpoint.saved_run(Path("checkpoint.pt"), state)
    index = next(j for j, t in enumerate(teams) if t.name == "speaker")
    return spec, teams[index], team_seed(cfg.seed, index)
