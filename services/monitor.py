"""`marl monitor`: a live terminal dashboard of one run (rich), refreshed in place; the same
tables once per window when stdout is not a terminal; or JSON snapshots for scripts."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from typing import IO, Any

from rich import box
from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.table import Table
from rich.text import Text

from marl_zenoh import bus, codec, control, receive, signing, wire
from marl_zenoh.config import ConfigError
from marl_zenoh.receive import OncePerReason, Receiver, Topic
from marl_zenoh.report import summary
from marl_zenoh.services.runtime import StopFlag, load_secret

MAX_METRICS_SOURCES = 1024  # metrics keys remembered; more are counted, not kept


def _transitions_totals(status: dict[str, Any] | None) -> tuple[int, int]:
    if not status:
        return 0, 0
    ws = status["workers"].values()
    return sum(int(w.get("messages", 0)) for w in ws), sum(int(w.get("bytes", 0)) for w in ws)


class Watch:
    """Counts messages and bytes per topic kind and keeps the latest metrics of each component.

    It does not subscribe to transitions: workers publish them with BLOCK, so a stopped monitor
    subscribed to them would stall every worker. Their rate comes from the learner's status
    (each worker's messages and bytes) instead."""

    def __init__(self, session: Any, keys: bus.Keys):
        self.session = session
        self.keys = keys
        self.lock = threading.Lock()
        self.counts: dict[str, list[int]] = defaultdict(lambda: [0, 0])
        self.metrics: dict[str, dict[str, Any]] = {}
        self.weights_version: int | None = None
        self.refused = OncePerReason("monitor input")
        self.window_start = time.monotonic()
        # With the run secret, weights and status are checked as a worker checks them; without
        # it, shown as they come (a viewer need not hold the secret).
        signer = signing.Signer(load_secret())
        self.metrics_in = Receiver(
            Topic("metrics record", 1 << 20, control.decode_json, signed=False),
            signer, self.take_metrics, refused=self.refused,
        )  # fmt: skip
        self.weights_in = Receiver(
            Topic("weights message", codec.MAX_MESSAGE_BYTES, wire.weights_version, ("weights",)),
            signer, self.take_weights, refused=self.refused,
        )  # fmt: skip
        self.control_in = Receiver(
            Topic("control message", control.MAX_CREDIT_BYTES, bytes, signed=False),
            signer, lambda key, data: None, refused=self.refused,
        )  # fmt: skip
        self.status_in = Receiver(
            Topic("status reply", 1 << 22, control.decode_status), signer, self.take_status,
            refused=self.refused,
        )  # fmt: skip
        self._status: dict[str, Any] | None = None
        self.entities = [
            self.counted(keys.all_metrics, self.metrics_in),
            self.counted(keys.weights, self.weights_in),
            self.counted(keys.ctl("**"), self.control_in),
        ]
        self.last_totals = _transitions_totals(self.status())

    def counted(self, key: str, receiver: Receiver[Any]) -> Any:
        """A subscription that counts every message and byte of its topic kind, refused ones
        too, then takes it through `receiver`."""

        def count(k: str, n: int) -> None:
            with self.lock:
                c = self.counts[self.keys.topic_of(k)]
                c[0] += 1
                c[1] += n

        def take(k: str, data: bytes, tag: bytes | None) -> None:
            count(k, len(data))
            receiver(k, data, tag)

        def oversize(k: str, n: int) -> None:
            count(k, n)
            receiver.oversize(k, n)

        return bus.subscribe_bounded(self.session, key, take, receiver.max_bytes, oversize)

    def take_metrics(self, key: str, obj: dict[str, Any]) -> None:
        source = key.split("/metrics/", 1)[-1]
        with self.lock:
            if source not in self.metrics and len(self.metrics) >= MAX_METRICS_SOURCES:
                raise codec.WireError("too_many_sources", key[:120])
            self.metrics[source] = obj

    def take_weights(self, key: str, version: int) -> None:
        self.weights_version = version

    def take_status(self, key: str, status: dict[str, Any]) -> None:
        self._status = self._status or status

    def status(self) -> dict[str, Any] | None:
        """The learner's status: the first reply that is a well-formed status (a rogue reply
        on the queryable is refused and counted, not shown; every bad one is counted, whatever
        came first)."""
        self._status = None
        receive.query(self.session, self.keys.status, self.status_in, timeout_s=2.0)
        return self._status

    def worker_reports(self) -> None:
        """Each worker's latest metrics record, asked for: they come every
        worker.metrics_every_s (10 s), more rarely than most windows."""
        receive.query(self.session, self.keys.metrics("worker/*"), self.metrics_in, 1.0)

    def snapshot(self) -> dict[str, Any]:
        self.worker_reports()
        now = time.monotonic()
        with self.lock:
            dt = max(now - self.window_start, 1e-9)
            counts = dict(self.counts)
            self.counts.clear()
            self.window_start = now
        status = self.status()
        totals = _transitions_totals(status)
        if status:
            msgs, nbytes = (max(0, a - b) for a, b in zip(totals, self.last_totals, strict=True))
            counts["transitions"] = [msgs, nbytes]
            self.last_totals = totals
        topics = {
            t: {"msgs_per_s": round(c[0] / dt, 1), "bytes_per_s": round(c[1] / dt)}
            for t, c in sorted(counts.items())
        }
        alive: dict[str, list[str]] = defaultdict(list)
        for key in bus.alive_now(self.session, self.keys.all_alive):
            parts = key.split("/")
            alive[parts[-2]].append(parts[-1])
        return {
            "run": self.keys.run,
            "time": time.time(),
            "topics": topics,
            "alive": {k: sorted(v) for k, v in alive.items()},
            "weights_version": self.weights_version,
            "status": status,
            "metrics": dict(self.metrics),
            "refused": self.refused.snapshot(),
        }


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024:
            return f"{n:.0f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


PLAIN_WIDTH = 120  # columns of the tables when stdout is not a terminal (COLUMNS overrides)
UNREADABLE = (KeyError, TypeError, ValueError, AttributeError, IndexError)


def _num(value: Any, fmt: str = "", dash: str = "-") -> str:
    """A number from a snapshot as text; anything else (None, a string a client sent) as `dash`."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return dash
    return format(value, fmt)


def _cell(value: Any, style: str = "") -> Text:
    """A table cell as plain text: names from the bus are never read as rich markup."""
    return Text(str(value), style=style)


def _table(title: str, *columns: str, text: int = 1) -> Table:
    """A table whose first `text` columns are names (left) and the rest numbers (right)."""
    table = Table(title=title, title_justify="left", title_style="bold", box=box.SIMPLE_HEAD,
                  pad_edge=False, show_edge=False)  # fmt: skip
    for i, name in enumerate(columns):
        table.add_column(name, justify="left" if i < text else "right", no_wrap=i == 0)
    return table


def _learner(st: dict[str, Any]) -> list[RenderableType]:
    lines = Text()
    state_style = {"training": "green", "filling": "yellow", "done": "cyan"}.get(st["state"], "")
    lines.append("learner ", style="bold")
    lines.append(str(st["state"]), style=state_style)
    device = st.get("device")
    lines.append(f"  elapsed {_num(st['elapsed_s'], '.0f')} s  env {st['env']}"
                 f"  weights v{st['version']}"
                 f"{f'  on {device}' if isinstance(device, str) else ''}\n")  # fmt: skip
    replay = (  # only where some team trains from replay
        f"  replay {st['replay_size']}  spi {_num(st['samples_per_insert'], '.2f')}"
        f" (target {_num(st['target_samples_per_insert'], 'g')})"
        if st.get("replay_trains") is not False
        else ""
    )
    lines.append(
        f"updates {st['updates']} ({_num(st['updates_per_s'], '.1f')}/s)"
        f"  steps {st['transitions']} ({_num(st['transitions_per_s'], '.0f')}/s)"
        f"{replay}  episodes {st['episodes']}\n"
    )
    rollouts = st.get("rollouts")
    for team, q in rollouts.items() if isinstance(rollouts, dict) else ():
        if not isinstance(q, dict):
            continue
        dropped = q.get("dropped")
        counts = dropped if isinstance(dropped, dict) else {}
        gone = ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "none dropped"
        lines.append(f"rollout {team}: queued {q.get('queued', '-')}  trained on "
                     f"{q.get('used', '-')}  {gone}\n")  # fmt: skip
    rejected = st["rejected"]
    lines.append("rejected ")
    if rejected:
        text = ", ".join(f"{k} {v}" for k, v in sorted(rejected.items()))
        lines.append(text, style="yellow")
    else:
        lines.append("none")
    return [lines]


def _teams(st: dict[str, Any], ev: dict[str, Any] | None) -> Table:
    table = _table("teams", "team", "kind", "agents", "return(100)", "last eval", text=3)
    recent = st.get("return_recent") or {}
    ev_teams = ev.get("teams") if isinstance(ev, dict) else None
    ev_teams = ev_teams if isinstance(ev_teams, dict) else {}
    teams = st.get("teams") or {name: {} for name in recent}
    for name, t in teams.items():
        kind = t.get("kind", "-") if isinstance(t, dict) else "-"
        agents = t.get("agents", []) if isinstance(t, dict) else []
        table.add_row(
            _cell(name, "bold"),
            _cell(kind),
            _cell(", ".join(map(str, agents)) if isinstance(agents, list) else "-"),
            _cell(_num(recent.get(name), ".2f")),
            _cell(_num(ev_teams.get(name), ".2f")),
        )
    if len(teams) > 1:  # every agent summed: meaningful in cooperative tasks only
        ev_total = ev.get("return") if isinstance(ev, dict) else None
        table.add_row(_cell("sum", "dim"), _cell(""), _cell(""),
                      _cell(_num(st.get("return_recent_total"), ".2f")),
                      _cell(_num(ev_total, ".2f")))  # fmt: skip
    return table


def _workers(snap: dict[str, Any], st: dict[str, Any]) -> Table:
    """One row per worker the learner books, has a token, or publishes metrics."""
    books = st.get("workers") or {}
    metrics = snap.get("metrics") or {}
    reports = {k.split("/", 1)[1]: v for k, v in metrics.items() if k.startswith("worker/")}
    tokens = set((snap.get("alive") or {}).get("worker", []))
    table = _table("workers", "worker", "state", "steps/s", "transitions", "version",
                   "policy lag", "gaps", "outage gaps", text=2)  # fmt: skip
    for name in sorted({*books, *reports, *tokens}):
        w = books.get(name)
        report = reports.get(name)
        report = report if isinstance(report, dict) else {}
        if isinstance(w, dict):
            state = "silent" if w.get("silent") else "alive" if w.get("alive") else "gone"
        else:
            state = "token" if name in tokens else "-"  # not (yet) in the learner's books
            w = {}
        style = {"alive": "green", "gone": "red", "silent": "yellow"}.get(state, "dim")
        gaps = w.get("gaps")
        table.add_row(
            _cell(name, "bold"),
            _cell(state, style),
            _cell(_num(report.get("steps_per_s"), ".0f")),
            _cell(_num(w.get("transitions"), "d")),
            _cell(_num(w.get("version"), "d")),
            _cell(_num(w.get("lag"), ".1f")),
            _cell(_num(gaps, "d"), "red" if _num(gaps) not in ("-", "0") else ""),
            _cell(_num(w.get("outage_gaps"), "d")),
        )
    if not table.rows:
        table.add_row(_cell("none", "dim"), *[_cell("") for _ in range(7)])
    return table


def _eval(ev: Any) -> Text:
    text = Text("last eval ", style="bold")
    if not ev:
        return text.append("none yet", style="dim")
    try:
        when = time.strftime("%H:%M:%S", time.localtime(ev["time"])) if "time" in ev else "?"
        line = f"v{ev['version']} at {when} (updates {ev.get('updates', '?')}): {summary(ev)}"
    except (*UNREADABLE, OverflowError, OSError):  # time.localtime of an absurd time
        return text.append("an unreadable record", style="yellow")
    return text.append(line)


def _topics(snap: dict[str, Any]) -> Table:
    table = _table("topics", "topic", "msg/s", "bytes/s")
    for topic, t in snap["topics"].items():
        table.add_row(_cell(topic), _cell(_num(t.get("msgs_per_s"), ".1f")),
                      _cell(_fmt_bytes(t["bytes_per_s"]) + "/s"))  # fmt: skip
    return table


def dashboard(snap: dict[str, Any]) -> RenderableType:
    """The monitor's view of one snapshot (Watch.snapshot()): learner, teams, workers, the last
    evaluation, topic rates and who is alive. Odd metrics from a client never raise."""
    try:
        return _dashboard(snap)
    except UNREADABLE as e:
        return Text(f"run {snap.get('run')}: unreadable snapshot ({type(e).__name__}: {e})")


def _dashboard(snap: dict[str, Any]) -> RenderableType:
    st = snap["status"] or {}
    when = time.strftime("%H:%M:%S", time.localtime(snap.get("time", time.time())))
    parts: list[RenderableType] = [Text(f"marl monitor  run {snap['run']}  {when}", style="bold")]
    ev = snap["metrics"].get("eval")
    if st:
        parts += _learner(st)
        parts.append(_teams(st, ev if isinstance(ev, dict) else None))
    else:
        parts.append(Text("learner: not answering (not started, or unreachable)", style="red"))
    parts.append(_workers(snap, st))
    parts.append(_eval(ev))
    parts.append(_topics(snap))
    alive = Text("alive: ", style="bold")
    alive.append("  ".join(f"{r}: {', '.join(ids)}" for r, ids in snap["alive"].items()) or "none")
    parts.append(alive)
    refused = snap.get("refused")
    if refused:
        text = ", ".join(f"{reason} {n}" for reason, n in sorted(refused.items()))
        parts.append(Text(f"monitor refused: {text}", style="yellow"))
    return Group(*parts)


def _console(file: IO[str], terminal: bool) -> Console:
    """A console for the dashboard: a terminal's own width and colours, or plain text (no
    escape codes) PLAIN_WIDTH wide for a file or a pipe."""
    if terminal:
        return Console(file=file, highlight=False)
    width = PLAIN_WIDTH
    with contextlib.suppress(ValueError):
        width = int(os.environ.get("COLUMNS", "")) or width
    return _plain(file, width)


def _plain(file: IO[str], width: int) -> Console:
    return Console(file=file, width=width, color_system=None, force_terminal=False,
                   highlight=False, emoji=False)  # fmt: skip


def render(snap: dict[str, Any], width: int = PLAIN_WIDTH) -> str:
    """The dashboard of one snapshot as plain text."""
    out = io.StringIO()
    _plain(out, width).print(dashboard(snap))
    return out.getvalue()


@contextlib.contextmanager
def _logs_above() -> Iterator[None]:
    """Inside a Live (which has put a proxy printing above the dashboard in sys.stderr): log
    lines bound for the terminal go through it instead of tearing the dashboard; restored
    afterwards."""
    moved = []
    if sys.__stderr__ is not None and sys.__stderr__.isatty():
        for handler in logging.getLogger().handlers:
            if isinstance(handler, logging.StreamHandler) and handler.stream is sys.__stderr__:
                moved.append((handler, handler.stream))
                handler.setStream(sys.stderr)
    try:
        yield
    finally:
        for handler, stream in moved:
            handler.setStream(stream)


def run(
    link: bus.Link,
    run_name: str,
    once: bool,
    as_json: bool,
    window_s: float,
) -> int:
    if not (math.isfinite(window_s) and window_s > 0):
        raise ConfigError(f"--window must be a positive number of seconds, got {window_s}")
    stop = StopFlag().install()
    session = bus.open_client(link)
    try:
        watch = Watch(session, bus.Keys(run_name))
        terminal = sys.stdout.isatty()
        if once:
            stop.wait(window_s)
            snap = watch.snapshot()
            if as_json:
                print(json.dumps(snap, indent=2), flush=True)
            else:
                _console(sys.stdout, terminal).print(dashboard(snap))
                sys.stdout.flush()
            return 0 if snap["status"] else 1
        if as_json:
            while not stop.wait(window_s):
                snap = watch.snapshot()
                sys.stdout.write(json.dumps(snap) + "\n")
                sys.stdout.flush()
        elif terminal:
            _live(watch, stop, window_s)
        else:  # a file or a pipe: the whole dashboard once per window, plain text
            console = _console(sys.stdout, False)
            while not stop.wait(window_s):
                console.print(dashboard(watch.snapshot()))
                console.print()
                sys.stdout.flush()
    finally:
        session.close()
    return 0


def _live(watch: Watch, stop: StopFlag, window_s: float) -> None:
    """The dashboard refreshed in place every window until Ctrl-C."""
    waiting = Text(f"run {watch.keys.run}: measuring the first {window_s:g} s window ...")
    console = _console(sys.stdout, True)
    with Live(waiting, console=console, auto_refresh=False, redirect_stdout=False) as live:
        live.refresh()
        with _logs_above():
            while not stop.wait(window_s):
                live.update(dashboard(watch.snapshot()), refresh=True)
