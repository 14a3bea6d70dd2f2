"""What speaker-listener allows with discrete actions: a hand-written listener that knows its
goal (privileged) and picks, each step, the move whose stopping point (where it would come to
rest coasting from the next velocity) lies nearest the goal. Discrete moves push along one
axis at a time, so this is slower than the continuous optimum (-11.8).

    python benchmarks/discrete_oracle.py --episodes 100

Prints RESULT return=<mean summed return> on the evaluation seeds 1000000 + i.
"""

from __future__ import annotations

import argparse

import numpy as np
from mpe2 import simple_speaker_listener_v4

MOVES = [np.zeros(2), np.array([-1.0, 0]), np.array([1.0, 0]), np.array([0, -1.0]),
         np.array([0, 1.0])]  # fmt: skip
# MPE physics: v' = (1 - damping) v + (sensitivity / mass) u dt = 0.75 v + 0.5 u; coasting from
# v' travels dt v' (1 + 0.75 + 0.75^2 + ...) = 0.4 v'.


def episode(seed: int) -> float:
    env = simple_speaker_listener_v4.parallel_env(continuous_actions=False, max_cycles=25)
    env.reset(seed=seed)
    world = env.unwrapped.world
    listener, goal = world.agents[0].goal_a, world.agents[0].goal_b
    total = 0.0
    for _ in range(25):
        rest = [listener.state.p_pos + 0.4 * (0.75 * listener.state.p_vel + 0.5 * u)
                for u in MOVES]  # fmt: skip
        move = int(np.argmin([np.linalg.norm(goal.state.p_pos - r) for r in rest]))
        _, rewards, _, _, _ = env.step({"speaker_0": 0, "listener_0": move})
        total += sum(rewards.values())
    env.close()
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100)
    a = ap.parse_args()
    returns = [episode(1_000_000 + i) for i in range(a.episodes)]
    print(f"RESULT return={np.mean(returns):.3f} std={np.std(returns):.3f}")


if __name__ == "__main__":
    main()
