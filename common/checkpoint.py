"""Checkpoints: reading them safely, checking they fit a run (the policies they hold are built
by the frozen kind, algorithms/frozen.py, and by learner.policy_from_checkpoint).

A checkpoint holds only tensors, numbers, strings and containers: torch.load with
weights_only=True reads it back, so loading one cannot run code (the code its config names is
imported only with consent, consent.py). Format 2 keeps one state per
roster team and, under "policies", each trainable team's acting parameters per member (what
evaluation, frozen opponents and users load; with a policy ensemble all K sub-policies, keyed
"k.<parameter>", and the learner's state the sub-policies' targets and optimisers and any
inferred policies); format 1 (before rosters) held one MADDPG over every agent and is read as
the team "all".
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marl_zenoh import config as config_mod
from marl_zenoh import consent
from marl_zenoh.config import ConfigError, RunConfig
from marl_zenoh.roster import DEFAULT_TEAM, Team, resolve
from marl_zenoh.specs import AgentSpec, EnvSpec
from marl_zenoh.vmas_env import is_vmas

FORMAT = 2


def tensor_digest(state: Any) -> str:
    """SHA-256 over every tensor in a checkpoint's state (its place, dtype, shape and bytes):
    written beside them, so damaged bytes inside an intact file are refused on load instead of
    acting as NaN or garbage weights."""
    h = hashlib.sha256()

    def walk(obj: Any, where: str) -> None:
        if isinstance(obj, torch.Tensor):
            t = obj.detach().cpu().contiguous().reshape(-1)
            h.update(f"{where}|{t.dtype}|{tuple(obj.shape)}|".encode())
            h.update(t.view(torch.uint8).numpy().tobytes())
        elif isinstance(obj, dict):
            for k in sorted(obj, key=str):
                walk(obj[k], f"{where}/{k}")
        elif isinstance(obj, list | tuple):
            for i, v in enumerate(obj):
                walk(v, f"{where}/{i}")

    walk({k: v for k, v in state.items() if k != "digest"}, "")
    return h.hexdigest()


def _check_tensors(path: Path, state: dict[str, Any]) -> None:
    """A one-line ConfigError for a checkpoint whose tensors do not match their digest, or
    (checkpoints written before the digest) whose acting parameters are not finite."""
    if "digest" in state:
        if state["digest"] != tensor_digest(state):
            raise ConfigError(f"{path}: a damaged checkpoint (its tensors fail their checksum)")
        return
    for team, members in dict(state.get("policies", {})).items():
        for member in members:
            for name, value in member.items():
                if (
                    isinstance(value, torch.Tensor)
                    and value.is_floating_point()
                    and not bool(torch.isfinite(value).all())
                ):
                    raise ConfigError(
                        f"{path}: a damaged checkpoint (team {team}'s {name} is not finite)"
                    )


def spec_from_dict(d: dict[str, Any]) -> EnvSpec:
    agents = []
    for a in d["agents"]:
        agents.append(
            AgentSpec(
                a["name"], int(a["obs_dim"]), int(a["act_dim"]), bool(a["discrete"]),
                tuple(a.get("nvec", ())), tuple(a.get("low", ())), tuple(a.get("high", ())),
                a.get("obs_space"),
            )
        )  # fmt: skip
    return EnvSpec(d["env"], int(d["max_cycles"]), tuple(agents))


def _upgrade(state: dict[str, Any]) -> dict[str, Any]:
    """A format-1 checkpoint (one MADDPG over every agent) as format 2's team "all"."""
    algo = state["config"].setdefault("algo", {})
    algo.setdefault("box_head", "softmax")  # before algo.box_head, all used the softmax head
    for key in ("share_params", "layer_norm", "obs_norm"):  # all off before the keys existed
        algo.setdefault(key, False)
    if state["format"] == 1:
        maddpg = state.pop("algo")
        per_member: list[dict[str, torch.Tensor]] = [{} for _ in state["spec"]["agents"]]
        for key, value in maddpg["actors"].items():
            index, name = key.split(".", 1)
            per_member[int(index)][name] = value
        state["teams"] = {DEFAULT_TEAM: maddpg}
        state["policies"] = {DEFAULT_TEAM: per_member}
        state["counters"].setdefault("updates", int(maddpg["updates"]))
        state["format"] = FORMAT
    return state


