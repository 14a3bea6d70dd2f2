"""BenchMARL's MAPPO beside this project's on the same VMAS scenario, machine and wall time.

    python benchmarks/peer_benchmarl.py --setup            # BenchMARL in a venv of its own
    python benchmarks/peer_benchmarl.py --minutes 10 --seeds 0 1 2

For each seed it runs this project (`benchmarks/learning.py` on --config through `marl up`, 2
workers) and BenchMARL (its MAPPO with its own default experiment, algorithm and model
settings, in one process), one after the other, alternating which goes first from seed to
seed, each alone on the machine for the same wall budget. Both are scored alike: the return of
an episode summed over agents and over its `env.max_cycles` steps (BenchMARL's task is given
the same horizon), averaged over 100 evaluation episodes without exploration, at intervals
during the run and once at its end.

Writes --out/{ours,benchmarl}-s<seed>/curve.csv, a PNG with return against wall time and
against env steps for every run, and peer.json with the table it prints. BenchMARL is not a
dependency of this project: --setup installs it in --venv (default .venv-benchmarl) with the
versions this comparison was measured with.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / ".venv-benchmarl"
# The peer as measured: BenchMARL with the torchrl and tensordict it resolved to, on the CPU
# torch wheel (a torch that admits 2.14 pulls a CUDA build) and the VMAS this project pins.
PEER = ["torch>=2.4,<2.14", "benchmarl==1.5.2", "torchrl==0.11.1", "tensordict==0.11.0",
        "vmas==1.5.2"]  # fmt: skip


def setup(venv: Path) -> int:
    if not (venv / "bin" / "python").exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q"]
    return subprocess.run([*pip, *PEER]).returncode


def write_curve(path: Path, curve: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["wall_s", "steps", "return"])
        writer.writeheader()
        writer.writerows({k: c[k] for k in ("wall_s", "steps", "return")} for c in curve)


def read_curve(path: Path) -> list[dict[str, float]]:
    with path.open() as f:
        return [{k: float(row[k]) for k in ("wall_s", "steps", "return")}
                for row in csv.DictReader(f) if row["steps"] not in ("", "None")]  # fmt: skip


class BudgetSpent(Exception):
    pass


def peer_classes() -> None:
    """The BenchMARL callback, made where BenchMARL imports (the peer's venv). It is a module
    global because BenchMARL pickles its callbacks."""
    from benchmarl.experiment import Callback

    class Budget(Callback):
        """Records each evaluation's summed return; ends the run at the wall budget, after a
        last evaluation."""

        def __init__(self, started: float, seconds: float):
            super().__init__()
            self.started, self.seconds = started, seconds
            self.curve: list[dict[str, Any]] = []

        def on_evaluation_end(self, rollouts: list[Any]) -> None:
            returns = [float(r.get(("next", "agents", "reward")).sum()) for r in rollouts]
            self.curve.append({"wall_s": round(time.monotonic() - self.started, 1),
                               "steps": self.experiment.total_frames,
                               "return": sum(returns) / len(returns)})  # fmt: skip
            last = self.curve[-1]
            print(f"eval at {last['wall_s']:.0f}s, {last['steps']} steps: "
                  f"return {last['return']:.2f}", flush=True)  # fmt: skip

        def on_train_end(self, training_td: Any, group: str) -> None:
            if time.monotonic() - self.started >= self.seconds:
                self.experiment._evaluation_loop()
                raise BudgetSpent

    Budget.__qualname__ = "Budget"
    globals()["Budget"] = Budget


def peer_run(a: argparse.Namespace) -> int:
    """One BenchMARL run (in the peer's venv): MAPPO on the scenario until the budget, then a
    last evaluation; its curve to --out."""
    from importlib import metadata

    import torch
    from benchmarl.algorithms import MappoConfig
    from benchmarl.environments import VmasTask
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    from benchmarl.utils import seed_everything

    started = time.monotonic()
    peer_classes()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)

    budget = globals()["Budget"](started, a.minutes * 60)
    task = getattr(VmasTask, a.scenario.upper()).get_from_yaml()
    task.config["max_steps"] = a.max_cycles
    exp = ExperimentConfig.get_from_yaml()
    exp.max_n_frames = 10**10  # the wall budget ends the run
    exp.evaluation_interval = a.eval_every_frames
    exp.evaluation_episodes = 100
    exp.loggers, exp.render, exp.create_json = ["csv"], False, False
    exp.save_folder = str(out)
    experiment = Experiment(
        task=task,
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=a.seed,
        config=exp,
        callbacks=[budget],
    )
    try:
        seed_everything(a.seed)
        experiment._collection_loop()
    except BudgetSpent:
        pass
    finally:
        experiment.close()
    curve = budget.curve
    write_curve(out / "curve.csv", curve)
    summary = {
        "system": "benchmarl", "seed": a.seed, "final": curve[-1],
        "torch_threads": torch.get_num_threads(),
        "frames_per_batch": exp.on_policy_collected_frames_per_batch,
        "loadavg_end": os.getloadavg(),
        "versions": {n: metadata.version(n) for n in ("benchmarl", "torchrl", "tensordict",
                                                       "vmas", "torch")},
    }  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"RESULT return={curve[-1]['return']:.3f} steps={curve[-1]['steps']}", flush=True)
    return 0


def ours(a: argparse.Namespace, seed: int, out: Path) -> int:
    cmd = [sys.executable, str(ROOT / "benchmarks" / "learning.py"), "--config", a.config,
           "--minutes", str(a.minutes), "--seed", str(seed), "--out", str(out),
           "--eval-every", str(a.eval_every),
           "--set", f"env.max_cycles={a.max_cycles}"]  # fmt: skip
    print("$", " ".join(cmd), flush=True)
    return subprocess.run(cmd, cwd=ROOT).returncode


def peer(a: argparse.Namespace, seed: int, out: Path) -> int:
    python = Path(a.venv) / "bin" / "python"
    if not python.exists():
        print(f"no BenchMARL venv at {a.venv}: run with --setup first", file=sys.stderr)
        return 2
    cmd = [str(python), __file__, "--peer-run", "--seed", str(seed), "--minutes", str(a.minutes),
           "--out", str(out), "--scenario", a.scenario, "--max-cycles", str(a.max_cycles),
           "--eval-every-frames", str(a.eval_every_frames)]  # fmt: skip
    print("$", " ".join(cmd), flush=True)
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(cmd, cwd=ROOT, env=env).returncode


def plot(curves: dict[str, list[dict[str, float]]], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
    for label, curve in curves.items():
        style = {"color": "C0" if label.startswith("this") else "C1", "marker": ".",
                 "alpha": 0.8, "label": label}  # fmt: skip
        axes[0].plot([c["wall_s"] / 60 for c in curve], [c["return"] for c in curve], **style)
        counted = [c for c in curve if c["steps"] > 0]  # the log axis has no 0
        axes[1].plot([c["steps"] for c in counted], [c["return"] for c in counted], **style)
    axes[0].set_xlabel("wall time (minutes)")
    axes[1].set_xscale("log")  # the two systems' step counts are orders of magnitude apart
    axes[1].set_xlabel("env steps (log scale)")
    axes[0].set_ylabel("episode return, summed over agents")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[1].legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--setup", action="store_true", help="install BenchMARL in --venv and stop")
    ap.add_argument("--venv", default=str(VENV))
    ap.add_argument("--config", default="configs/vmas_simple_spread_mappo.toml")
    ap.add_argument("--scenario", default="simple_spread", help="BenchMARL's VMAS task")
    ap.add_argument("--max-cycles", type=int, default=25, help="both systems' episode length")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--eval-every", type=float, default=30.0, help="our evaluations (seconds)")
    ap.add_argument("--eval-every-frames", type=int, default=60_000,
                    help="BenchMARL's evaluations (frames, a multiple of its batch)")  # fmt: skip
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "peer"))
    ap.add_argument("--png", help="the figure (default --out/peer.png)")
    ap.add_argument("--only", choices=("ours", "benchmarl"), help="run one side only")
    ap.add_argument("--report", action="store_true", help="do not run: table and figure only")
    ap.add_argument("--peer-run", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.setup:
        return setup(Path(a.venv))
    if a.peer_run:
        return peer_run(a)

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for i, seed in enumerate(a.seeds if not a.report else []):
        sides = [("ours", ours), ("benchmarl", peer)]
        for name, run in sides if i % 2 == 0 else sides[::-1]:
            if a.only in (None, name) and run(a, seed, out / f"{name}-s{seed}") != 0:
                print(f"{name} seed {seed} failed", file=sys.stderr)
                return 1

    curves, rows = {}, []
    for seed in a.seeds:
        row: dict[str, Any] = {"seed": seed}
        for name, label in (("ours", "this project"), ("benchmarl", "BenchMARL")):
            path = out / f"{name}-s{seed}" / "curve.csv"
            if path.exists():
                curve = read_curve(path)
                curves[f"{label}, seed {seed}"] = curve
                row[name] = curve[-1]
        rows.append(row)
    print("| seed | this project: return | env steps | BenchMARL: return | env steps |")
    print("|---|---|---|---|---|")
    for row in rows:
        cells = [f"{row[n]['return']:.2f} | {row[n]['steps'] / 1e6:.2f}M" if n in row else "- | -"
                 for n in ("ours", "benchmarl")]  # fmt: skip
        print(f"| {row['seed']} | {cells[0]} | {cells[1]} |")
    title = f"MAPPO on vmas:{a.scenario}, {a.max_cycles}-step episodes, {a.minutes:g} min per run"
    png = Path(a.png or out / "peer.png")
    plot(curves, title, png)
    record = {"command": " ".join(sys.argv), "rows": rows, "title": title}
    (out / "peer.json").write_text(json.dumps(record, indent=2))
    print(f"wrote {png} and {out / 'peer.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
