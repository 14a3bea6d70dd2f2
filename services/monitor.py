"""`marl monitor`: a live terminal view of one run, or one JSON snapshot for scripts."""

from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from collections import defaultdict
from typing import Any

from common import bus, wire
from common.evaluation import summary
from services.launcher import returns_text
from services.runtime import StopFlag


class Watch:
    """Counts messages and bytes per topic kind and keeps the latest metrics of each component."""

    def __init__(self, session: Any, keys: bus.Keys):
        self.session = session
        self.keys = keys
        self.lock = threading.Lock()
        self.counts: dict[str, list[int]] = defaultdict(lambda: [0, 0])
        self.metrics: dict[str, dict[str, Any]] = {}
        self.weights_version: int | None = None
        self.window_start = time.monotonic()
        self.entities = [bus.subscribe(session, keys.everything, self.on_sample)]

    def on_sample(self, key: str, data: bytes) -> None:
        topic = self.keys.topic_of(key)
        with self.lock:
            c = self.counts[topic]
            c[0] += 1
            c[1] += len(data)
        if topic == "metrics":
            with contextlib.suppress(wire.WireError):
                self.metrics[key.split("/metrics/", 1)[1]] = wire.decode_json(data)
        elif topic == "weights":
            self.weights_version = wire.peek_version(data)

    def snapshot(self) -> dict[str, Any]:
        now = time.monotonic()
        with self.lock:
            dt = max(now - self.window_start, 1e-9)
            topics = {
                t: {"msgs_per_s": round(c[0] / dt, 1), "bytes_per_s": round(c[1] / dt)}
                for t, c in sorted(self.counts.items())
            }
            self.counts.clear()
            self.window_start = now
        status = None
        for _, data in bus.query(self.session, self.keys.status, timeout_s=2.0):
            try:
                status = wire.decode_json(data)
            except wire.WireError:
                status = None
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
        }


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024:
            return f"{n:.0f} {unit}"
        n /= 1024
    return f"{n:.1f} TB"


def render(snap: dict[str, Any]) -> str:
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
        lines.append(f"eval v{ev['version']}: {summary(ev)}")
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
