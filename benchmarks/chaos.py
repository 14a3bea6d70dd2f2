"""Random faults for N minutes against a real run on loopback: SIGKILL and SIGSTOP of workers,
learner SIGKILL + `--resume`, router restart on the same port.

    python benchmarks/chaos.py --minutes 10 [--workers 3] [--seed 0] [--out benchmarks/out/chaos]

Watches the learner's status every 0.25 s and ends with one line:
    RESULT faults=<n> crashes=<c> lost=<l> stalls_over_1s=<s> gaps_unexplained=<g> refused=<r>
crashes: processes that exited without being killed by the benchmark; lost: transition
messages missing from a worker that no fault touched while the current learner ran
(outage_gaps of untouched workers; a router restart touches every worker, since the messages
in flight on its links are lost with them);
stalls_over_1s: status queries that took over 1 s, or went unanswered, while the learner and
the router were up and had been for 10 s; gaps_unexplained: messages missing while a worker
was alive throughout (the status `gaps`, summed over every learner incarnation); refused:
transition messages the learner refused, any reason (`over_credit` included), summed likewise:
the workers are honest, so each would be a defect. All but faults should be 0.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_zenoh import bus, wire  # noqa: E402
from marl_zenoh.services.launcher import free_port  # noqa: E402

CONFIG = """
seed = 0
[env]
name = "simple_speaker_listener_v4"
[algo]
hidden = 32
batch_size = 64
[replay]
capacity = 50000
[learner]
samples_per_insert = 4.0
learning_starts = 500
insert_slack = 2000
publish_every = 5
metrics_every_s = 1.0
checkpoint_every_s = 5.0
worker_timeout_s = 3.0
[worker]
envs = 2
batch_transitions = 50
"""


class Run:
    """The processes of one run, each `marl` subcommand its own process group."""

    def __init__(self, out: Path, endpoint: str, env: dict[str, str]):
        self.out = out
        self.endpoint = endpoint
        self.env = {**os.environ, **env, "PYTHONUNBUFFERED": "1"}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.expected_exit: set[str] = set()
        self.crashes: list[str] = []
        (out / "logs").mkdir(parents=True, exist_ok=True)

    def start(self, name: str, args: list[str]) -> None:
        log = (self.out / "logs" / f"{name}.log").open("ab")
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "marl_zenoh.services.cli", *args], cwd=ROOT, env=self.env,
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True,
        )  # fmt: skip
        log.close()
        self.expected_exit.discard(name)

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs[name]
        if sig in (signal.SIGKILL, signal.SIGTERM):
            self.expected_exit.add(name)
        if p.poll() is None:
            os.killpg(p.pid, sig)
            if sig == signal.SIGKILL:
                p.wait(10)

    def check_crashes(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None and name not in self.expected_exit:
                self.crashes.append(f"{name} exited {p.returncode}")
                self.expected_exit.add(name)

    def close(self) -> None:
        for name in self.procs:
            self.expected_exit.add(name)
            p = self.procs[name]
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGCONT)
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=float, default=8.0, help="mean seconds between faults")
    ap.add_argument("--out", default="benchmarks/out/chaos")
    a = ap.parse_args()
    rng = random.Random(a.seed)
    out = Path(a.out)
    run_dir = out / "run"
    if run_dir.exists():
        raise SystemExit(f"{run_dir} exists: remove it or pass another --out")
    cfg = out / "chaos.toml"
    out.mkdir(parents=True, exist_ok=True)
    cfg.write_text(CONFIG)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = Run(out, endpoint, {wire.SECRET_ENV: secrets.token_hex(16)})
    common = ["--config", str(cfg), "--connect", endpoint]
    learner_args = ["learner", *common, "--run-dir", str(run_dir)]
    workers = [f"w{i}" for i in range(a.workers)]
    run.start("router", ["router", "--listen", endpoint])
    run.start("learner", learner_args)
    for w in workers:
        run.start(w, ["worker", *common, "--id", w])
    session = bus.open_client(bus.Link((endpoint,), wait_s=30))
    faults: list[str] = []
    touched: set[str] = set()
    stalls = 0
    gaps_total = 0  # summed at each learner kill and at the end
    lost_total = 0
    stopped: dict[str, float] = {}  # SIGSTOPped worker -> when to continue it
    settled_at = time.monotonic() + 20.0  # the first start
    last: dict[str, Any] | None = None
    end = time.monotonic() + a.minutes * 60
    next_fault = time.monotonic() + 20.0 + rng.expovariate(1 / a.every)

    refused: dict[str, int] = {}  # per reason, summed at each learner kill and at the end

    def books(st: dict[str, Any] | None) -> tuple[int, int]:
        if not st:
            return 0, 0
        for reason, count in st["rejected"].items():
            refused[reason] = refused.get(reason, 0) + count
        ws = st["workers"]
        gaps = sum(w["gaps"] for w in ws.values())
        return gaps, sum(w.get("outage_gaps", 0) for n, w in ws.items() if n not in touched)

    try:
        while time.monotonic() < end:
            t = time.monotonic()
            replies = bus.query(session, bus.Keys("default").status, timeout_s=1.5)
            took = time.monotonic() - t
            st = None
            for _, data in replies:
                try:
                    st = wire.decode_status(data)
                except wire.WireError:
                    continue
            if t > settled_at and (st is None or took > 1.0):
                stalls += 1
                print(f"stall: status {'unanswered' if st is None else f'{took:.2f} s'}",
                      flush=True)  # fmt: skip
            if st is not None:
                last = st
            for w, when in list(stopped.items()):
                if time.monotonic() >= when:
                    run.kill(w, signal.SIGCONT)
                    del stopped[w]
            run.check_crashes()
            if time.monotonic() >= next_fault and not stopped:
                kind = rng.choice(["kill_worker", "stop_worker", "kill_learner", "router"])
                w = rng.choice(workers)
                faults.append(f"{kind} {w if 'worker' in kind else ''}".strip())
                print(f"[{a.minutes * 60 - (end - time.monotonic()):7.1f}s] fault {faults[-1]}",
                      flush=True)  # fmt: skip
                if kind == "kill_worker":
                    touched.add(w)
                    run.kill(w)
                    run.start(w, ["worker", *common, "--id", w])
                elif kind == "stop_worker":
                    touched.add(w)
                    run.kill(w, signal.SIGSTOP)
                    stopped[w] = time.monotonic() + rng.uniform(1.0, 15.0)
                elif kind == "kill_learner":
                    g, lost = books(last)
                    gaps_total, lost_total = gaps_total + g, lost_total + lost
                    touched.clear()  # a new learner's books start afresh (its own baselines)
                    run.kill("learner")
                    run.start("learner", [*learner_args, "--resume"])
                    last = None
                    settled_at = time.monotonic() + 12.0  # torch import and resume
                else:
                    touched.update(workers)  # every link drops: in-flight messages are lost
                    run.kill("router")
                    run.start("router", ["router", "--listen", endpoint])
                    settled_at = time.monotonic() + 6.0
                next_fault = time.monotonic() + rng.expovariate(1 / a.every) + 2.0
            time.sleep(max(0.0, 0.25 - (time.monotonic() - t)))
        g, lost = books(last)
        gaps_total, lost_total = gaps_total + g, lost_total + lost
    finally:
        session.close()
        run.close()
    summary = {"faults": faults, "crashes": run.crashes, "refused": refused, "last_status": last}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    for c in run.crashes:
        print("crash:", c)
    print(
        f"RESULT faults={len(faults)} crashes={len(run.crashes)} lost={lost_total} "
        f"stalls_over_1s={stalls} gaps_unexplained={gaps_total} refused={sum(refused.values())}",
        flush=True,
    )
    if refused:
        print("refused by reason:", refused)
    return 0 if not (run.crashes or lost_total or stalls or gaps_total or refused) else 1


if __name__ == "__main__":
    sys.exit(main())
