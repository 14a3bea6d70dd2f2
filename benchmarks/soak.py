"""Soak: a run with 2 workers, one of them SIGKILLed and restarted every few minutes, and the
resident memory of the learner and the workers sampled throughout.

    python benchmarks/soak.py --minutes 60 [--restart-every 180] [--out benchmarks/out/soak]

Memory slopes are least-squares fits of RSS over time after a warm-up (the replay fills and
torch allocates its pools first), in MB per hour; a restarted worker's samples start afresh,
so its slope is fitted per incarnation and averaged. Ends with one line:
    RESULT minutes=<m> restarts=<r> learner_rss_mb=<x> learner_slope_mb_per_h=<s>
           worker_rss_mb=<y> worker_slope_mb_per_h=<t> updates=<u> crashes=<c>
"""

from __future__ import annotations

import argparse
import contextlib
import json
import secrets
import signal
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from chaos import CONFIG, Run, free_port  # noqa: E402

from marl_zenoh import bus, codec, control, signing  # noqa: E402


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def slope_per_hour(points: list[tuple[float, float]]) -> float | None:
    if len(points) < 3:
        return None
    n = len(points)
    mt = sum(t for t, _ in points) / n
    mv = sum(v for _, v in points) / n
    var = sum((t - mt) ** 2 for t, _ in points)
    if var == 0:
        return None
    return sum((t - mt) * (v - mv) for t, v in points) / var * 3600


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--restart-every", type=float, default=180.0, help="seconds")
    ap.add_argument("--warmup", type=float, default=60.0, help="seconds not fitted")
    ap.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    ap.add_argument("--out", default="benchmarks/out/soak")
    a = ap.parse_args()
    out = Path(a.out)
    run_dir = out / "run"
    if run_dir.exists():
        raise SystemExit(f"{run_dir} exists: remove it or pass another --out")
    out.mkdir(parents=True, exist_ok=True)
    cfg = out / "soak.toml"
    cfg.write_text(CONFIG.replace("checkpoint_every_s = 5.0", "checkpoint_every_s = 60.0"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = Run(out, endpoint, {signing.SECRET_ENV: secrets.token_hex(16)})
    common = ["--config", str(cfg), "--connect", endpoint]
    run.start("router", ["router", "--listen", endpoint])
    run.start("learner", ["learner", *common, "--run-dir", str(run_dir)])
    for w in ("w0", "w1"):
        run.start(w, ["worker", *common, "--id", w])
    session = bus.open_client(bus.Link((endpoint,), wait_s=30))
    started = time.monotonic()
    end = started + a.minutes * 60
    next_restart = started + a.restart_every
    samples: dict[str, list[tuple[float, float]]] = {"learner": []}
    incarnations: dict[str, int] = {"w0": 0, "w1": 0}
    restarts, updates = 0, 0
    worker_started = {"w0": started, "w1": started}
    records = []
    try:
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= next_restart:
                run.kill("w1")
                run.start("w1", ["worker", *common, "--id", "w1"])
                incarnations["w1"] += 1
                worker_started["w1"] = time.monotonic()
                restarts += 1
                next_restart += a.restart_every
            run.check_crashes()
            record: dict[str, float | None] = {"t": round(now - started, 1)}
            for name in ("learner", "w0", "w1"):
                mb = rss_mb(run.procs[name].pid) if run.procs[name].poll() is None else None
                record[name] = mb
                key = name if name == "learner" else f"{name}#{incarnations[name]}"
                since = worker_started.get(name, started)
                if mb is not None and now - since >= a.warmup:
                    samples.setdefault(key, []).append((now - started, mb))
            for _, data in bus.query(session, bus.Keys("default").status, timeout_s=1.0):
                with contextlib.suppress(codec.WireError):
                    updates = control.decode_status(data)["updates"]
            record["updates"] = updates
            records.append(record)
            print(json.dumps(record), flush=True)
            time.sleep(max(0.0, a.every - (time.monotonic() - now)))
    finally:
        session.close()
        run.kill("learner", signal.SIGINT)
        time.sleep(0.5)
        run.close()
    (out / "rss.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    learner_slope = slope_per_hour(samples["learner"])
    worker_slopes = [
        s for k, pts in samples.items() if k != "learner" and (s := slope_per_hour(pts)) is not None
    ]
    worker_slope = sum(worker_slopes) / len(worker_slopes) if worker_slopes else None
    last = records[-1] if records else {}

    def fmt(x: float | None) -> str:
        return "nan" if x is None else f"{x:.1f}"

    worker_rss = max((v for k in ("w0", "w1") if (v := last.get(k)) is not None), default=None)
    print(
        f"RESULT minutes={a.minutes:g} restarts={restarts} "
        f"learner_rss_mb={fmt(last.get('learner'))} learner_slope_mb_per_h={fmt(learner_slope)} "
        f"worker_rss_mb={fmt(worker_rss)} worker_slope_mb_per_h={fmt(worker_slope)} "
        f"updates={updates} crashes={len(run.crashes)}",
        flush=True,
    )
    return 0 if not run.crashes else 1


if __name__ == "__main__":
    sys.exit(main())
