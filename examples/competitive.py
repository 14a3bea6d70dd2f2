"""A competitive match in one process: physical deception (simple_adversary), two good agents
trained with MADDPG against an adversary trained with DDPG, as in the paper's mixed runs.

    python examples/competitive.py                      # about 10 minutes on 2 cores
    python examples/competitive.py --timesteps 20000    # a quick look

Prints each team's return and the task's measures (good_success: a good agent ends on the
target; adversary_success: the adversary does), then a RESULT line, and saves the system to
adversary.pt (`marl eval --checkpoint adversary.pt --render match.gif` shows it).
"""

from __future__ import annotations

import argparse
import time

import mpe2.simple_adversary_v3 as adversary

from marl_zenoh import DDPG, MADDPG, MARL
from marl_zenoh.report import result_line


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=400_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    ap.add_argument("--save", default="adversary.pt")
    a = ap.parse_args()
    system = MARL(
        adversary.parallel_env(continuous_actions=True),
        agents={"adversary": DDPG(agents="adversary_*"), "good": MADDPG(agents="agent_*")},
        seed=a.seed,
        algo={"hidden": 128, "batch_size": 1024, "grad_clip": 0.5},
        learner={"samples_per_insert": 20.0, "learning_starts": min(25_600, a.timesteps // 2)},
    )
    start = time.perf_counter()
    system.learn(total_timesteps=a.timesteps)
    wall = time.perf_counter() - start
    result = system.test(episodes=a.episodes)
    for team, ret in result["teams"].items():
        print(f"{team:10s} return {ret:8.2f}")
    print(f"good agents on the target {result['good_success']:.0%}, "
          f"adversary on it {result['adversary_success']:.0%}")  # fmt: skip
    system.save(a.save)
    print(result_line(result, system.timesteps, wall))


if __name__ == "__main__":
    main()
