"""The learner's state and its replay-ratio accounting, independent of any transport.

The same LearnerCore runs inside `marl learner` (fed from the bus) and in `learn()` (fed by an
in-process rollout); only where transitions come from differs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import checkpoint
from common import config as config_mod
from common.algorithms.base import Params, TeamLearner, to_batch
from common.algorithms.kinds import learner_for
from common.config import ConfigError, RunConfig
from common.replay import JointReplay, Transitions
from common.rollout import Episode, JointPolicy, Rollout, VectorEnv, env_seeds, team_seed
from common.roster import Team, digest, resolve
from common.specs import EnvSpec, env_spec


class LearnerCore:
    """Replay, every team's learner and the counters. Holds samples-per-insert to
    `learner.samples_per_insert`: `ready()` says whether an update may run now, `insert_limit()`
    how many transitions may have been inserted in total so far (what workers are granted as
    credit). One update samples one joint batch and hands it to every trainable team (the same
    indices for every agent, as in the paper)."""

    def __init__(self, cfg: RunConfig, spec: EnvSpec, device: str = "cpu"):
        self.cfg = cfg
        self.spec = spec
        self.device = torch.device(device)
        self.teams: list[Team] = resolve(cfg, spec)
        self.digest = digest(spec, self.teams)
        self.learners: list[TeamLearner] = [
            learner_for(spec, team, team_seed(cfg.seed, j), self.device)
            for j, team in enumerate(self.teams)
        ]
        self.replay = JointReplay(spec, cfg.replay.capacity)
        self.rng = np.random.default_rng(cfg.seed + 2)
        self.inserted = 0
        self.updates = 0
        self.version = 0  # of the actor weights last handed out
        # Where the replay now held began filling: the ratio counts from here. Zero, unless a
        # checkpoint was resumed without its replay, which then refills from scratch.
        self.base_inserted = 0
        self.base_sampled = 0

    @property
    def sampled(self) -> int:
        return self.updates * self.cfg.algo.batch_size

    @property
    def trainable(self) -> list[TeamLearner]:
        return [learner for learner in self.learners if learner.trainable]

    def add(self, t: Transitions) -> None:
        self.replay.add(t)
        self.inserted += len(t)

    def _since_base(self) -> tuple[int, int]:
        """(transitions inserted, samples drawn) since the ratio's base."""
        return self.inserted - self.base_inserted, self.sampled - self.base_sampled

    def ready(self) -> bool:
        lc = self.cfg.learner
        inserted, sampled = self._since_base()
        if not self.trainable or inserted < max(lc.learning_starts, 1):
            return False
        return sampled <= lc.samples_per_insert * (inserted - lc.learning_starts)

    def insert_limit(self) -> int:
        lc = self.cfg.learner
        if not self.trainable:  # nothing to train: data is only counted, workers run free
            return self.inserted + lc.insert_slack
        _, sampled = self._since_base()
        allowed = lc.learning_starts + math.floor(sampled / lc.samples_per_insert)
        return self.base_inserted + allowed + lc.insert_slack

    def achieved_ratio(self) -> float:
        """Samples drawn per transition inserted since learning started."""
        inserted, sampled = self._since_base()
        after = inserted - self.cfg.learner.learning_starts
        return sampled / after if after > 0 else 0.0

    def update(self) -> dict[str, float]:
        sample = self.replay.sample(self.cfg.algo.batch_size, self.rng)
        metrics = joint_update(self.learners, sample, self.device)
        self.updates += 1
        return metrics

    def policy_arrays(self) -> dict[str, Params]:
        return {learner.team.name: learner.policy_arrays() for learner in self.trainable}

    def next_weights(self) -> tuple[int, dict[str, Params]]:
        """A new version of every trainable team's acting parameters to hand out."""
        self.version += 1
        return self.version, self.policy_arrays()

    def save(self, path: Path, extra: dict[str, Any] | None = None) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {
            "format": checkpoint.FORMAT,
            "config": config_mod.to_dict(self.cfg),
            "spec": self.spec.to_dict(),
            "teams": {lr.team.name: lr.state_dict() for lr in self.learners},
            "policies": {
                team: [{k: torch.from_numpy(v) for k, v in member.items()} for member in params]
                for team, params in self.policy_arrays().items()
            },
            "counters": {
                "inserted": self.inserted,
                "updates": self.updates,
                "version": self.version,
                "base_inserted": self.base_inserted,
                "base_sampled": self.base_sampled,
            },
            "rng": self.rng.bit_generator.state,
            "extra": extra or {},
        }
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(path)  # never leave a half-written checkpoint under the real name
        if self.cfg.learner.save_replay:
            self.replay.save(path.with_suffix(".replay.npz"))

    def load(self, path: Path) -> dict[str, Any]:
        state = checkpoint.load(path)
        checkpoint.check_fits(path, state, self.spec, self.teams)
        for learner in self.learners:
            learner.load_state_dict(state["teams"][learner.team.name])
        c = state["counters"]
        self.inserted, self.version = c["inserted"], c["version"]
        self.updates = c["updates"]
        self.rng.bit_generator.state = state["rng"]
        replay = path.with_suffix(".replay.npz")
        if replay.exists():
            self.replay.load(replay)
            self.base_inserted, self.base_sampled = c["base_inserted"], c["base_sampled"]
        else:  # refill before training again, holding the ratio from here
            self.base_inserted, self.base_sampled = self.inserted, self.sampled
        return dict(state["extra"])


