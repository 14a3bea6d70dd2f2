"""Train a config in one process (the library API, deterministic for a given config), evaluate
the final policies and print the learning benchmark's RESULT line; for speaker-listener also
the speaker's word for each goal colour, the code the listener must learn.

    python benchmarks/inprocess.py --config configs/simple_speaker_listener_dqn.toml \\
        --timesteps 600000 --seed 0 [--set roster.speaker.epsilon_decay_steps=20000 ...]

--every N also evaluates (50 episodes) every N updates while training, one JSON line each.
`perfect_speaker` below is a scripted speaker with the ideal code (the word is the goal
colour's index): --set roster.speaker.kind=scripted
--set roster.speaker.function=inprocess:perfect_speaker.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from marl_zenoh import MARL, ConfigError, config
from marl_zenoh.report import result_line


def perfect_speaker(obs: np.ndarray) -> int:
    return int(np.argmax(obs[:3]))


# What the speaker observes: its goal landmark's colour, one of mpe2's three (0.65 on the
# landmark's own channel, 0.15 on the others), not a one-hot.
GOAL_COLOURS = (0.15 + 0.5 * np.eye(3)).astype(np.float32)


def speaker_code(system: MARL) -> list[int] | None:
    """The speaker's greedy word for each goal colour, on speaker-listener."""
    names = system.spec.names
    if "speaker_0" not in names or "listener_0" not in names:
        return None
    obs = {a.name: np.zeros(a.obs_dim, np.float32) for a in system.spec.agents}
    words = []
    for colour in GOAL_COLOURS:
        obs["speaker_0"] = colour
        word = system.act(obs)["speaker_0"]  # an int (Discrete) or a vector (Box)
        words.append(int(word) if np.ndim(word) == 0 else int(np.argmax(word)))
    return words


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--timesteps", type=int, required=True)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--every", type=int, default=0, help="evaluate every N updates (0: never)")
    a = ap.parse_args()
    sets = [*a.set, *([f"seed={a.seed}"] if a.seed is not None else [])]
    try:
        system = MARL(config=config.load(a.config, sets))
    except ConfigError as e:
        raise SystemExit(f"error: {e}") from None

    def progress(s: MARL, _losses: Any) -> None:
        if a.every and s.updates % a.every == 0:
            r = s.test(episodes=50)
            line = {"updates": s.updates, "timesteps": s.timesteps, "return": r["return"]}
            print(json.dumps({**line, "code": speaker_code(s)}), flush=True)

    start = time.perf_counter()
    system.learn(a.timesteps, progress=False, callback=progress)
    wall = time.perf_counter() - start
    result = system.test(episodes=a.episodes)
    code = speaker_code(system)
    if code is not None:
        print(f"speaker's word per goal colour: {code}")
    print(result_line(result, system.timesteps, wall))


if __name__ == "__main__":
    main()
