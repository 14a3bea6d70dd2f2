"""Would one batched pass over a team's critics beat the per-agent loop? One critic step (forward,
backward, gradient clipping, Adam) of every critic of a config's team, three ways, taking turns
on the same batch, on one torch thread:

    loop     each critic on its own (what the learner does)
    bmm      the critics' weights kept stacked, one torch.baddbmm per layer, one backward
    vmap     torch.func.vmap of one critic over the stacked parameters

    python benchmarks/batched_critics.py --config configs/simple_speaker_listener.toml
    python benchmarks/batched_critics.py --config configs/simple_spread.toml \
        --set algo.share_params=false

prints, for fp32 and bf16 autocast,
    RESULT precision=<p> critics=<n> loop_ms=<x> bmm_ms=<y> vmap_ms=<z>
(milliseconds per step of all the critics, medians of the rounds).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as `marl` sets it, before torch loads
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_zenoh import config as config_mod  # noqa: E402
from marl_zenoh.algorithms.base import adam  # noqa: E402
from marl_zenoh.algorithms.maddpg import MADDPG  # noqa: E402
from marl_zenoh.roster import resolve  # noqa: E402
from marl_zenoh.specs import env_spec  # noqa: E402

Step = Callable[[], None]


def distinct_critics(cfg: config_mod.RunConfig) -> list[nn.Module]:
    spec = env_spec(cfg.env)
    team = next(t for t in resolve(cfg, spec) if t.kind in ("maddpg", "matd3"))
    algo = MADDPG(spec, team, cfg.seed)
    unique: dict[int, nn.Module] = {}
    for critic in algo.critics[0]:  # a shared group's members list one module
        unique.setdefault(id(critic), critic)
    return [m.net for m in unique.values()]  # type: ignore[attr-defined]


def steps(nets: list[nn.Module], batch: int, bf16: bool) -> dict[str, Step]:
    """The three ways, each on its own copy of the networks and optimiser state."""
    dim = nets[0][0].in_features
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(len(nets), batch, dim, generator=gen)
    y = torch.randn(len(nets), batch, generator=gen)

    def cast() -> contextlib.AbstractContextManager[object]:
        if not bf16:
            return contextlib.nullcontext()
        return torch.autocast("cpu", dtype=torch.bfloat16)

    def make() -> tuple[list[nn.Module], list[torch.optim.Adam]]:
        copies = [copy.deepcopy(n) for n in nets]
        return copies, [adam(n.parameters(), lr=1e-3) for n in copies]

    loop_nets, loop_opts = make()

    def loop() -> None:
        for g, (net, opt) in enumerate(zip(loop_nets, loop_opts, strict=True)):
            with cast():
                q = net(x[g]).squeeze(-1)
            loss = ((q - y[g]) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), 0.5)
            opt.step()

    # The batched ways at their best: the critics' parameters kept stacked for good (leaves of
    # shape [G, ...], one Adam over them: Adam is elementwise, so that is G Adams), each
    # critic's gradient clipped on its own slice.
    def clip_slices(params: list[torch.Tensor], clip: float) -> None:
        grads = [p.grad for p in params if p.grad is not None]
        norms = torch.stack([g.flatten(1).norm(dim=1) for g in grads]).norm(dim=0)  # [G]
        scale = (clip / (norms + 1e-6)).clamp(max=1.0)
        for g in grads:
            g.mul_(scale.view(-1, *[1] * (g.dim() - 1)))

    stacked_params, _ = torch.func.stack_module_state(make()[0])  # type: ignore[arg-type]
    leaves = {k: v.detach().clone().requires_grad_(True) for k, v in stacked_params.items()}
    linear = [k for k in range(len(nets[0])) if isinstance(nets[0][k], nn.Linear)]

    def leaf(t: torch.Tensor) -> torch.Tensor:
        return t.detach().clone().contiguous().requires_grad_(True)

    weights = [leaf(leaves[f"{k}.weight"].transpose(1, 2)) for k in linear]  # [G, in, out]
    biases = [leaf(leaves[f"{k}.bias"].unsqueeze(1)) for k in linear]  # [G, 1, out]
    bmm_params = [*weights, *biases]
    bmm_opt = adam(bmm_params, lr=1e-3)

    def bmm() -> None:
        with cast():
            h = x
            for j, (w, b) in enumerate(zip(weights, biases, strict=True)):
                if j == len(weights) - 1:  # the output layer in fp32, as the learner's MLP
                    with torch.autocast("cpu", enabled=False):
                        h = torch.baddbmm(b, h.float(), w)
                else:
                    h = torch.relu(torch.baddbmm(b, h, w))
        loss = ((h.squeeze(-1) - y) ** 2).mean(dim=1).sum()
        bmm_opt.zero_grad(set_to_none=True)
        loss.backward()
        clip_slices(bmm_params, 0.5)
        bmm_opt.step()

    base = copy.deepcopy(nets[0]).to("meta")
    vmap_params = list(leaves.values())
    vmap_opt = adam(vmap_params, lr=1e-3)

    def one(params: dict[str, torch.Tensor], xi: torch.Tensor) -> torch.Tensor:
        return torch.func.functional_call(base, params, (xi,)).squeeze(-1)

    def vmap() -> None:
        with cast():
            q = torch.func.vmap(one)(leaves, x)
        loss = ((q - y) ** 2).mean(dim=1).sum()
        vmap_opt.zero_grad(set_to_none=True)
        loss.backward()
        clip_slices(vmap_params, 0.5)
        vmap_opt.step()

    return {"loop": loop, "bmm": bmm, "vmap": vmap}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--set", action="append", default=[], help="config overrides, KEY=VALUE")
    ap.add_argument("--steps", type=int, default=20, help="per round and way")
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    torch.set_num_threads(1)
    cfg = config_mod.load(a.config, a.set)
    nets = distinct_critics(cfg)
    if len(nets) < 2:
        print(f"{Path(a.config).stem}: one critic network (a shared team), nothing to batch")
        return 0
    for bf16 in (False, True):
        ways = steps(nets, cfg.algo.batch_size, bf16)
        times: dict[str, list[float]] = {name: [] for name in ways}
        for step in ways.values():
            step()  # warm-up
        for _ in range(a.rounds):
            for name, step in ways.items():  # taking turns: the machine's drift hits all alike
                start = time.perf_counter()
                for _ in range(a.steps):
                    step()
                times[name].append((time.perf_counter() - start) / a.steps * 1000)
        ms = {name: float(np.median(t)) for name, t in times.items()}
        print(f"RESULT precision={'bf16' if bf16 else 'fp32'} critics={len(nets)} "
              + " ".join(f"{name}_ms={v:.2f}" for name, v in ms.items()))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
