"""One arm of a hyper-parameter study, in-process: the same learner and acting code as the
distributed run, for a fixed number of env steps, with evaluations along the way.

    python benchmarks/ablation.py --config configs/simple_speaker_listener.toml \
        --steps 1000000 --label lr3e-4 --set algo.actor_lr=3e-4 --set algo.critic_lr=3e-4

In-process runs are deterministic and use one core, so two arms run side by side on a
2-core machine; wall time is reported but compare arms by steps. Appends one JSON line per
arm to --out (default benchmarks/out/ablation.jsonl) and ends with an ABLATION line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_zenoh import config as config_mod  # noqa: E402
from marl_zenoh.evaluation import evaluate  # noqa: E402
from marl_zenoh.learner import LearnerCore, learn  # noqa: E402
from marl_zenoh.rollout import Policy  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--eval-every", type=int, default=100_000, help="env steps between evals")
    ap.add_argument("--label", required=True)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "ablation.jsonl"))
    a = ap.parse_args()
    cfg = config_mod.load(a.config, a.set)
    curve: list[dict[str, float]] = []
    start = time.perf_counter()
    next_eval = [a.eval_every]

    def on_update(core: LearnerCore, _metrics: dict[str, float]) -> None:
        if core.inserted < next_eval[0]:
            return
        next_eval[0] += a.eval_every
        policy = Policy(core.spec, cfg.algo, 0)
        policy.load(core.algo.actor_arrays(), core.version)
        r = evaluate(policy, cfg.env, core.spec, cfg.eval.episodes, cfg.eval.seed)
        point = {"steps": core.inserted, "updates": core.updates,
                 "wall_s": round(time.perf_counter() - start, 1), "return": round(r["return"], 3),
                 "reach": r.get("reach"), "distance": r.get("distance")}  # fmt: skip
        curve.append(point)
        print(json.dumps(point), flush=True)

    trained = learn(cfg, a.steps, on_update=on_update)
    final = evaluate(trained.policy, cfg.env, trained.core.spec, cfg.eval.episodes, cfg.eval.seed)
    best = max([c["return"] for c in curve] + [final["return"]])
    record = {"label": a.label, "config": a.config, "overrides": a.set, "steps": a.steps,
              "updates": trained.core.updates, "wall_s": round(trained.wall_s, 1),
              "final": final, "best": best, "curve": curve}  # fmt: skip
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, "a") as f:
        f.write(json.dumps(record) + "\n")
    print(f"ABLATION label={a.label} final={final['return']:.3f} "
          f"reach={final.get('reach', float('nan')):.3f} best={best:.3f} "
          f"updates={trained.core.updates} wall_s={trained.wall_s:.0f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
