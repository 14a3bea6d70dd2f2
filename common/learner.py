"""The learner's state and its replay-ratio accounting, independent of any transport.

The same LearnerCore runs inside `marl learner` (fed from the bus) and in `learn()` (fed by an
in-process rollout); only where transitions come from differs.
"""

from __future__ import annotations

import dataclasses
import io
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marl_zenoh import checkpoint, config_dump, plausible
from marl_zenoh.algorithms.base import Batch, Params, TeamLearner, data_of, settings, to_batch
from marl_zenoh.algorithms.kinds import learner_for
from marl_zenoh.compute import ThreadTuner, autocast, bf16_hardware, learner_device, torch_threads
from marl_zenoh.config import ConfigError, RolloutConfig, RunConfig
from marl_zenoh.replay import JointReplay, Transitions, select
from marl_zenoh.rollout import (
    EVALUATE,
    LOCAL,
    Episode,
    JointPolicy,
    Rollout,
    env_seeds,
    joint_policy,
    open_envs,
    team_seed,
)
from marl_zenoh.roster import Team, digest, resolve
from marl_zenoh.sources import ReplaySource, RolloutSource
from marl_zenoh.specs import EnvSpec, env_spec


class NonFinite(RuntimeError):
    """Training made some acting parameter NaN or infinite."""


def finite_params(arrays: dict[str, Params]) -> bool:
    return all(
        bool(np.isfinite(v).all()) for params in arrays.values() for m in params for v in m.values()
    )


# Hand-outs in a row whose weights are not finite before a run is stopped as diverged.
DIVERGED_AFTER = 5


