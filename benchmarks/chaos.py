"""Random faults for N minutes against a real run on loopback: SIGKILL and SIGSTOP of workers,
learner SIGKILL + `--resume`, router restart on the same port.

    python benchmarks/chaos.py --minutes 10 [--workers 3] [--seed 0] [--out benchmarks/out/chaos]
    python benchmarks/chaos.py --rows [--window 15] [--workers 3]   # the hostile-client rows

--rows runs, one after the other against one signed run, what an outside client without the run
secret does, and prints one `ROW ...` line each:
    liveliness_flood  400 tokens under alive/worker/*: the learner's updates/s before, during and
                      after the flood (each a --window), and how many ghosts were booked or
                      named in a credit grant (should be 0);
    replayed_credit   one captured, signed ctl/credit sent again every 2 ms for a window: the
                      transitions/s before and during, and the copies the workers refused;
    metrics_overflow  {"return": <401-digit int>} on metrics/eval and metrics/worker/w0 for a
                      window while `marl monitor --once --json` watches: the monitor's exit code
                      and refusals, and whether training went on.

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
import contextlib
import json
import os
import random
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_zenoh import bus, codec, control, signing  # noqa: E402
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


def status_of(session: Any, timeout_s: float = 1.5) -> dict[str, Any] | None:
    for _, data in bus.query(session, bus.Keys("default").status, timeout_s=timeout_s):
        try:
            return control.decode_status(data)
        except codec.WireError:
            continue
    return None


def status_now(session: Any, wait_s: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + wait_s
    while (st := status_of(session)) is None:
        if time.monotonic() > deadline:
            raise SystemExit(f"the learner did not answer a status query for {wait_s:.0f} s")
    return st


def rates(session: Any, seconds: float) -> tuple[float, float]:
    """(updates/s, transitions/s) over the next `seconds`, from two status replies."""
    first = status_now(session)
    t0 = time.monotonic()
    time.sleep(seconds)
    last = status_now(session)
    dt = time.monotonic() - t0
    updates = (last["updates"] - first["updates"]) / dt
    return updates, (last["transitions"] - first["transitions"]) / dt


def pct(x: float, of: float) -> str:
    return f"{100 * x / of:.0f}%" if of else "-"


def row_liveliness_flood(session: Any, window: float, n: int = 400) -> str:
    keys = bus.Keys("default")
    named: set[str] = set()

    def on_credit(_key: str, data: bytes) -> None:
        with contextlib.suppress(codec.WireError):
            named.update(control.decode_json(data, control.MAX_CREDIT_BYTES).get("workers", {}))

    sub = bus.subscribe(session, keys.ctl("credit"), on_credit)
    before, _ = rates(session, window)
    ghosts = [f"ghost{i}" for i in range(n)]
    tokens = [bus.declare_token(session, keys.alive("worker", g)) for g in ghosts]
    during, _ = rates(session, window)
    st = status_of(session) or {"workers": {}}
    booked = sum(g in st["workers"] for g in ghosts)
    held = st.get("unverified_tokens", "-")
    for t in tokens:
        t.undeclare()
    after, _ = rates(session, window)
    del sub
    credited = len(named & set(ghosts))
    return (
        f"ROW liveliness_flood tokens={n} updates_per_s before={before:.1f} during={during:.1f} "
        f"({pct(during, before)}) after={after:.1f} ({pct(after, before)}) ghosts_booked={booked} "
        f"ghosts_credited={credited} tokens_held={held}"
    )


def worker_refusals(latest: dict[str, dict[str, Any]], reason: str) -> int:
    return sum(m.get("received", {}).get("credit", {}).get(reason, 0) for m in latest.values())


def row_replayed_credit(session: Any, window: float) -> str:
    keys = bus.Keys("default")
    latest: dict[str, dict[str, Any]] = {}

    def on_metrics(key: str, data: bytes) -> None:
        with contextlib.suppress(codec.WireError):
            latest[key.rsplit("/", 1)[-1]] = control.decode_json(data)

    captured: list[tuple[bytes, bytes | None]] = []
    subs = [
        bus.subscribe(session, keys.metrics("worker/*"), on_metrics),
        bus.subscribe_signed(session, keys.ctl("credit"), lambda k, d, t: captured.append((d, t))),
    ]
    _, before = rates(session, window)
    data, tag = captured[0]
    refused_before = worker_refusals(latest, "replayed")
    pub = bus.control_publisher(session, keys.ctl("credit"))
    stop = threading.Event()
    sent = [0]

    def replay() -> None:
        while not stop.wait(0.002):
            bus.put(pub, data, tag)
            sent[0] += 1

    thread = threading.Thread(target=replay, daemon=True)
    thread.start()
    _, during = rates(session, window)
    stop.set()
    thread.join(5)
    time.sleep(1.5)  # the workers' next metrics (every second here) count the last copies
    refused = worker_refusals(latest, "replayed") - refused_before
    del subs
    return (
        f"ROW replayed_credit replays={sent[0]} refused_by_workers={refused} "
        f"transitions_per_s before={before:.0f} during={during:.0f} ({pct(during, before)})"
    )


def row_metrics_overflow(session: Any, window: float, endpoint: str) -> str:
    keys = bus.Keys("default")
    poison = b'{"return": 1' + b"0" * 400 + b"}"
    pubs = [bus.metrics_publisher(session, keys.metrics(m)) for m in ("eval", "worker/w0")]
    monitor = subprocess.Popen(
        [sys.executable, "-m", "marl_zenoh.services.cli", "monitor", "--connect", endpoint,
         "--once", "--json", "--window", str(window)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    first = status_of(session) or {"updates": 0}
    done = threading.Event()
    sent = [0]

    def flood() -> None:
        while not done.wait(0.01):
            for p in pubs:
                p.put(poison)
                sent[0] += 1

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    try:  # read its output as it comes: a snapshot larger than a pipe's buffer would block it
        out, err = monitor.communicate(timeout=window + 120)
    except subprocess.TimeoutExpired:
        monitor.kill()
        out, err = monitor.communicate()
    finally:
        done.set()
        thread.join(5)
    last = status_of(session) or {"updates": 0}
    try:
        refused = json.loads(out).get("refused", {})
    except ValueError:
        refused = {"unreadable": 1}
    return (
        f"ROW metrics_overflow sent={sent[0]} monitor_exit={monitor.returncode} "
        f"monitor_refused={json.dumps(refused, separators=(',', ':'))} "
        f"traceback={'Traceback' in err} updates_during={last['updates'] - first['updates']}"
    )


def hostile_rows(a: argparse.Namespace) -> int:
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = out / "chaos.toml"
    # CONFIG ends in [worker]: the workers' metrics (their refusals) every second.
    cfg.write_text(CONFIG + "metrics_every_s = 1.0\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = Run(out, endpoint, {signing.SECRET_ENV: secrets.token_hex(16)})
    common = ["--config", str(cfg), "--connect", endpoint]
    run_dir = out / f"rows-{os.getpid()}"
    run.start("router", ["router", "--listen", endpoint])
    run.start("learner", ["learner", *common, "--run-dir", str(run_dir)])
    for i in range(a.workers):
        run.start(f"w{i}", ["worker", *common, "--id", f"w{i}"])
    session = bus.open_client(bus.Link((endpoint,), wait_s=30))
    try:
        while not ((st := status_of(session)) and st["updates"] > 200):
            time.sleep(0.5)
        print(row_liveliness_flood(session, a.window), flush=True)
        print(row_replayed_credit(session, a.window), flush=True)
        print(row_metrics_overflow(session, a.window, endpoint), flush=True)
        run.check_crashes()
        st = status_of(session)
        print(f"crashes={len(run.crashes)} rejected={st['rejected'] if st else '?'}", flush=True)
    finally:
        session.close()
        run.close()
    return 1 if run.crashes else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=float, default=8.0, help="mean seconds between faults")
    ap.add_argument("--out", default="benchmarks/out/chaos")
    ap.add_argument("--rows", action="store_true", help="the hostile-client rows instead")
    ap.add_argument("--window", type=float, default=15.0, help="seconds per --rows measurement")
    a = ap.parse_args()
    if a.rows:
        return hostile_rows(a)
    rng = random.Random(a.seed)
    out = Path(a.out)
    run_dir = out / "run"
    if run_dir.exists():
        raise SystemExit(f"{run_dir} exists: remove it or pass another --out")
    cfg = out / "chaos.toml"
    out.mkdir(parents=True, exist_ok=True)
    cfg.write_text(CONFIG)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = Run(out, endpoint, {signing.SECRET_ENV: secrets.token_hex(16)})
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
                    st = control.decode_status(data)
                except codec.WireError:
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
