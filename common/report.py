"""Text of an evaluation result (the dict `evaluation.evaluate` returns): the one-line
summary for logs, the table `marl eval` prints and the benchmarks' RESULT line. Free of torch
and the envs, so `marl up`'s supervisor and `marl monitor` start without importing them."""

from __future__ import annotations

from typing import Any


def summary(result: dict[str, Any]) -> str:
    """One line for logs: the summed return, per-team returns where there are several teams,
    and the task measures."""
    parts = [f"return {result['return']:.2f}"]
    if len(result.get("teams", {})) > 1:
        parts += [f"{name} {r:.2f}" for name, r in result["teams"].items()]
    skip = {"return", "return_std", "episodes", "agents", "teams", "time", "wall_s"}
    parts += [f"{k} {v:.3f}" for k, v in result.items() if k not in skip and isinstance(v, float)]
    return "  ".join(parts)


def table(result: dict[str, Any]) -> str:
    """A short human-readable table of an evaluation: mean and std of the return per agent,
    per team and summed over every agent, then the task measures (means over the episodes)."""
    agents, teams = result.get("agents", {}), result.get("teams", {})
    agents_std, teams_std = result.get("agents_std", {}), result.get("teams_std", {})
    rows = [("agent " + n, r, agents_std.get(n)) for n, r in agents.items()]
    rows += [("team " + n, r, teams_std.get(n)) for n, r in teams.items()]
    rows.append(("sum of all agents", result["return"], result.get("return_std")))
    width = max(len(name) for name, _, _ in rows)
    lines = [f"{'return':<{width}}  {'mean':>9}  {'std':>8}"]
    for name, mean, std in rows:
        spread = "" if std is None else f"{std:8.2f}"
        lines.append(f"{name:<{width}}  {mean:9.2f}  {spread:>8}")
    skip = {"return", "return_std", "episodes", "time", "wall_s", "version", "updates", "seed"}
    measures = [(k, v) for k, v in result.items() if k not in skip and isinstance(v, float)]
    if measures:
        lines.append("task: " + "  ".join(f"{k} {v:.3f}" for k, v in measures))
    return "\n".join(lines)


def result_line(result: dict[str, Any], steps: int, wall_s: float) -> str:
    """The learning benchmark's RESULT line for an evaluation: the summed return, the task's
    measures, env steps trained, wall seconds and each team's return."""
    skip = {"episodes", "return", "return_std", "agents", "teams", "agents_std", "teams_std"}
    measures = "".join(
        f" {k}={v:.4f}" for k, v in result.items() if k not in skip and isinstance(v, float)
    )
    teams = "".join(f" team_{k}={v:.3f}" for k, v in result["teams"].items())
    return (
        f"RESULT return={result['return']:.3f}{measures} steps={steps} wall_s={wall_s:.0f}{teams}"
    )
