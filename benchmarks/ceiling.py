"""The best speaker-listener return each action head allows, measured in the real env.

    python benchmarks/ceiling.py --episodes 100

For each evaluation seed the listener's 25 moves are optimised open-loop (Adam on a
differentiable copy of MPE's physics: p += v dt, then v = (1 - damping) v + accel u dt)
knowing the goal, with u built from a Box(0, 1) action by each head:
  sigmoid: every component in (0, 1) on its own (the whole box);
  softmax: a point of the simplex, so |u_x| + |u_y| <= 1 (the paper's head).
"late" plans the same way except that the first move must serve all three landmarks as the
goal (averaged: the goal is uniform over them): a listener only hears the goal from the
speaker's first message, one step in, so a policy's first move cannot depend on it.
The plans are then replayed in mpe2 and the env's own rewards summed over both agents: an
upper bound for a policy with that head (the physics is deterministic, so open-loop plans
lose nothing), up to the optimiser's gap. Prints one CEILING line per head and variant, the
modelled return beside the env's as a check of the physics copy.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_zenoh.config import EnvConfig  # noqa: E402
from marl_zenoh.specs import make_env  # noqa: E402

CYCLES = 25


def plan(p0: torch.Tensor, landmarks: torch.Tensor, head: str, late: bool, world: dict) -> tuple:
    """Open-loop Box actions [N, 3, CYCLES, 5] for each landmark as the goal, maximising the
    summed -distance^2; with `late` the first move is one for all three goals (it is made
    before the listener hears which). Returns the actions and the modelled returns [N, 3]."""
    n, k = landmarks.shape[:2]
    first = torch.zeros(n, 1 if late else k, 1, 5, requires_grad=True)
    rest = torch.zeros(n, k, CYCLES - 1, 5, requires_grad=True)
    opt = torch.optim.Adam([first, rest], lr=0.2)
    squash = torch.sigmoid if head == "sigmoid" else lambda x: torch.softmax(x, -1)

    def rollout() -> tuple[torch.Tensor, torch.Tensor]:
        a = squash(torch.cat([first.expand(n, k, 1, 5), rest], dim=2))
        u = torch.stack([a[..., 2] - a[..., 1], a[..., 4] - a[..., 3]], -1) * world["accel"]
        p = p0[:, None].expand(n, k, 2).clone()
        v, ret = torch.zeros_like(p), torch.zeros(n, k)
        for t in range(CYCLES):
            p = p + v * world["dt"]
            v = v * (1 - world["damping"]) + u[:, :, t] * world["dt"]
            ret = ret - 2 * ((p - landmarks) ** 2).sum(-1)  # both agents get it
        return a, ret

    for _ in range(1500):
        _, ret = rollout()
        opt.zero_grad()
        (-ret.mean()).backward()  # the goal is uniform over the landmarks
        opt.step()
    with torch.no_grad():
        a, ret = rollout()
    return a.numpy(), ret.numpy()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1_000_000, help="first env seed (eval.seed)")
    a = ap.parse_args()
    cfg = EnvConfig(name="simple_speaker_listener_v4", max_cycles=CYCLES)
    envs = [make_env(cfg) for _ in range(a.episodes)]
    for i, env in enumerate(envs):
        env.reset(seed=a.seed + i)
    worlds = [env.unwrapped.world for env in envs]
    listeners = [w.agents[0].goal_a for w in worlds]
    goals = [w.agents[0].goal_b for w in worlds]
    which = [w.landmarks.index(g) for w, g in zip(worlds, goals, strict=True)]
    p0 = torch.tensor(np.array([ls.state.p_pos for ls in listeners]), dtype=torch.float32)
    marks = np.array([[lm.state.p_pos for lm in w.landmarks] for w in worlds])
    landmarks = torch.tensor(marks, dtype=torch.float32)
    w0, l0 = worlds[0], listeners[0]
    physics = {"dt": w0.dt, "damping": w0.damping, "accel": l0.accel or 5.0}
    assert l0.mass == 1.0 and l0.max_speed is None and not l0.u_noise, "physics model out of date"
    for head in ("sigmoid", "softmax"):
        for late in (False, True):
            plans, modelled = plan(p0, landmarks, head, late, physics)
            actions = plans[np.arange(a.episodes), which]
            model = modelled[np.arange(a.episodes), which].mean()
            returns, reach = [], []
            for i, env in enumerate(envs):
                env.reset(seed=a.seed + i)
                total = 0.0
                for t in range(CYCLES):
                    act = {"speaker_0": np.zeros(3, np.float32), "listener_0": actions[i, t]}
                    _, rew, _, _, _ = env.step(act)
                    total += sum(rew.values())
                d = np.linalg.norm(listeners[i].state.p_pos - goals[i].state.p_pos)
                returns.append(total)
                reach.append(d < listeners[i].size + goals[i].size)
            variant = "late" if late else "told"
            print(f"CEILING head={head} goal={variant} return={np.mean(returns):.3f} "
                  f"reach={np.mean(reach):.3f} modelled={model:.3f} "
                  f"episodes={a.episodes}", flush=True)  # fmt: skip
    for env in envs:
        env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
