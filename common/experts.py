"""Hand-written policies for mpe2's speaker-listener, as `algo.expert` (or a scripted team's
`function`) takes them: one flattened observation in, one action out as the env takes it.

One function serves both agents of a team, as a scripted team's function does: it tells them
apart by their observation (the speaker sees its goal's colour, 3 values; the listener its
velocity, the three landmarks relative to it and the speaker's word, 11). The speaker says the
goal's index (red 0, green 1, blue 2); the listener reads the word as that code and steers to
the landmark it names, braking as it comes near. With `algo.expert = "marl_zenoh.experts:
speaker_listener"` (Box actions, the configs' default) a team's early episodes show what the
task's solution looks like; `speaker_listener_discrete` is the same for
`continuous_actions = false`. The listener assumes the ideal code: where a learned speaker
says something else, it steers where that word would mean.
"""

from __future__ import annotations

import numpy as np

SPEAKER_OBS = 3  # the goal landmark's colour
LISTENER_OBS = 11  # velocity (2), three landmarks relative to the listener (6), the word (3)
GAIN, DAMPING = 5.0, 1.5  # force = GAIN * offset - DAMPING * velocity, each axis


def _force(obs: np.ndarray) -> np.ndarray:
    """The listener's force toward the landmark its word names, per axis."""
    if obs.shape != (LISTENER_OBS,):
        raise ValueError(f"a speaker-listener observation has 3 or 11 values, not {obs.shape}")
    goal = int(np.argmax(obs[8:11]))
    offset, velocity = obs[2 + 2 * goal : 4 + 2 * goal], obs[0:2]
    return np.asarray(GAIN * offset - DAMPING * velocity, np.float64)


def speaker_listener(obs: np.ndarray) -> np.ndarray:
    """Box actions: the speaker's word one-hot (Box(3)); the listener's push along -x, +x, -y,
    +y (Box(5), the first component mpe2's no-op)."""
    obs = np.asarray(obs, np.float32)
    if obs.shape == (SPEAKER_OBS,):
        return np.eye(3, dtype=np.float32)[int(np.argmax(obs))]
    fx, fy = np.clip(_force(obs), -1.0, 1.0)
    return np.array([0.0, max(-fx, 0), max(fx, 0), max(-fy, 0), max(fy, 0)], np.float32)


def speaker_listener_discrete(obs: np.ndarray) -> int:
    """Discrete actions: the speaker's word (Discrete(3)); the listener's move along the axis
    of the larger force (Discrete(5): 0 stay, 1 -x, 2 +x, 3 -y, 4 +y), staying once within
    reach."""
    obs = np.asarray(obs, np.float32)
    if obs.shape == (SPEAKER_OBS,):
        return int(np.argmax(obs))
    fx, fy = _force(obs)
    if max(abs(fx), abs(fy)) < 0.1:
        return 0
    if abs(fx) >= abs(fy):
        return 2 if fx > 0 else 1
    return 4 if fy > 0 else 3