def joint_update(
    learners: list[TeamLearner], sample: Transitions, device: torch.device | str = "cpu"
) -> dict[str, float]:
    """One update of every trainable team on one sampled joint batch. Each critic's a' comes
    from the next actions of every team, asked before any team changes; the others' current
    actions (for "current" and "joint" actor losses) likewise, once, when first wanted."""
    for learner in learners:
        learner.prepare(sample)
    batch = to_batch(sample, torch.device(device))
    next_actions = list(batch.act)
    for learner in learners:
        for i, a in zip(learner.members, learner.next_actions(batch), strict=True):
            next_actions[i] = a
    asked: list[torch.Tensor] = []

    def current() -> list[torch.Tensor]:
        if not asked:
            asked.extend(batch.act)
            for learner in learners:
                for i, a in zip(learner.members, learner.current_actions(batch), strict=True):
                    asked[i] = a
        return asked

    metrics: dict[str, float] = {}
    for learner in learners:
        if learner.trainable:
            for k, v in learner.update(batch, next_actions, current).items():
                # agent-labelled keys (speaker_0/critic_loss) are unique; the rest get the team
                metrics[k if "/" in k else f"{learner.team.name}/{k}"] = v
    return metrics


def policy_from_checkpoint(path: Path) -> tuple[RunConfig, EnvSpec, JointPolicy]:
    """The final policies of a run, ready to act: what evaluation and users load."""
    state = checkpoint.load(path)
    cfg, spec, teams = checkpoint.saved_run(path, state)
    if env_spec(cfg.env).to_dict() != state["spec"]:
        raise ConfigError(f"{path}: the env's spec changed since this checkpoint was written")
    policy = JointPolicy(spec, teams, cfg.seed)
    arrays = {name: checkpoint.policy_arrays(state, name) for name in policy.trainable}
    policy.load(arrays, state["counters"]["version"])
    return cfg, spec, policy


@dataclass
class Trained:
    core: LearnerCore
    policy: JointPolicy
    episodes: list[Episode] = field(default_factory=list)
    wall_s: float = 0.0


def learn(
    cfg: RunConfig,
    steps: int,
    envs: int | None = None,
    on_update: Callable[[LearnerCore, dict[str, float]], None] | None = None,
) -> Trained:
    """Train in this process for `steps` joint transitions: the library API.

    The same learner and acting code as the distributed run, alternating deterministically:
    a rollout step whenever the replay ratio allows one, otherwise an update. Deterministic
    for a given config.
    """
    torch.set_num_threads(1)
    spec = env_spec(cfg.env)
    core = LearnerCore(cfg, spec)
    policy = JointPolicy(spec, core.teams, cfg.seed + 3)
    version, arrays = core.next_weights()
    policy.load(arrays, version)
    k = envs or cfg.worker.envs
    venv = VectorEnv(cfg.env, spec, env_seeds(cfg.seed, "local", k))
    rollout = Rollout(venv, policy, cfg.algo.n_step, cfg.algo.gamma)
    out = Trained(core, policy)
    start = time.perf_counter()
    try:
        while core.inserted < steps:
            if core.ready():
                metrics = core.update()
                if core.updates % cfg.learner.publish_every == 0:
                    version, arrays = core.next_weights()
                    policy.load(arrays, version)
                    policy.set_progress(core.inserted)
                if on_update:
                    on_update(core, metrics)
            else:
                t, episodes = rollout.step()
                core.add(t)
                out.episodes.extend(episodes)
    finally:
        rollout.venv.close()
    out.wall_s = time.perf_counter() - start
    return out