class LearnerCore:
    """Every team's learner, the data sources they draw from, and the counters. The replay
    (sources.ReplaySource) serves the off-policy teams at `learner.samples_per_insert`; each
    on-policy team has its rollout queue (sources.RolloutSource). `ready()` says whether an
    update may run now, `insert_limit()` how many transitions may have been inserted in total
    so far: the smallest limit of the sources, what workers are granted as credit. A replay
    update draws one joint batch and hands it to every off-policy team (the same indices for
    every agent, as in the paper); an on-policy iteration trains one team on its queue's
    batch, and its new policy is handed out at once.

    With replay.prioritized the replay batch carries importance weights, and after the update
    each row's priority is the mean of the training teams' |TD errors| (each the mean over its
    critics, TeamLearner.td_error): teams count alike however many critics they hold."""

    def __init__(self, cfg: RunConfig, spec: EnvSpec, device: str | None = None):
        self.cfg = cfg
        self.spec = spec
        lc = cfg.learner
        self.device = torch.device(device) if device else learner_device(lc)
        self.bf16 = lc.precision == "bf16" or (
            lc.precision == "auto" and bf16_hardware(self.device)
        )
        self.teams: list[Team] = resolve(cfg, spec)
        self.digest = digest(spec, self.teams)
        self.learners: list[TeamLearner] = [
            learner_for(spec, team, team_seed(cfg.seed, j), self.device)
            for j, team in enumerate(self.teams)
        ]
        self.updates = 0  # replay updates and on-policy iterations
        self.replay_updates = 0
        self.policy_changed = False  # the last update was an on-policy iteration
        self.non_finite_weights = 0  # hand-outs skipped: an update left weights non-finite
        self.bad_streak = 0  # ... of those, in a row
        self.version = 0  # of the actor weights last handed out
        # learner.threads = 0: as many threads as pay now, measured while training.
        self.tuner = ThreadTuner(torch_threads(lc)) if lc.threads == 0 else None
        # Approximations of the others' policies learn from the latest transitions.
        self.infers = any(getattr(learner, "pairs", ()) for learner in self.learners)
        data = [data_of(t) for t in self.teams]
        replay_trains = "replay" in data
        if cfg.replay.prioritized:
            check_prioritized(self.learners, data)
        self.source = ReplaySource(cfg, spec, replay_trains, self.infers)
        self.rollouts: dict[int, RolloutSource] = {}
        for j, learner in enumerate(self.learners):
            if data[j] == "rollout":
                queue = settings(learner.team, RolloutConfig)
                self.rollouts[j] = RolloutSource(queue.rollout_rows, queue.max_lag)

    @property
    def replay(self) -> JointReplay:
        return self.source.replay

    @property
    def inserted(self) -> int:
        return self.source.inserted

    @property
    def sampled(self) -> int:
        return self.replay_updates * self.cfg.algo.batch_size

    @property
    def trainable(self) -> list[TeamLearner]:
        return [learner for learner in self.learners if learner.trainable]

    def add(self, t: Transitions, sender: str = "") -> None:
        """Transitions from `sender` (a worker's id): into replay and every rollout queue."""
        self.source.add(t)
        for queue in self.rollouts.values():
            queue.add(t, sender)

    def ready(self) -> bool:
        return self.source.ready(self.replay_updates) or any(
            q.ready() for q in self.rollouts.values()
        )

    def insert_limit(self) -> int:
        limits = [self.inserted + q.room() for q in self.rollouts.values()]
        return min([self.source.insert_limit(self.replay_updates), *limits])

    def achieved_ratio(self) -> float:
        """Samples drawn per transition inserted since learning started."""
        return self.source.achieved_ratio(self.replay_updates)

    def update(self) -> dict[str, float]:
        """An on-policy iteration where a queue has a batch ready (their data ages), else a
        replay update where the ratio allows; {} where neither could run after all."""
        self.policy_changed = False
        for j, queue in self.rollouts.items():
            drawn = queue.draw() if queue.ready() else None
            if drawn is not None:
                learner = self.learners[j]
                name = learner.team.name
                metrics = learner.learn_from(*drawn)
                self.updates += 1
                self.policy_changed = True
                labelled = {k if "/" in k else f"{name}/{k}": v for k, v in metrics.items()}
                return {**labelled, f"{name}/batch_rows": float(len(drawn[0]))}
        if not self.source.ready(self.replay_updates):
            return {}
        started = time.perf_counter()
        sample, recent, rows = self.source.draw()
        replay = [lr for j, lr in enumerate(self.learners) if j not in self.rollouts]
        weights = None if rows is None else rows.weights
        metrics = joint_update(
            self.learners, sample, self.device, self.bf16, recent, replay, weights
        )
        if rows is not None:
            errors = [lr.td_error for lr in replay if lr.trainable and lr.td_error is not None]
            self.source.prioritize(rows, torch.stack(errors).mean(dim=0).cpu().numpy())
        self.updates += 1
        self.replay_updates += 1
        if self.tuner is not None:
            self.tuner.after_update(time.perf_counter() - started)
        return metrics

    def rollout_stats(self) -> dict[str, dict[str, Any]]:
        """Per on-policy team: transitions queued and trained on, and dropped by reason."""
        return {self.teams[j].name: q.state() for j, q in self.rollouts.items()}

    def close(self) -> None:
        """Stop the source's prefetching thread (an unfinished sample is dropped)."""
        self.source.close()

    def policy_arrays(self) -> dict[str, Params]:
        return {learner.team.name: learner.policy_arrays() for learner in self.trainable}

    def next_weights(self) -> tuple[int, dict[str, Params]]:
        """A new version of every trainable team's acting parameters to hand out."""
        self.version += 1
        self._published()
        return self.version, self.policy_arrays()

    def _published(self) -> None:
        for j, queue in self.rollouts.items():
            queue.published(self.version, self.learners[j].updates)

    def fresh_weights(self) -> tuple[int, dict[str, Params]] | None:
        """next_weights, unless an update left some acting parameter non-finite: then None,
        counted (non_finite_weights, and bad_streak in a row), and what is out stays the last
        good version."""
        arrays = self.policy_arrays()
        if not finite_params(arrays):
            self.non_finite_weights += 1
            self.bad_streak += 1
            return None
        self.bad_streak = 0
        self.version += 1
        self._published()
        return self.version, arrays

    def save(self, path: Path, extra: dict[str, Any] | None = None) -> None:
        """Write a checkpoint atomically; NonFinite (and nothing written) where an acting
        parameter is not finite, so the last good checkpoint stays."""
        policies = self.policy_arrays()
        if not finite_params(policies):
            raise NonFinite(f"{path} not written: some actor parameters are not finite")
        path.parent.mkdir(parents=True, exist_ok=True)
        source = self.source.state()
        state = {
            "format": checkpoint.FORMAT,
            "config": config_dump.to_dict(self.cfg),
            "spec": self.spec.to_dict(),
            "teams": {lr.team.name: lr.state_dict() for lr in self.learners},
            "policies": {
                team: [{k: torch.from_numpy(v) for k, v in member.items()} for member in params]
                for team, params in policies.items()
            },
            "counters": {
                "inserted": source["inserted"],
                "updates": self.updates,
                "replay_updates": self.replay_updates,
                "version": self.version,
                "base_inserted": source["base_inserted"],
                "base_sampled": source["base_sampled"],
            },
            "rng": source["rng"],
            "extra": extra or {},
        }
        state["digest"] = checkpoint.tensor_digest(state)
        tmp = path.with_suffix(".tmp")
        buffer = io.BytesIO()  # serialised first: a write error is then a plain OSError
        torch.save(state, buffer)
        try:
            with tmp.open("wb") as f:
                f.write(buffer.getbuffer())
                f.flush()
                os.fsync(f.fileno())
            tmp.replace(path)  # never leave a half-written checkpoint under the real name
        except BaseException:  # a full disk, say: the last good checkpoint stays as it was
            tmp.unlink(missing_ok=True)
            raise
        if self.cfg.learner.save_replay:
            self.replay.save(path.with_suffix(".replay.npz"))

    def load(self, path: Path) -> dict[str, Any]:
        state = checkpoint.load(path)
        checkpoint.check_fits(path, state, self.spec, self.teams)
        for learner in self.learners:
            try:
                learner.load_state_dict(state["teams"][learner.team.name])
            except (RuntimeError, KeyError, ValueError, IndexError) as e:
                # torch names the tensor, over several lines: keep the first that does
                lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
                detail = lines[-1] if lines else ""
                raise ConfigError(
                    f"{path}: team {learner.team.name}'s saved state does not fit its networks "
                    f"here ({type(e).__name__}: {detail[:300]})"
                ) from None
        c = state["counters"]
        self.version, self.updates = c["version"], c["updates"]
        self.replay_updates = c.get("replay_updates", self.updates)
        replay = path.with_suffix(".replay.npz")
        self.source.restore(c, state["rng"], replay, self.replay_updates)
        return dict(state["extra"])


