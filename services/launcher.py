"""`marl up`: router, learner and N workers (and optionally an evaluator) as separate OS
processes on this machine, with progress, runtime scaling, workers kept at their count (one
that dies is restarted, with backoff and a bound) and a clean shutdown."""

from __future__ import annotations

import contextlib
import os
import queue
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from marl_zenoh import bus, codec, control, receive, signing
from marl_zenoh.receive import Receiver, Topic
from marl_zenoh.report import summary
from marl_zenoh.services.runtime import PARENT_ENV, StopFlag, load_secret, log

SECRET_FILE = "run.secret"  # in the run dir, mode 0600: what a hand-started process needs
# A scale request from a `marl scale` that started this long before the launcher is stale (its
# clock may run a little behind the launcher's).
SCALE_STALE_S = 60.0
# A worker that dies is restarted after RESTART_FIRST_S, doubling with each restart in the last
# RESTART_WINDOW_S up to RESTART_MOST_S; after `restarts` of them in the window it is given up
# on, so a worker that cannot run (a broken env) neither spins nor ends the run.
RESTART_FIRST_S = 1.0
RESTART_MOST_S = 30.0
RESTART_WINDOW_S = 300.0
RESTARTS = 5
# Exit codes of a worker that was asked to stop (the learner's stop, SIGINT or SIGTERM): not
# restarted.
STOPPED = (0, 130, -signal.SIGTERM, -signal.SIGINT)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_secret(run_dir: Path) -> tuple[bytes, Path | None]:
    """The run secret every child signs and checks with: the caller's (MARL_RUN_SECRET or
    MARL_RUN_SECRET_FILE) if set, else the run dir's run.secret, made on first use."""
    given = load_secret()
    if given is not None:
        return given, None
    path = run_dir / SECRET_FILE
    if not path.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32) + "\n")
    return path.read_bytes().strip(), path


