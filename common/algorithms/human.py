"""Kind "human": a person at the keyboard, through `marl play`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from marl_zenoh.algorithms.fixed import FixedPolicy
from marl_zenoh.config import ConfigError
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec

# Arrow keys to MPE's movement components: 1 is -x, 2 +x, 3 -y, 4 +y, 0 no-op (the same order
# for Box and Discrete actions in mpe2).
ARROWS = {"left": 1, "right": 2, "down": 3, "up": 4}


class HumanPolicy(FixedPolicy):
    """The arrow keys held now move the agent (no key held: no-op). `held` is set by whoever
    reads the keyboard."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        for agent in self.agents:
            if agent.nvec or agent.act_dim < 5 or (agent.discrete and agent.act_dim != 5):
                raise ConfigError(
                    f"agent {agent.name}: a human drives MPE movement (Box(5+) or Discrete(5) "
                    f"actions), not {agent.space_name}"
                )
        self.held: set[str] = set()

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        out = []
        for agent, o in zip(self.agents, obs, strict=True):
            a = np.zeros((len(o), agent.act_dim), np.float32)
            pressed = [ARROWS[k] for k in sorted(self.held) if k in ARROWS]
            if agent.discrete:  # one movement: the first key held, or no-op
                a[:, pressed[0] if pressed else 0] = 1.0
            elif pressed:
                a[:, pressed] = 1.0
            else:
                a[:, 0] = 1.0
            out.append(a)
        return out