class Schedule:
    """When a learner updates, hands out new weights and stops: the one rule of the in-process
    run (LocalRun) and the learner service. An update whenever the replay ratio allows one
    (LearnerCore.ready); new weights every `learner.publish_every` updates; the run's budget
    of env steps or seconds."""

    def __init__(self, core: LearnerCore):
        self.core = core
        self.lc = core.cfg.learner

    def update_due(self) -> bool:
        return self.core.ready()

    def update(self) -> tuple[dict[str, float], bool]:
        """One update's metrics, and whether new weights are due after it: after every
        on-policy iteration, and every `publish_every` replay updates."""
        core = self.core
        before = core.replay_updates
        metrics = core.update()
        replayed = core.replay_updates != before
        due = replayed and core.replay_updates % self.lc.publish_every == 0
        return metrics, core.policy_changed or due

    def budget_reached(self, elapsed_s: float) -> str:
        """Why the run is over ("" while it is not)."""
        if self.lc.max_env_steps and self.core.inserted >= self.lc.max_env_steps:
            return f"step budget of {self.lc.max_env_steps} transitions reached"
        if self.lc.max_seconds and elapsed_s >= self.lc.max_seconds:
            return f"time budget of {self.lc.max_seconds:.0f} s reached"
        return ""


def joint_update(
    learners: list[TeamLearner],
    sample: Transitions,
    device: torch.device | str = "cpu",
    bf16: bool = False,
    recent: Transitions | None = None,
    train: list[TeamLearner] | None = None,
    weights: np.ndarray | None = None,
) -> dict[str, float]:
    """One update of the trainable teams of `train` (default: all) on one sampled joint batch.
    Each critic's a' comes from the next actions of every team, asked before any team changes;
    the others' current actions (for "current" and "joint" actor losses) likewise, once, when
    first wanted. `recent`: the latest transitions, for the approximations of inferred
    policies. `weights`: each row's importance weight (prioritized replay), after which each
    trained team's td_error holds its TD errors."""
    device = torch.device(device)
    for learner in learners:
        learner.prepare(sample)
    batch = to_batch(sample, device)
    if recent is not None:
        batch = batch._replace(recent=to_batch(recent, device))
    if weights is not None:
        batch = batch._replace(weights=torch.as_tensor(weights, device=device))
    with autocast(device, bf16):
        return _joint_update(learners, batch, learners if train is None else train)


def _joint_update(
    learners: list[TeamLearner], batch: Batch, train: list[TeamLearner]
) -> dict[str, float]:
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
    for learner in train:
        if learner.trainable:
            for k, v in learner.update(batch, next_actions, current).items():
                # agent-labelled keys (speaker_0/critic_loss) are unique; the rest get the team
                metrics[k if "/" in k else f"{learner.team.name}/{k}"] = v
    return metrics


def check_prioritized(learners: list[TeamLearner], data: list[str]) -> None:
    """replay.prioritized needs a team that trains from replay, and every such team's kind to
    report TD errors (TeamLearner.reports_td_error): a one-line ConfigError otherwise."""
    replay = [lr for lr, source in zip(learners, data, strict=True) if source == "replay"]
    if not replay:
        raise ConfigError(
            "replay.prioritized: no team of this run trains from replay (on-policy kinds never "
            'do; a table kind does with learn_from = "replay")'
        )
    for learner in replay:
        if not learner.reports_td_error:
            raise ConfigError(
                f"replay.prioritized: team {learner.team.name}'s kind {learner.team.kind} "
                "reports no TD errors to prioritise by (TeamLearner.reports_td_error)"
            )


