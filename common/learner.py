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

from common import config as config_mod
from common.algorithms.maddpg import MADDPG
from common.config import ConfigError, RunConfig
from common.replay import JointReplay, Transitions
from common.rollout import Episode, Policy, Rollout, VectorEnv, env_seeds
from common.specs import EnvSpec, env_spec

CHECKPOINT_FORMAT = 1


class LearnerCore:
    """Replay, networks and counters. Holds samples-per-insert to `learner.samples_per_insert`:
    `ready()` says whether an update may run now, `insert_limit()` how many transitions may have
    been inserted in total so far (what workers are granted as credit)."""

    def __init__(self, cfg: RunConfig, spec: EnvSpec, device: str = "cpu"):
        self.cfg = cfg
        self.spec = spec
        self.algo = MADDPG(spec, cfg.algo, cfg.seed, device)
        self.replay = JointReplay(spec, cfg.replay.capacity)
        self.rng = np.random.default_rng(cfg.seed + 2)
        self.inserted = 0
        self.version = 0  # of the actor weights last handed out
        # Where the replay now held began filling: the ratio counts from here. Zero, unless a
        # checkpoint was resumed without its replay, which then refills from scratch.
        self.base_inserted = 0
        self.base_sampled = 0

    @property
    def updates(self) -> int:
        return self.algo.updates

    @property
    def sampled(self) -> int:
        return self.updates * self.cfg.algo.batch_size

    def add(self, t: Transitions) -> None:
        self.replay.add(t)
        self.inserted += len(t)

    def _since_base(self) -> tuple[int, int]:
        """(transitions inserted, samples drawn) since the ratio's base."""
        return self.inserted - self.base_inserted, self.sampled - self.base_sampled

    def ready(self) -> bool:
        lc = self.cfg.learner
        inserted, sampled = self._since_base()
        if inserted < max(lc.learning_starts, 1):
            return False
        return sampled <= lc.samples_per_insert * (inserted - lc.learning_starts)

    def insert_limit(self) -> int:
        lc = self.cfg.learner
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
        return self.algo.update(sample)

    def next_weights(self) -> tuple[int, list[dict[str, np.ndarray]]]:
        """A new version of the actor weights to hand out."""
        self.version += 1
        return self.version, self.algo.actor_arrays()

    # Checkpoints hold only tensors, numbers, strings and containers: torch.load with
    # weights_only=True reads them back, so a checkpoint cannot run code.
    def save(self, path: Path, extra: dict[str, Any] | None = None) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {
            "format": CHECKPOINT_FORMAT,
            "config": config_mod.to_dict(self.cfg),
            "spec": self.spec.to_dict(),
            "algo": self.algo.state_dict(),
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
        state = load_checkpoint(path)
        if state["spec"] != self.spec.to_dict():
            raise ConfigError(f"{path}: checkpoint is for env spec {state['spec']}, not this run's")
        saved = state["config"]["algo"]
        for key in ARCHITECTURE:  # weights of another shape or meaning must not load
            if saved.get(key) != getattr(self.cfg.algo, key):
                raise ConfigError(
                    f"{path}: trained with algo.{key} = {saved.get(key)!r}, this run has "
                    f"{getattr(self.cfg.algo, key)!r}: pass --set algo.{key}={saved.get(key)}"
                )
        self.algo.load_state_dict(state["algo"])
        c = state["counters"]
        self.inserted, self.version = c["inserted"], c["version"]
        self.rng.bit_generator.state = state["rng"]
        replay = path.with_suffix(".replay.npz")
        if replay.exists():
            self.replay.load(replay)
            self.base_inserted, self.base_sampled = c["base_inserted"], c["base_sampled"]
        else:  # refill before training again, holding the ratio from here
            self.base_inserted, self.base_sampled = self.inserted, self.sampled
        return dict(state["extra"])


# The algo keys that fix what the weights mean.
ARCHITECTURE = ("name", "hidden", "box_head", "share_params", "layer_norm", "obs_norm")


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ConfigError(f"checkpoint {path} not found") from None
    except Exception as e:  # a truncated or foreign file; torch's own message is pages long
        raise ConfigError(f"{path}: not a readable checkpoint ({type(e).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"{path}: not a checkpoint of this program (format {CHECKPOINT_FORMAT})")
    # Checkpoints from before algo.box_head existed were all trained with the softmax head.
    algo = state["config"].setdefault("algo", {})
    algo.setdefault("box_head", "softmax")
    for key in ("share_params", "layer_norm", "obs_norm"):  # all off before the keys existed
        algo.setdefault(key, False)
    return state


def policy_from_checkpoint(path: Path) -> tuple[RunConfig, EnvSpec, Policy]:
    """The final actors of a run, ready to act: what evaluation and users load."""
    state = load_checkpoint(path)
    cfg = config_mod.from_dict(state["config"], source=str(path))
    spec = env_spec(cfg.env)
    if spec.to_dict() != state["spec"]:
        raise ConfigError(f"{path}: the env's spec changed since this checkpoint was written")
    policy = Policy(spec, cfg.algo, cfg.seed)
    actors = state["algo"]["actors"]
    arrays: list[dict[str, np.ndarray]] = [{} for _ in spec.agents]
    for key, value in actors.items():
        index, name = key.split(".", 1)
        arrays[int(index)][name] = value.numpy()
    policy.load(arrays, state["counters"]["version"])
    return cfg, spec, policy


@dataclass
class Trained:
    core: LearnerCore
    policy: Policy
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
    policy = Policy(spec, cfg.algo, cfg.seed + 3)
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
