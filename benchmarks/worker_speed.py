"""A worker's acting loop against raw env stepping, same K envs, same machine, one run.

    python benchmarks/worker_speed.py --config configs/simple_speaker_listener.toml --envs 8
    python benchmarks/worker_speed.py --config configs/vmas_simple_spread_mappo.toml --envs 1024

raw: K envs stepped with uniformly random actions (only env.step, reset at episode ends; for
a VMAS config, one batch of K envs stepped by VMAS itself);
worker: the worker's loop without the bus, on the weights a learner first hands out: batched
inference of every team's policy with exploration, stored actions mapped to the env's,
transitions stamped and folded, and every `worker.batch_transitions` encoded as the wire
message. The two take turns every --lockstep
steps (so a shared host's changing speed hits both alike); the medians of the rounds print
    RESULT env_steps_per_s=<worker> raw_env_steps_per_s=<raw> ratio=<worker/raw>
(an env step is one step of one env: K per lockstep step).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_zenoh import config as config_mod  # noqa: E402
from marl_zenoh import wire  # noqa: E402
from marl_zenoh.algorithms.kinds import learner_for  # noqa: E402
from marl_zenoh.replay import concat  # noqa: E402
from marl_zenoh.rollout import EVALUATE, Rollout, env_seeds, joint_policy, open_envs  # noqa: E402
from marl_zenoh.roster import resolve  # noqa: E402
from marl_zenoh.specs import env_spec, make_env  # noqa: E402
from marl_zenoh.vmas_env import is_vmas, make_vmas  # noqa: E402


class Raw:
    """Only env.step: random actions drawn up front, so drawing them costs nothing here."""

    def __init__(self, cfg: config_mod.RunConfig, k: int):
        self.envs = [make_env(cfg.env) for _ in range(k)]
        self.spaces = {a: self.envs[0].action_space(a) for a in self.envs[0].possible_agents}
        for i, env in enumerate(self.envs):
            env.reset(seed=i)
        for s in self.spaces.values():
            s.seed(0)
        self.pool = [{a: s.sample() for a, s in self.spaces.items()} for _ in range(997)]
        self.steps = 0

    def run(self, lockstep: int) -> int:
        """`lockstep` steps of every env; the env steps taken."""
        for _ in range(lockstep):
            for env in self.envs:
                _, _, term, trunc, _ = env.step(self.pool[self.steps % len(self.pool)])
                if all(term[a] or trunc[a] for a in self.spaces):
                    env.reset()
                self.steps += 1
        return lockstep * len(self.envs)

    def close(self) -> None:
        for env in self.envs:
            env.close()


class RawVmas:
    """Only VMAS's step of one batch of K envs: random actions drawn up front."""

    def __init__(self, cfg: config_mod.RunConfig, k: int):
        self.env = make_vmas(cfg.env, k, 0)
        self.env.reset()
        self.pool = [[self.env.get_random_action(a) for a in self.env.agents] for _ in range(16)]
        self.steps = 0

    def run(self, lockstep: int) -> int:
        for _ in range(lockstep):
            _, _, term, trunc, _ = self.env.step(self.pool[self.steps % len(self.pool)])
            if bool((term | trunc).all()):
                self.env.reset()
            self.steps += 1
        return lockstep * int(self.env.num_envs)

    def close(self) -> None:
        pass


class Worker:
    """The worker's loop without the bus."""

    def __init__(self, cfg: config_mod.RunConfig, k: int):
        spec = env_spec(cfg.env)
        teams = resolve(cfg, spec)
        policy = joint_policy(0, spec, teams, EVALUATE)
        cpu = torch.device("cpu")
        learners = [learner_for(spec, t, 0, cpu) for t in teams if t.trainable]
        policy.load({x.team.name: x.policy_arrays() for x in learners}, 1)  # a first hand-out
        venv = open_envs(cfg.env, spec, env_seeds(0, "w", k))
        self.rollout = Rollout(venv, policy, cfg.algo.n_step, cfg.algo.gamma)
        self.batch = cfg.worker.batch_transitions
        self.pending: list = []
        self.n = self.seq = 0

    def run(self, lockstep: int) -> int:
        for _ in range(lockstep):
            t, _ = self.rollout.step()
            self.pending.append(t)
            self.n += len(t)
            if self.n >= self.batch:
                msg = wire.TransitionMsg("w", "i", self.seq, 0, concat(self.pending), [])
                wire.encode_transitions(msg)
                self.pending, self.n, self.seq = [], 0, self.seq + 1
        return lockstep * self.rollout.venv.n

    def close(self) -> None:
        self.rollout.venv.close()


def measure(
    sides: dict[str, Raw | RawVmas | Worker], seconds: float, lockstep: int
) -> dict[str, float]:
    """Env steps per second of each side, taking turns in slices of `lockstep` steps, so a
    change in the machine's speed (a shared host) hits both alike."""
    steps = dict.fromkeys(sides, 0)
    spent = dict.fromkeys(sides, 0.0)
    while sum(spent.values()) < 2 * seconds:
        for name, side in sides.items():
            start = time.perf_counter()
            steps[name] += side.run(lockstep)
            spent[name] += time.perf_counter() - start
    return {name: steps[name] / spent[name] for name in sides}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--envs", type=int, help="K (default: worker.envs)")
    ap.add_argument("--seconds", type=float, default=5.0, help="per round and side")
    ap.add_argument("--lockstep", type=int, default=20, help="steps per turn of a side")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(1)  # as a worker runs
    cfg = config_mod.load(a.config)
    k = a.envs or cfg.worker.envs
    raw = RawVmas(cfg, k) if is_vmas(cfg.env.name) else Raw(cfg, k)
    sides: dict[str, Raw | RawVmas | Worker] = {"raw": raw, "worker": Worker(cfg, k)}
    measure(sides, 0.5, a.lockstep)  # warm-up
    rounds = [measure(sides, a.seconds, a.lockstep) for _ in range(a.rounds)]
    for side in sides.values():
        side.close()
    r = float(np.median([x["raw"] for x in rounds]))
    w = float(np.median([x["worker"] for x in rounds]))
    ratio = float(np.median([x["worker"] / x["raw"] for x in rounds]))
    per_round = ", ".join(f"{x['worker']:.0f}/{x['raw']:.0f}" for x in rounds)
    print(f"config {Path(a.config).stem}, {k} envs; rounds worker/raw {per_round}")
    print(f"RESULT env_steps_per_s={w:.0f} raw_env_steps_per_s={r:.0f} ratio={ratio:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