def policy_from_checkpoint(path: Path) -> tuple[RunConfig, EnvSpec, JointPolicy]:
    """The final policies of a run, ready to act: what evaluation and users load."""
    state = checkpoint.load(path)
    cfg, spec, teams = checkpoint.saved_run(path, state)
    if env_spec(cfg.env).to_dict() != state["spec"]:
        raise ConfigError(f"{path}: the env's spec changed since this checkpoint was written")
    policy = joint_policy(cfg.seed, spec, teams, EVALUATE)
    arrays = {name: checkpoint.policy_arrays(state, name) for name in policy.trainable}
    for name, shapes in policy.shapes().items():
        checkpoint.check_shapes(path, name, arrays[name], shapes)
    policy.load(arrays, state["counters"]["version"])
    return cfg, spec, policy


@dataclass
class Trained:
    core: LearnerCore
    policy: JointPolicy
    episodes: list[Episode] = field(default_factory=list)
    wall_s: float = 0.0


def local_config(cfg: RunConfig) -> RunConfig:
    """A run's config as one process trains it: one torch thread unless set (the thread tuner
    would let timing decide the results) and no prefetching thread, so results are a function
    of the config alone."""
    one = dataclasses.replace(cfg.learner, prefetch=False, threads=cfg.learner.threads or 1)
    return dataclasses.replace(cfg, learner=one)


class LocalRun:
    """The learner and a rollout worker in this process: the same LearnerCore, JointPolicy,
    VectorEnv and Rollout as `marl learner` and `marl worker`, and the same Schedule, with the
    bus replaced by direct hand-over (transitions into the core, versioned weights into the
    policy), alternating deterministically: an update whenever the schedule has one due,
    otherwise a rollout step. Runs in pieces: `run(until)` continues where the last call stopped."""

    def __init__(self, cfg: RunConfig, envs: int | None = None, resume: Path | None = None):
        cfg = local_config(cfg)
        torch.set_num_threads(cfg.learner.threads)
        self.cfg = cfg
        self.spec = env_spec(cfg.env)
        self.core = LearnerCore(cfg, self.spec)
        self.schedule = Schedule(self.core)
        if resume is not None:
            self.core.load(resume)
        self.policy = joint_policy(cfg.seed, self.spec, self.core.teams, LOCAL)
        version, arrays = self.core.next_weights()
        self.policy.load(arrays, version)
        self.policy.set_progress(self.core.inserted)
        k = envs or cfg.worker.envs
        self.venv = open_envs(cfg.env, self.spec, env_seeds(cfg.seed, "local", k))
        self.rollout = Rollout(self.venv, self.policy, cfg.algo.n_step, cfg.algo.gamma)
        self.wall_s = 0.0
        self.bad_data: dict[str, int] = {}  # transitions of the env's dropped, by reason

    def run(
        self,
        until: int,
        on_update: Callable[[LearnerCore, dict[str, float]], None] | None = None,
        on_episodes: Callable[[list[Episode]], None] | None = None,
    ) -> None:
        """Train until the replay has had `until` transitions inserted in all."""
        core, policy, schedule = self.core, self.policy, self.schedule
        start = time.perf_counter()
        try:
            while core.inserted < until:
                if schedule.update_due():
                    metrics, publish = schedule.update()
                    fresh = core.fresh_weights() if publish else None
                    if fresh is not None:
                        policy.load(*fresh[::-1])
                        policy.set_progress(core.inserted)
                    if core.bad_streak >= DIVERGED_AFTER:
                        raise NonFinite(
                            f"training diverged: the actors' weights stayed non-finite for "
                            f"{core.bad_streak} hand-outs (update {core.updates})"
                        )
                    if on_update:
                        on_update(core, metrics)
                else:
                    t, episodes = self.rollout.step()
                    good, defects = plausible.row_defects(t, self.cfg.env.obs_bound)
                    if defects:  # the env's bad data: dropped and counted, as workers do
                        for reason, n in defects.items():
                            self.bad_data[reason] = self.bad_data.get(reason, 0) + n
                        t = select(t, good)
                    core.add(t, LOCAL)
                    if episodes and on_episodes:
                        on_episodes(episodes)
        finally:
            self.wall_s += time.perf_counter() - start

    def close(self) -> None:
        self.venv.close()
        self.core.close()


def learn(
    cfg: RunConfig,
    steps: int,
    envs: int | None = None,
    on_update: Callable[[LearnerCore, dict[str, float]], None] | None = None,
) -> Trained:
    """Train in this process for `steps` joint transitions (see LocalRun); deterministic for a
    given config. `marl_zenoh.MARL` is the friendlier face of the same thing."""
    run = LocalRun(cfg, envs)
    out = Trained(run.core, run.policy)
    try:
        run.run(steps, on_update, out.episodes.extend)
    finally:
        run.close()
    out.wall_s = run.wall_s
    return out
