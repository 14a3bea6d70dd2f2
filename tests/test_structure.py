"""The code's shape, checked: no import cycle among the package's modules (imports inside
functions included), no module past MAX_LINES without its reason at the top, and no torch in
the processes that only supervise."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT

MAX_LINES = 500
# Where each part of the package lives on disk (pyproject.toml's package-dir).
PARTS = {"marl_zenoh": ROOT / "common", "marl_zenoh.services": ROOT / "services"}


def modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for package, folder in PARTS.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            name = ".".join([package, *parts])
            if package == "marl_zenoh" and parts[:1] == ["services"]:
                continue
            out[name] = path
    return out


def imports(path: Path, name: str, known: set[str]) -> set[str]:
    """The package's modules `path` imports anywhere in it (functions included)."""
    found: set[str] = set()
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1]
                                + ([base] if base else []))  # fmt: skip
            # a submodule where one is named, else an attribute of `base` itself
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base
                       for a in node.names]  # fmt: skip
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def test_no_import_cycle_even_inside_functions() -> None:
    mods = modules()
    graph = {name: imports(path, name, set(mods)) for name, path in mods.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for name in sorted(graph):
        if name not in state:
            cycle = visit(name)
            assert cycle is None, " -> ".join(cycle)


def test_long_modules_say_why_at_the_top() -> None:
    long = {}
    for name, path in modules().items():
        lines = path.read_text().splitlines()
        if len(lines) > MAX_LINES:
            doc = ast.get_docstring(ast.parse(path.read_text())) or ""
            if "Long because" not in doc:
                long[name] = len(lines)
    assert not long, f"over {MAX_LINES} lines without 'Long because ...' in the docstring: {long}"


def test_the_supervisor_and_the_monitor_start_without_torch() -> None:
    """`marl up`'s own process, `marl monitor` and `marl scale` only supervise and read the bus:
    importing torch would add seconds to every start."""
    code = ("import sys, marl_zenoh.services.launcher, marl_zenoh.services.monitor, "
            "marl_zenoh.services.cli; print('torch' in sys.modules)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False", "torch is imported by the supervisor"
