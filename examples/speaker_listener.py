"""The seed project's two-agent example, in one process: speaker-listener with discrete
actions, the speaker (3 words) trained with independent double DQN, the listener (5 moves) with
MADDPG, whose centralised critic takes the speaker's next word from the DQN's greedy choice.

    python examples/speaker_listener.py                     # the default budget
    python examples/speaker_listener.py --timesteps 20000   # a quick look

Prints the evaluation (100 fixed seeds, no exploration): each agent's return, the share of
episodes the listener ends on its goal (reach), the speaker's word for each goal colour, then a
RESULT line in the learning benchmark's format; saves the system to speaker_listener.pt and,
with --gif, an animation of one episode. Levels (summed return): random -74.2, the listener
parked at the landmarks' centroid -29.6, a hand-written discrete listener -16.6.
"""

from __future__ import annotations

import argparse
import time

import mpe2.simple_speaker_listener_v4 as speaker_listener
import numpy as np

from marl_zenoh import DQN, MADDPG, MARL
from marl_zenoh.report import result_line


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=600_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    ap.add_argument("--save", default="speaker_listener.pt")
    ap.add_argument("--gif", help="also write one episode as an animated GIF here")
    a = ap.parse_args()
    system = MARL(
        speaker_listener.parallel_env(continuous_actions=False),
        agents={
            # epsilon from 1 to 0.02 over 100k steps; the Q network's lr decays 10x in 15k updates
            "speaker_0": DQN(
                epsilon_start=1.0,
                epsilon_final=0.02,
                epsilon_decay_steps=100_000,
                lr_final_fraction=0.1,
                lr_decay_updates=15_000,
            ),
            "listener_0": MADDPG(),  # a constant learning rate
        },
        seed=a.seed,
        algo={"hidden": 256, "batch_size": 1024, "grad_clip": 0.5},
        learner={"samples_per_insert": 20.0, "learning_starts": min(25_600, a.timesteps // 2)},
        # the last 200k transitions: the listener follows the speaker's current code
        replay={"capacity": 200_000},
    )
    start = time.perf_counter()
    system.learn(total_timesteps=a.timesteps)
    wall = time.perf_counter() - start
    result = system.test(episodes=a.episodes)
    for agent, ret in result["agents"].items():
        print(f"{agent:12s} return {ret:8.2f} ± {result['agents_std'][agent]:.2f}")
    print(f"listener on its goal in {result['reach']:.0%} of episodes")
    obs = {"speaker_0": np.zeros(3, np.float32), "listener_0": np.zeros(11, np.float32)}
    words = []
    for colour in range(3):  # the goal's colour as the speaker sees it: 0.65 on its channel
        obs["speaker_0"] = (0.15 + 0.5 * np.eye(3, dtype=np.float32))[colour]
        words.append(int(system.act(obs)["speaker_0"]))
    print(f"speaker's word per goal colour: {words}")
    system.save(a.save)
    if a.gif:
        system.render(a.gif)
    print(result_line(result, system.timesteps, wall))


if __name__ == "__main__":
    main()
