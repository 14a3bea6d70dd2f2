"""`marl monitor`: a live terminal view of one run, or one JSON snapshot for scripts."""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import defaultdict
from typing import Any

from marl_zenoh import bus, wire
from marl_zenoh.evaluation import summary
from marl_zenoh.services.launcher import returns_text
from marl_zenoh.services.runtime import OncePerReason, StopFlag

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
        self.entities = [
            bus.subscribe(session, keys.all_metrics, self.on_sample),
            bus.subscribe(session, keys.weights, self.on_sample),
            bus.subscribe(session, keys.ctl("**"), self.on_sample),
        ]
        self.last_totals = _transitions_totals(self.status())

    def on_sample(self, key: str, data: bytes) -> None:
        topic = self.keys.topic_of(key)
        with self.lock:
            c = self.counts[topic]
            c[0] += 1
            c[1] += len(data)
        if topic == "metrics":
            source = key.split("/metrics/", 1)[-1]
            try:
                obj = wire.decode_json(data)
            except wire.WireError as e:
                self.refused(e.reason, f"{e.detail} on {key[:120]}")
                return
            with self.lock:
                if source in self.metrics or len(self.metrics) < MAX_METRICS_SOURCES:
                    self.metrics[source] = obj
                else:
                    self.refused("too_many_sources", key[:120])
        elif topic == "weights":
            self.weights_version = wire.peek_version(data)

    def status(self) -> dict[str, Any] | None:
        """The learner's status: the first reply that is a well-formed status (a rogue reply
        on the queryable is refused and counted, not shown)."""
        good = None
        for _, data in bus.query(self.session, self.keys.status, timeout_s=2.0):
            try:
                status = wire.decode_status(data)
            except wire.WireError as e:  # every bad reply is counted, whatever came first
                self.refused(e.reason, f"status reply: {e.detail}")
                continue
            good = good or status
        return good

    def snapshot(self) -> dict[str, Any]:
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


def render(snap: dict[str, Any]) -> str:
    try:
        return _render(snap)
    except (KeyError, TypeError, ValueError, AttributeError) as e:  # odd metrics from a client
        return f"run {snap['run']}: unreadable snapshot ({type(e).__name__}: {e})"


def _render(snap: dict[str, Any]) -> str:
    st = snap["status"] or {}
    lines = [f"run {snap['run']}   {time.strftime('%H:%M:%S')}"]
    if not st:
        lines.append("learner: not answering (not started, or unreachable)")
    else:
        lines += [
            f"learner {st['state']}  elapsed {st['elapsed_s']:.0f}s  env {st['env']}",
            f"  weights v{st['version']}  updates {st['updates']} ({st['updates_per_s']}/s)  "
            f"transitions {st['transitions']} ({st['transitions_per_s']}/s)",
            f"  replay {st['replay_size']}  samples/insert {st['samples_per_insert']} "
            f"(target {st['target_samples_per_insert']})  episodes {st['episodes']}  "
            f"{returns_text(st)}",
            "  teams: "
            + "  ".join(
                f"{name} ({t['kind']}: {', '.join(t['agents'])})"
                for name, t in st.get("teams", {}).items()
            ),
            f"  rejected {st['rejected'] or 'none'}",
            "workers:",
        ]
        for name, w in sorted(st["workers"].items()):
            lines.append(
                f"  {name:<12} {'alive' if w['alive'] else 'gone '}"
                f"  transitions {w['transitions']:>9}"
                f"  seq {w['last_seq']:>6}  gaps {w['gaps']}  lag {w['lag']:.1f} versions"
            )
    ev = snap["metrics"].get("eval")
    if ev:
        try:
            lines.append(f"eval v{ev['version']}: {summary(ev)}")
        except (KeyError, TypeError, ValueError, AttributeError):
            lines.append("eval: an unreadable record")
    lines.append("topics:")
    for topic, t in snap["topics"].items():
        lines.append(
            f"  {topic:<12} {t['msgs_per_s']:>9.1f} msg/s  {_fmt_bytes(t['bytes_per_s'])}/s"
        )
    lines.append(
        "alive: " + "  ".join(f"{r}: {', '.join(ids)}" for r, ids in snap["alive"].items())
    )
    return "\n".join(lines)


def run(
    link: bus.Link,
    run_name: str,
    once: bool,
    as_json: bool,
    window_s: float,
) -> int:
    stop = StopFlag().install()
    session = bus.open_client(link)
    try:
        watch = Watch(session, bus.Keys(run_name))
        if once:
            stop.wait(window_s)
            snap = watch.snapshot()
            print(json.dumps(snap, indent=2) if as_json else render(snap), flush=True)
            return 0 if snap["status"] else 1
        while not stop.wait(window_s):
            snap = watch.snapshot()
            text = json.dumps(snap) if as_json else "\x1b[2J\x1b[H" + render(snap)
            sys.stdout.write(text + "\n")
            sys.stdout.flush()
    finally:
        session.close()
    return 0
