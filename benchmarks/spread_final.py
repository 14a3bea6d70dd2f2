"""Where a spread policy's agents end: the final states of the evaluation episodes of a
checkpoint, to tell an assignment failure (two agents on one landmark, one left bare) from
a precision one (every landmark taken, each a little off).

    python benchmarks/spread_final.py benchmarks/out/spread10-s0/run/checkpoint.pt

Deterministic actions on the config's evaluation seeds, as `marl eval` runs them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_zenoh.learner import policy_from_checkpoint  # noqa: E402
from marl_zenoh.rollout import VectorEnv, env_actions  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--episodes", type=int, default=100)
    a = ap.parse_args()
    cfg, spec, policy = policy_from_checkpoint(a.checkpoint)
    if not cfg.env.name.startswith("simple_spread"):
        print(f"{cfg.env.name}: not a spread checkpoint", file=sys.stderr)
        return 2

    def final_state(env: Any) -> dict[str, float]:
        """Measured by VectorEnv after an episode's last step, before its reset."""
        w = env.world
        d = np.array([[np.linalg.norm(ag.state.p_pos - lm.state.p_pos) for ag in w.agents]
                      for lm in w.landmarks])  # fmt: skip  # [landmark, agent]
        out = {f"near{j}": float(x) for j, x in enumerate(d.min(axis=1))}
        out["takers"] = float(len(set(d.argmin(axis=1).tolist())))
        for j, ag in enumerate(w.agents):
            out[f"speed{j}"] = float(np.linalg.norm(ag.state.p_vel))
        return out

    seeds = [cfg.eval.seed + i for i in range(a.episodes)]
    venv = VectorEnv(cfg.env, spec, seeds, final_state)
    venv.reset()
    first: dict[int, dict[str, float]] = {}
    try:
        while len(first) < a.episodes:
            actions = env_actions(spec, policy.act(venv.obs, explore=False))
            for e in venv.step(actions)[1]:
                first.setdefault(e.env, e.measures)
    finally:
        venv.close()
    episodes = list(first.values())
    near = [[m[k] for k in m if k.startswith("near")] for m in episodes]
    speed = [m[k] for m in episodes for k in m if k.startswith("speed")]
    takers = [m["takers"] for m in episodes]
    n = np.concatenate(near)
    q = np.quantile(n, [0.25, 0.5, 0.75])
    print(f"episodes {a.episodes}: landmarks with distinct nearest agents in "
          f"{sum(k == len(near[0]) for k in takers)} episodes")  # fmt: skip
    print(f"nearest-agent distance: quartiles {q[0]:.3f} {q[1]:.3f} {q[2]:.3f}; covered (<0.1) "
          f"{(n < 0.1).mean():.0%}, within 0.15 {(n < 0.15).mean():.0%}, over 0.5 "
          f"{(n > 0.5).mean():.0%}")  # fmt: skip
    print(f"final agent speed: median {np.median(speed):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
