"""Learner update speed alone: MADDPG.update on a fixed random batch, one torch thread, no
env, no bus. Compares algo variants on the same config.

    python benchmarks/update_speed.py --config configs/simple_spread.toml \
        --variant base algo.share_params=false algo.others_actions=replay \
        --variant shared algo.share_params=true

Prints one line per variant: UPDATES variant=<name> per_s=<x>.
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

from common import config as config_mod  # noqa: E402
from common.algorithms.maddpg import MADDPG  # noqa: E402
from common.replay import Transitions  # noqa: E402
from common.specs import EnvSpec, env_spec  # noqa: E402


def random_batch(spec: EnvSpec, n: int, rng: np.random.Generator) -> Transitions:
    def f(*shape: int) -> np.ndarray:
        return rng.random(shape, dtype=np.float32)

    return Transitions(
        obs=tuple(f(n, a.obs_dim) for a in spec.agents),
        act=tuple(f(n, a.act_dim) for a in spec.agents),
        rew=tuple(f(n) for _ in spec.agents),
        next_obs=tuple(f(n, a.obs_dim) for a in spec.agents),
        term=tuple(np.zeros(n, np.bool_) for _ in spec.agents),
        trunc=np.zeros(n, np.bool_),
        version=np.zeros(n, np.int64),
        steps=np.ones(n, np.uint8),
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--variant", nargs="+", action="append", required=True,
                    help="a name, then --set style overrides")  # fmt: skip
    ap.add_argument("--updates", type=int, default=50)
    a = ap.parse_args()
    torch.set_num_threads(1)
    for name, *sets in a.variant:
        cfg = config_mod.load(a.config, sets)
        spec = env_spec(cfg.env)
        algo = MADDPG(spec, cfg.algo, seed=0)
        batch = random_batch(spec, cfg.algo.batch_size, np.random.default_rng(0))
        for _ in range(5):  # warm-up
            algo.update(batch)
        start = time.perf_counter()
        for _ in range(a.updates):
            algo.update(batch)
        print(f"UPDATES variant={name} per_s={a.updates / (time.perf_counter() - start):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
