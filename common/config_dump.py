"""A config written back out: the plain dict (status, checkpoints, config.json) and the TOML
file that `config.load` reads back to the same config."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import Any

from marl_zenoh.config import RunConfig, TeamConfig


def to_dict(cfg: Any) -> dict[str, Any]:
    """A plain, JSON- and TOML-friendly view of a config (for status and checkpoints)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.name == "kind_keys":
            out.update(v)
        elif dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif f.name == "roster":
            out[f.name] = {name: _team_dict(team) for name, team in v.items()}
        elif isinstance(v, Mapping):
            out[f.name] = dict(v)
        else:
            out[f.name] = v
    return out


def _team_dict(team: TeamConfig) -> dict[str, Any]:
    out: dict[str, Any] = {"agents": list(team.agents), "kind": team.kind}
    for key in ("function", "checkpoint", "source"):
        if getattr(team, key):
            out[key] = getattr(team, key)
    return {**out, **team.algo}


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def to_toml(cfg: RunConfig) -> str:
    """The config as a TOML file that `load` reads back to the same config (e.g. to start the
    services on a run trained in Python)."""
    lines: list[str] = []

    def table(name: str, values: Mapping[str, Any]) -> None:
        scalars = {k: v for k, v in values.items() if not isinstance(v, Mapping)}
        if scalars or not name:
            if name:
                lines.append(f"\n[{name}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
        for k, v in values.items():
            if isinstance(v, Mapping):
                table(f"{name}.{k}" if name else k, v)

    table("", to_dict(cfg))
    return "\n".join(lines).lstrip() + "\n"