class Child:
    def __init__(self, name: str, args: list[str], log_dir: Path, env: dict[str, str]):
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self.log_file: IO[bytes] = self.log_path.open("ab")
        cmd = [sys.executable, "-m", "marl_zenoh.services.cli", *args]
        # Own process group: a terminal's Ctrl-C reaches only the launcher, which then stops the
        # children in order (learner first, so it checkpoints and tells workers to stop).
        self.proc = subprocess.Popen(
            cmd,
            stdout=self.log_file,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env={**os.environ, **env, "PYTHONUNBUFFERED": "1", PARENT_ENV: str(os.getpid())},
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            self.proc.send_signal(sig)

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s: killing it", self.name, timeout)
            self.proc.kill()
            return self.proc.wait()
        finally:
            self.log_file.close()

    def tail(self, lines: int = 5) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


class Launcher:
    def __init__(
        self,
        config_args: list[str],
        run_name: str,
        run_dir: Path,
        endpoint: str,
        envs: int | None,
        evaluator: bool,
        resume: bool,
        env: dict[str, str] | None = None,
        restarts: int = RESTARTS,
    ):
        self.env = env or {}
        self.most_restarts = restarts
        self.config_args = config_args
        self.run_name = run_name
        self.run_dir = run_dir
        self.endpoint = endpoint
        self.envs = envs
        self.evaluator = evaluator
        self.resume = resume
        self.log_dir = run_dir / "logs"
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.workers: list[Child] = []
        self.next_worker = 0
        self.others: dict[str, Child] = {}
        self.target = 0  # the workers asked for (--workers, marl scale)
        self.due: dict[str, float] = {}  # worker name -> when it restarts (monotonic)
        self.restarted: dict[str, list[float]] = {}  # worker name -> its restarts' times
        self.given_up: list[str] = []
        self.restarts = 0

    def common(self) -> list[str]:
        return ["--connect", self.endpoint, "--run", self.run_name]

    def start_router(self) -> None:
        self.others["router"] = Child(
            "router", ["router", "--listen", self.endpoint], self.log_dir, self.env
        )

    def start_learner(self) -> None:
        args = ["learner", *self.config_args, *self.common(), "--run-dir", str(self.run_dir)]
        if self.resume:
            args.append("--resume")
        self.others["learner"] = Child("learner", args, self.log_dir, self.env)
        if self.evaluator:
            out = ["--out", str(self.run_dir / "eval.jsonl")]
            self.others["evaluator"] = Child(
                "evaluator",
                ["eval", *self.config_args, *self.common(), *out],
                self.log_dir,
                self.env,
            )

    def start_worker(self, name: str) -> None:
        args = ["worker", *self.config_args, *self.common(), "--id", name]
        if self.envs:
            args += ["--envs", str(self.envs)]
        self.workers.append(Child(name, args, self.log_dir, self.env))
        log.info("started worker %s (pid %d)", name, self.workers[-1].proc.pid)

    def scale(self, n: int) -> None:
        """n workers: new ones started, the newest stopped (a pending restart first). Workers
        given up on are forgotten: the operator's request starts afresh."""
        self.target, self.given_up = n, []
        while len(self.workers) + len(self.due) < n:
            self.start_worker(f"w{self.next_worker}")
            self.next_worker += 1
        while len(self.workers) + len(self.due) > n and self.due:
            del self.due[max(self.due, key=lambda name: int(name[1:]))]
        stopping = []
        while len(self.workers) > n:  # all told at once, so scaling down takes one stop's time
            stopping.append(self.workers.pop())
            stopping[-1].signal(signal.SIGTERM)
        for w in stopping:
            w.wait(20)
            log.info("stopped worker %s", w.name)

    def supervise(self, say: Callable[[str], None]) -> None:
        """Keep the worker count: a worker that died is restarted after its backoff, one that
        was asked to stop gives its place up, one restarted `restarts` times in the window is
        given up on. `say` tells the operator, one line each."""
        now = time.monotonic()
        for w in [w for w in self.workers if not w.alive()]:
            self.workers.remove(w)
            code = w.wait(0)
            if code in STOPPED:  # the learner's stop, or someone's signal: not a crash
                self.target -= 1
                say(f"worker {w.name} exited with {code}: {w.tail(1)}")
                continue
            recent = [t for t in self.restarted.get(w.name, []) if now - t < RESTART_WINDOW_S]
            self.restarted[w.name] = recent
            if len(recent) >= self.most_restarts:
                self.given_up.append(w.name)
                say(f"worker {w.name} exited with {code} after {len(recent)} restarts in "
                    f"{RESTART_WINDOW_S:.0f} s: given up on (see {w.log_path}; marl scale "
                    f"starts workers again): {w.tail(1)}")  # fmt: skip
                continue
            delay = min(RESTART_MOST_S, RESTART_FIRST_S * 2 ** len(recent))
            self.due[w.name] = now + delay
            say(f"worker {w.name} exited with {code}, restarting it in {delay:.0f} s: "
                f"{w.tail(1)}")  # fmt: skip
        for name, when in sorted(self.due.items()):
            if when <= now:
                del self.due[name]
                self.restarted[name].append(now)
                self.restarts += 1
                self.start_worker(name)

    def shutdown(self) -> dict[str, int]:
        """Learner first (it checkpoints and tells workers to stop), then the rest, router last."""
        codes: dict[str, int] = {}
        learner = self.others.get("learner")
        if learner:
            learner.signal(signal.SIGINT)
            codes["learner"] = learner.wait(120)
        rest = [
            *self.workers,
            *(c for n, c in self.others.items() if n not in ("router", "learner")),
        ]
        for child in rest:
            child.signal(signal.SIGTERM)
        for child in rest:
            codes[child.name] = child.wait(20)
        router = self.others.get("router")
        if router:
            router.signal(signal.SIGTERM)
            codes["router"] = router.wait(10)
        return codes


def returns_text(st: dict[str, Any]) -> str:
    """return(100): summed over agents for a one-team run, else each team's own and the sum."""

    def fmt(r: float | None) -> str:
        return "-" if r is None else f"{r:7.2f}"

    teams = st.get("return_recent") or {}
    if len(teams) <= 1:
        return f"return(100) {fmt(st.get('return_recent_total'))}"
    each = "  ".join(f"{name} {fmt(r).strip()}" for name, r in teams.items())
    return f"return(100) {each}  sum {fmt(st.get('return_recent_total')).strip()}"


def progress_line(
    st: dict[str, Any], ev: dict[str, Any] | None, launcher: Launcher | None = None
) -> str:
    """One line of the run's progress from the learner's status `st`; with the launcher, the
    workers as the learner sees them alive out of those asked for, and the restarts."""
    alive = sum(w["alive"] for w in st["workers"].values())
    gaps = sum(w["gaps"] for w in st["workers"].values())
    # The replay ratio only where some team trains from replay.
    spi = f"spi {st['samples_per_insert']:.1f}  " if st.get("replay_trains") is not False else ""
    line = (
        f"[{st['elapsed_s']:7.1f}s] {st['state']:<8} steps {st['transitions']:>9} "
        f"({st['transitions_per_s']:>7.0f}/s)  "
        f"updates {st['updates']:>7} ({st['updates_per_s']:>5.1f}/s)"
        f"  v{st['version']}  {spi}"
        f"{returns_text(st)}  workers {alive}"
    )
    if launcher is not None:
        line += f"/{launcher.target}"
        if launcher.restarts:
            line += f"  restarts {launcher.restarts}"
        if launcher.given_up:
            line += f"  given up {len(launcher.given_up)}"
    line += f"  gaps {gaps}"
    if st["rejected"]:
        line += f"  rejected {sum(st['rejected'].values())}"
    queues = st.get("rollouts") or {}
    if queues:  # on-policy teams: transitions dropped as too old (or beyond the room granted)
        counts = [q.get("dropped") for q in queues.values() if isinstance(q, dict)]
        dropped = sum(n for c in counts if isinstance(c, dict) for n in c.values()
                      if isinstance(n, int))  # fmt: skip
        line += f"  dropped {dropped}"
    if ev:
        with contextlib.suppress(KeyError, TypeError, ValueError, AttributeError):
            line += f"  | eval {summary(ev)}"
    refusing = st.get("refusing")
    if isinstance(refusing, str) and refusing:  # every batch refused lately: why, on the line
        line += f"  | refusing every batch: {refusing[:160]}"
    return line


def request_id(data: bytes) -> str:
    """The id a ctl/scale request carries (`marl scale` sends one), echoed in the answer so the
    asker knows the answer is to its request; "" when there is none."""
    try:
        ident = control.decode_json(data, control.MAX_CTL_BYTES).get("request")
    except codec.WireError:
        return ""
    return ident if isinstance(ident, str) and codec.valid_name(ident) else ""


def run(
    config_args: list[str],
    workers: int,
    envs: int | None,
    run_name: str,
    run_dir: Path,
    listen: str | None,
    evaluator: bool,
    resume: bool,
    every_s: float = 5.0,
    restarts: int = RESTARTS,
) -> int:
    stop = StopFlag().install()
    endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
    secret, secret_path = run_secret(run_dir)
    env = {signing.SECRET_ENV: secret.decode()}
    signer = signing.Signer(secret)
    launcher = Launcher(
        config_args, run_name, run_dir, endpoint, envs, evaluator, resume, env, restarts
    )
    print(
        f"run {run_name!r} in {run_dir}; router {endpoint}; logs in {launcher.log_dir}", flush=True
    )
    with_secret = f"{signing.SECRET_FILE_ENV}={secret_path} " if secret_path else ""
    print(f"  watch: marl monitor --connect {endpoint} --run {run_name}", flush=True)
    print(f"  scale: {with_secret}marl scale N --connect {endpoint} --run {run_name}", flush=True)
    codes: dict[str, int] = {}
    session = None
    try:
        launcher.start_router()
        session = bus.open_client(bus.Link((endpoint,)))
        keys = bus.Keys(run_name)
        latest: dict[str, Any] = {}

        # Scale requests, in order, for the main thread (which starts and stops workers): (id,
        # workers) or (id, WireError) for a refused one; bounded, so a flood cannot grow it.
        scale_requests: queue.Queue[tuple[str, int | codec.WireError]] = queue.Queue(64)
        # Each request is answered on ctl/scale_ack, signed: `marl scale` waits for it. DROP
        # like all control, so no stalled asker can block this loop.
        ack_key = keys.ctl("scale_ack")
        ack_pub = bus.control_publisher(session, ack_key)

        def queue_request(ident: str, request: int | codec.WireError) -> None:
            with contextlib.suppress(queue.Full):
                scale_requests.put_nowait((ident, request))

        # An operator's request, signed with the run secret like everything else in the run,
        # each taken once: one sent again (replayed) or from a sender that started well before
        # this launcher (stale: captured in an earlier `marl up` of the run, whose run.secret
        # stays) is refused, and answered so.
        scale_in = Receiver(
            Topic("scale request", control.MAX_CTL_BYTES, control.decode_scale_request,
                  fresh=lambda m: (m.sender, m.counter)),
            signer,
            lambda key, m: queue_request(m.request, m.workers),
            signing.Freshness(since_ns=time.time_ns() - int(SCALE_STALE_S * 1e9)),
            on_refused=lambda key, data, e, admitted: queue_request(request_id(data), e),
        )  # fmt: skip

        def answer(ident: str, body: dict[str, Any]) -> None:
            data = control.encode_json({"request": ident, **body})
            bus.put(ack_pub, data, signer.tag(ack_key, data))

        def take_eval(key: str, record: dict[str, Any]) -> None:
            latest["eval"] = record  # from any client: one that cannot be shown is refused

        eval_in = Receiver(
            Topic("eval record", 1 << 20, control.decode_json, signed=False), signer, take_eval
        )
        status_in = Receiver(
            Topic("status reply", 1 << 22, control.decode_status),
            signer,
            lambda key, st: latest.__setitem__("status", st),
        )
        entities = [
            receive.subscribe(session, keys.ctl("scale"), scale_in),
            receive.subscribe(session, keys.metrics("eval"), eval_in),
        ]
        launcher.start_learner()
        launcher.scale(workers)
        next_print = time.monotonic() + every_s
        learner = launcher.others["learner"]
        while not stop.wait(0.2):
            if not learner.alive():
                break
            while not scale_requests.empty():
                ident, request = scale_requests.get_nowait()
                if isinstance(request, codec.WireError):
                    answer(ident, {"refused": request.reason, "detail": request.detail})
                    continue
                was = sum(w.alive() for w in launcher.workers)
                print(f"scaling to {request} workers", flush=True)
                launcher.scale(request)
                answer(ident, {"workers": len(launcher.workers), "was": was})
            launcher.supervise(lambda line: print(line, flush=True))
            if time.monotonic() >= next_print:
                next_print += every_s
                latest.pop("status", None)
                for key, data, tag in bus.query_signed(session, keys.status, timeout_s=1.0):
                    if status_in(key, data, tag):
                        line = progress_line(latest["status"], latest.get("eval"), launcher)
                        print(line, flush=True)
                        break
        del entities
    finally:
        if session is not None:
            session.close()
        codes = launcher.shutdown()
    learner_code = codes.get("learner", 1)
    for name, code in codes.items():
        if code not in (0, 130, -signal.SIGTERM, -signal.SIGINT):
            print(
                f"{name} exited with {code}; see {launcher.log_dir / (name + '.log')}", flush=True
            )
    if stop.signal is not None:
        print("stopped by signal; final checkpoint in", run_dir / "checkpoint.pt", flush=True)
        return 130
    if learner_code == 0:
        print("done; final checkpoint in", run_dir / "checkpoint.pt", flush=True)
    else:
        print(
            f"learner failed (exit {learner_code}):\n{launcher.others['learner'].tail()}",
            flush=True,
        )
    return learner_code