def load(path: str | Path) -> dict[str, Any]:
    """A checkpoint's contents; a one-line ConfigError for a missing, truncated or foreign file."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ConfigError(f"checkpoint {path} not found") from None
    except Exception as e:  # a truncated or foreign file; torch's own message is pages long
        raise ConfigError(f"{path}: not a readable checkpoint ({type(e).__name__})") from None
    if not isinstance(state, dict) or state.get("format") not in (1, FORMAT):
        raise ConfigError(f"{path}: not a checkpoint of this program (format {FORMAT})")
    try:
        _check_tensors(path, state)
        return _upgrade(state)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"{path}: a damaged checkpoint ({type(e).__name__}: {e})") from None


def saved_run(path: Path, state: dict[str, Any]) -> tuple[RunConfig, EnvSpec, list[Team]]:
    """The config, env spec and teams a checkpoint was trained with. What its config names as
    code is the checkpoint's, imported only with the caller's consent (consent.py)."""
    with consent.reading(str(path)):
        cfg = config_mod.from_dict(state["config"], source=str(path), saved=True)
        # Refused before anything else is read: the env factory and scripted functions the
        # config names would be called, not only imported.
        if ":" in cfg.env.name and not is_vmas(cfg.env.name):
            consent.check(cfg.env.name, f"env.name = {cfg.env.name!r}")
        for team, entry in cfg.roster.items():
            if entry.function:
                consent.check(entry.function, f"roster.{team}.function = {entry.function!r}")
        try:
            spec = spec_from_dict(state["spec"])
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"{path}: a damaged checkpoint (its env spec: {e!r})") from None
        return cfg, spec, resolve(cfg, spec)


def spec_difference(saved: dict[str, Any], spec: EnvSpec) -> str:
    """One line on how a checkpoint's env spec differs from this run's."""
    if saved.get("env") != spec.env:
        return f"a checkpoint of env {saved.get('env')}, and this run is on {spec.env}"
    theirs = {a["name"]: a for a in saved.get("agents", [])}
    ours = {a["name"]: a for a in spec.to_dict()["agents"]}
    if theirs.keys() != ours.keys():
        return (
            f"a checkpoint of {spec.env} with agents {', '.join(theirs)}; this run has "
            f"{', '.join(ours)}"
        )
    differ = [n for n in ours if theirs[n] != ours[n]]
    if differ:
        return (
            f"a checkpoint of {spec.env} whose agents {', '.join(differ)} observe or act otherwise"
        )
    return f"a checkpoint of {spec.env} with another episode length ({saved.get('max_cycles')})"


def check_fits(path: Path, state: dict[str, Any], spec: EnvSpec, teams: list[Team]) -> None:
    """A checkpoint resumes only into the same env spec and roster, and weights only into
    networks of the same architecture: else a one-line ConfigError saying what differs."""
    if state["spec"] != spec.to_dict():
        raise ConfigError(f"{path}: {spec_difference(state['spec'], spec)}")
    _, _, saved = saved_run(path, state)
    by_name = {t.name: t for t in saved}
    if set(by_name) != {t.name for t in teams}:
        raise ConfigError(
            f"{path}: trained with teams {', '.join(by_name)}, this run has "
            f"{', '.join(t.name for t in teams)}"
        )
    for team in teams:
        old, new = by_name[team.name].describe(), team.describe()
        if old == new:
            continue
        if old["kind"] != new["kind"] or old["members"] != new["members"]:
            raise ConfigError(
                f"{path}: team {team.name} was {old['kind']} of agents {old['members']}, this run "
                f"has {new['kind']} of {new['members']}"
            )
        for key, value in dict(old.get("arch", {})).items():  # type: ignore[call-overload]
            now = getattr(team.algo, key)
            if value != now:
                raise ConfigError(
                    f"{path}: team {team.name} trained with algo.{key} = {value!r}, this run "
                    f"has {now!r}: pass --set {_where(team)}.{key}={value}"
                )
    for team in teams:  # the sub-policies a checkpoint holds, whatever else matches
        was = by_name[team.name].algo.ensemble
        if team.trainable and was != team.algo.ensemble:
            raise ConfigError(
                f"{path}: team {team.name} trained with algo.ensemble = {was}, this run has "
                f"{team.algo.ensemble}: pass --set {_where(team)}.ensemble={was}"
            )


def _where(team: Team) -> str:
    return "algo" if not team.config.algo else f"roster.{team.name}"


def policy_arrays(state: dict[str, Any], team: str) -> list[dict[str, np.ndarray]]:
    return [{k: v.numpy() for k, v in member.items()} for member in state["policies"][team]]


def check_shapes(
    path: Path, team: str, saved: list[dict[str, np.ndarray]], want: list[dict[str, Any]]
) -> None:
    """A one-line ConfigError naming the first tensor of a team's saved acting parameters that
    is missing or shaped otherwise than the networks that will hold it."""
    if len(saved) != len(want):
        raise ConfigError(f"{path}: team {team} holds {len(saved)} policies, this run {len(want)}")
    for m, (have, need) in enumerate(zip(saved, want, strict=True)):
        for name, shape in need.items():
            if name not in have:
                raise ConfigError(f"{path}: a damaged checkpoint (team {team} lacks {m}.{name})")
            if tuple(have[name].shape) != tuple(shape):
                raise ConfigError(
                    f"{path}: team {team}'s {m}.{name} has shape {tuple(have[name].shape)}, "
                    f"its network here {tuple(shape)}"
                )
