"""A worker's acting loop against raw mpe2 stepping, same K envs, same machine, one run.

    python benchmarks/worker_speed.py --config configs/simple_speaker_listener.toml --envs 8

raw: K envs stepped with uniformly random actions (only env.step, reset at episode ends);
worker: the worker's loop without the bus: batched inference of every team's policy with
exploration, stored actions mapped to the env's, transitions stamped and folded, and every
`worker.batch_transitions` encoded as the wire message. Rounds alternate; the medians print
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
from marl_zenoh.replay import concat  # noqa: E402
from marl_zenoh.rollout import JointPolicy, Rollout, VectorEnv, env_seeds  # noqa: E402
from marl_zenoh.roster import resolve  # noqa: E402
from marl_zenoh.specs import env_spec, make_env  # noqa: E402


def raw(cfg: config_mod.RunConfig, k: int, seconds: float) -> float:
    """Only env.step: random actions drawn up front, so drawing them costs nothing here."""
    envs = [make_env(cfg.env) for _ in range(k)]
    spaces = {a: envs[0].action_space(a) for a in envs[0].possible_agents}
    for i, env in enumerate(envs):
        env.reset(seed=i)
    for s in spaces.values():
        s.seed(0)
    pool = [{a: s.sample() for a, s in spaces.items()} for _ in range(997)]
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for env in envs:
            _, _, term, trunc, _ = env.step(pool[steps % len(pool)])
            if all(term[a] or trunc[a] for a in spaces):
                env.reset()
            steps += 1
    rate = steps / (time.perf_counter() - start)
    for env in envs:
        env.close()
    return rate


def worker(cfg: config_mod.RunConfig, k: int, seconds: float) -> float:
    spec = env_spec(cfg.env)
    policy = JointPolicy(spec, resolve(cfg, spec), 0)
    policy.version = 1
    rollout = Rollout(VectorEnv(cfg.env, spec, env_seeds(0, "w", k)), policy, cfg.algo.n_step,
                      cfg.algo.gamma)  # fmt: skip
    pending, n, seq = [], 0, 0
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        t, _ = rollout.step()
        pending.append(t)
        n += len(t)
        steps += k
        if n >= cfg.worker.batch_transitions:
            wire.encode_transitions(wire.TransitionMsg("w", "i", seq, 0, concat(pending), []))
            pending, n, seq = [], 0, seq + 1
    rate = steps / (time.perf_counter() - start)
    rollout.venv.close()
    return rate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--envs", type=int, help="K (default: worker.envs)")
    ap.add_argument("--seconds", type=float, default=5.0, help="per round and side")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(1)  # as a worker runs
    cfg = config_mod.load(a.config)
    k = a.envs or cfg.worker.envs
    rates: dict[str, list[float]] = {"raw": [], "worker": []}
    for _ in range(a.rounds):
        rates["raw"].append(raw(cfg, k, a.seconds))
        rates["worker"].append(worker(cfg, k, a.seconds))
    r, w = float(np.median(rates["raw"])), float(np.median(rates["worker"]))
    print(f"config {Path(a.config).stem}, {k} envs; rounds raw {rates['raw']} worker "
          f"{rates['worker']}")  # fmt: skip
    print(f"RESULT env_steps_per_s={w:.0f} raw_env_steps_per_s={r:.0f} ratio={w / r:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
