"""Throughput of an on-policy run through the real processes: `marl up` with 1, 2 and 4
workers, each for a wall budget, then the learner's own counters.

    python benchmarks/onpolicy_throughput.py --config configs/simple_spread_mappo.toml --seconds 120

Per worker count it prints and writes (--out/throughput.json): env steps per second through
the learner (transitions inserted over the run's wall time), iterations, the mean batch, and
the share of transitions dropped, by reason (stale: acted with a policy more than max_lag
iterations old; full: beyond the queue's room), out of those that arrived. Ends with one line
per count:
    RESULT workers=<n> steps_per_s=<x> iterations=<k> batch=<b> dropped_share=<d>
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cpu_steal  # noqa: E402  (benchmarks/, beside this script)


def run(config: str, workers: int, seconds: float, out: Path, sets: list[str]) -> dict:
    run_dir = out / f"w{workers}"
    cmd = [sys.executable, "-m", "marl_zenoh.services.cli", "up", "--config", config,
           "--workers", str(workers), "--run", f"throughput-w{workers}", "--run-dir",
           str(run_dir), "--every", "30", "--set", f"learner.max_seconds={seconds}",
           "--set", "learner.max_env_steps=0"]  # fmt: skip
    for s in sets:
        cmd += ["--set", s]
    print("$", " ".join(cmd), flush=True)
    code = cpu_steal.call(cmd, run_dir / "host.json", cwd=ROOT)
    if code != 0:
        raise SystemExit(f"marl up exited with {code}")
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    last = json.loads(lines[-1])
    queues = last.get("rollouts") or {}
    used = sum(q["used"] for q in queues.values())
    dropped = {}
    for q in queues.values():
        for reason, n in q["dropped"].items():
            dropped[reason] = dropped.get(reason, 0) + n
    arrived = used + sum(dropped.values()) + sum(q["queued"] for q in queues.values())
    return {
        "workers": workers,
        "steps_per_s": round(last["transitions"] / max(last["elapsed_s"], 1e-9), 1),
        "transitions": last["transitions"],
        "iterations": last["updates"],
        "batch": round(used / max(len(queues), 1) / max(last["updates"], 1), 1),
        "dropped": dropped,
        "dropped_share": round(sum(dropped.values()) / max(arrived, 1), 4),
        "wall_s": last["elapsed_s"],
        "cpu_steal": cpu_steal.recorded(run_dir / "host.json"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "out" / "onpolicy-throughput"))
    ap.add_argument("--set", action="append", default=[], help="config override (repeatable)")
    a = ap.parse_args()
    out = Path(a.out)
    if out.exists():
        print(f"{out} exists: pass another --out", file=sys.stderr)
        return 2
    rows = [run(a.config, n, a.seconds, out, a.set) for n in a.workers]
    (out / "throughput.json").write_text(
        json.dumps(
            {"command": " ".join(sys.argv), "rows": rows, "versions": cpu_steal.versions()},
            indent=2,
        )
    )
    for r in rows:
        print(
            f"RESULT workers={r['workers']} steps_per_s={r['steps_per_s']} "
            f"iterations={r['iterations']} batch={r['batch']} dropped_share={r['dropped_share']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
