"""The in-process library API: train, test, save and load a system of agents from Python.

    import mpe2.simple_speaker_listener_v4 as sl
    from marl_zenoh import MARL, DQN, MADDPG

    system = MARL(sl.parallel_env(continuous_actions=False),
                  agents={"speaker_0": DQN(), "listener_0": MADDPG()})
    system.learn(total_timesteps=200_000)
    print(system.test(episodes=100))
    system.save("sl.pt")

Everything here is the services' code run in one process (`learner.LocalRun`): the run is a
`RunConfig` like a config file's, built from the arguments, so what trains here also trains
under `marl up`, and a checkpoint moves freely between the two.
"""

from __future__ import annotations

import collections
import difflib
import functools
import inspect
import re
import sys
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from marl_zenoh import checkpoint, config_dump, consent
from marl_zenoh import config as config_mod
from marl_zenoh.algorithms import registry
from marl_zenoh.config import ConfigError, RunConfig
from marl_zenoh.evaluation import evaluate
from marl_zenoh.learner import LocalRun
from marl_zenoh.rollout import EVALUATE, Episode, JointPolicy, joint_policy
from marl_zenoh.specs import flatten_obs

__all__ = ["MARL", "Agent", *(k.api for k in registry.kinds() if k.api)]


class Agent:
    """One roster team: a kind and the [algo] settings it changes (learning rates,
    exploration, sharing, ...; any key of the config's [algo] except the run-wide batch_size,
    gamma and n_step). `agents` (a name, a pattern such as "adversary_*", or a list) makes the
    key it is given under in `MARL(agents=...)` the team's name; without it, that key is the
    agents' name or pattern."""

    kind: ClassVar[str] = ""

    def __init__(self, agents: str | Iterable[str] | None = None, **settings: Any):
        self.agents = [agents] if isinstance(agents, str) else list(agents or [])
        cls = registry.get(self.kind).config_class() if self.kind else config_mod.AlgoConfig
        hints = typing.get_type_hints(cls)
        for key, value in settings.items():
            where = f"{type(self).__name__}({key}=...)"
            if key in config_mod.RUN_WIDE:
                raise ConfigError(
                    f"{where}: {key} holds for the whole run; pass MARL(algo={{{key!r}: ...}})"
                )
            if key not in hints or key == "name":
                others = config_mod.kind_keys().get(key)
                if others:
                    raise ConfigError(f"{where}: {key} is a setting of {', '.join(others[2])}")
                raise ConfigError(f"{where}: unknown setting{_suggest(key, set(hints) - {'name'})}")
            bounds = config_mod.field_bounds(cls)[key]
            config_mod.check_value(where, value, hints[key], bounds)
        self.settings = settings

    def table(self) -> dict[str, Any]:
        """This team's [roster.<team>] table, less its agents."""
        return {"kind": self.kind, **self.settings}

    def __repr__(self) -> str:
        args = [repr(a) for a in self.agents[:1]] + [f"{k}={v!r}" for k, v in self.settings.items()]
        return f"{type(self).__name__}({', '.join(args)})"


class Scripted(Agent):
    """A Python function of one observation returning one action as the env takes it (an int
    for Discrete, a vector for Box); never trains. It must be importable by name (a function
    defined at the top of a module, a script or a notebook), since checkpoints, workers and
    `marl eval` find it that way."""

    kind = "scripted"

    def __init__(self, function: Callable[[np.ndarray], Any] | str, agents: Any = None):
        super().__init__(agents)
        self.function = function if isinstance(function, str) else function_path(function)

    def table(self) -> dict[str, Any]:
        return {"kind": self.kind, "function": self.function}


class Frozen(Agent):
    """An agent's actor from a checkpoint of this project (a saved system or a run's
    checkpoint.pt), played and never trained: e.g. a fixed opponent. `source`: the agent in
    that checkpoint (default: the one of the same name)."""

    kind = "frozen"

    def __init__(self, checkpoint: str | Path, source: str = "", agents: Any = None):
        super().__init__(agents)
        self.checkpoint, self.source = str(checkpoint), source

    def table(self) -> dict[str, Any]:
        out = {"kind": self.kind, "checkpoint": self.checkpoint}
        return {**out, "source": self.source} if self.source else out


# Keywords of the package this API grew from (marl: DQNAgent(model, obs_s, act_s, ...),
# MARL(agents_list=[...]).learn(env, nb_timesteps=...)), and what says the same here.
_FORMER = {
    "name": "a team's name is its key in MARL(agents={name: kind})",
    "model": "the networks are built from the spaces; hidden=N sets their width",
    "lr": "use actor_lr= and critic_lr=",
    "experience": "replay is the run's: MARL(replay={'capacity': N})",
    "obs_s": "spaces are read off the env",
    "act_s": "spaces are read off the env",
    "agents_list": "pass agents={agent name or pattern: kind}",
    "nb_timesteps": "learn(total_timesteps=N)",
    "nb_episodes": "test(episodes=N)",
}


def _suggest(key: str, known: Iterable[str]) -> str:
    """': did you mean ...?' for an unknown keyword, or what replaced a former one."""
    if key in _FORMER:
        return f" ({_FORMER[key]})"
    close = difflib.get_close_matches(key, sorted(known), n=3, cutoff=0.6)
    return f"; did you mean {' or '.join(close)}?" if close else ""


def agent_class(kind: registry.Kind) -> type[Agent]:
    """A registered kind's class in this API: MADDPG(), DQN(actor_lr=...), ..."""
    return type(kind.api, (Agent,), {"kind": kind.name, "__doc__": kind.summary,
                                     "__module__": __name__})  # fmt: skip


# Every registered kind with an API name that needs no constructor of its own.
for _kind in registry.kinds():
    if _kind.api and _kind.api not in globals():
        globals()[_kind.api] = agent_class(_kind)


def function_path(fn: Callable[..., Any]) -> str:
    """'module:function' of a function importable by that name; a ConfigError otherwise."""
    module, name = getattr(fn, "__module__", None), getattr(fn, "__qualname__", "")
    if not callable(fn) or not module or not name.isidentifier():
        raise ConfigError(
            f"a scripted agent or env factory must be a function defined at the top level of a "
            f"module (checkpoints, workers and marl eval find it by name), got {fn!r}"
        )
    if module == "__main__":
        raise ConfigError(
            f"{name} is defined in the script or notebook being run (__main__), which workers, "
            f"checkpoints and marl eval in other processes cannot import: move it into a module "
            f"beside the script (e.g. mine.py) and use it as mine.{name}"
        )
    return f"{module}:{name}"


def env_config(env: Any) -> dict[str, Any]:
    """The [env] table that rebuilds `env` in any process: an mpe2 env object (its scenario and
    constructor arguments), an env name, or a function returning a ParallelEnv."""
    if isinstance(env, str):
        return {"name": env}
    if hasattr(env, "possible_agents") and hasattr(env, "step"):
        if hasattr(env, "agent_iter") or hasattr(env, "last"):
            raise ConfigError(
                "env is a PettingZoo AEC env: give its parallel form (e.g. "
                "mpe2.simple_speaker_listener_v4.parallel_env())"
            )
        raw = getattr(env, "unwrapped", env)
        name = getattr(env, "metadata", {}).get("name", "")
        if type(raw).__module__.startswith("mpe2.") and re.fullmatch(r"simple\w*_v\d+", name):
            # The constructor's arguments (mpe2 envs keep them for pickling), less defaults;
            # continuous_actions always, since an [env] table without it means Box actions.
            params = inspect.signature(type(raw).__init__).parameters
            kwargs = {
                k: v
                for k, v in getattr(raw, "_ezpickle_kwargs", {}).items()
                if k != "render_mode"
                and (k == "continuous_actions" or k not in params or params[k].default != v)
            }
            table: dict[str, Any] = {"name": name}
            if "max_cycles" in kwargs:
                table["max_cycles"] = kwargs.pop("max_cycles")
            return {**table, "options": kwargs}
        raise ConfigError(
            f"env {type(env).__name__}: MARL builds its own copies of the env (one per rollout "
            "env, and in every worker), which it can do from an mpe2 env object; for another "
            "env, pass the function that makes it (a top-level function taking max_cycles and "
            "returning a ParallelEnv)"
        )
    if callable(env):
        return {"name": function_path(env)}
    raise ConfigError(
        "env must be a PettingZoo ParallelEnv (e.g. mpe2.simple_speaker_listener_v4"
        ".parallel_env()), an mpe2 scenario name, or a function returning a ParallelEnv; got "
        f"{type(env).__name__}"
    )


def _team_name(key: str) -> str:
    """A roster team's name from an agent name or pattern: adversary_* -> adversary."""
    name = re.sub(r"[^0-9A-Za-z_]+", "", key).strip("_")
    if not name:
        raise ConfigError(
            f"agents: {key!r} gives no team name; use Agent(agents={key!r}) under a name"
        )
    return name


def roster(agents: Mapping[str, Agent | Callable[..., Any]]) -> dict[str, dict[str, Any]]:
    """[roster] tables from MARL's `agents` mapping (a plain callable is a scripted agent)."""
    if not isinstance(agents, Mapping):
        raise ConfigError(
            "agents must map agent names or patterns (or team names) to kinds, e.g. "
            f"{{'speaker_0': DQN(), 'listener_0': MADDPG()}}; got {type(agents).__name__}"
        )
    out: dict[str, dict[str, Any]] = {}
    for key, agent in agents.items():
        if not isinstance(key, str) or not key:
            raise ConfigError(f"agents: keys must be agent names or patterns, got {key!r}")
        if not isinstance(agent, Agent):
            if not callable(agent):
                raise ConfigError(
                    f"agents[{key!r}]: expected a kind such as MADDPG() or DQN(), or a function "
                    f"(a scripted agent); got {agent!r}"
                )
            agent = Scripted(agent)
        name = key if agent.agents else _team_name(key)
        if name in out:
            raise ConfigError(f"agents: two entries give the team name {name!r}")
        out[name] = {"agents": agent.agents or [key], **agent.table()}
    return out


def _consented(method: Callable[..., Any]) -> Callable[..., Any]:
    """A method run under the system's answer on code its checkpoint names (MARL.load)."""

    @functools.wraps(method)
    def run(self: MARL, *args: Any, **kwargs: Any) -> Any:
        with consent.within(self._consent):
            return method(self, *args, **kwargs)

    return run


class MARL:
    """A system of agents trained in this process: `learn`, `test`, `act`, `render`, `save`,
    `load`. Arguments:

    - env: a PettingZoo ParallelEnv (any mpe2 scenario), an mpe2 scenario name, or a function
      returning a ParallelEnv.
    - agents: {agent name or pattern: kind}, e.g. {"speaker_0": DQN(), "listener_0":
      MADDPG(actor_lr=1e-3)}, or {team name: kind(agents="adversary_*")}; a plain function is a
      scripted agent. Agents left out are an error; with no `agents` at all, every agent is
      MADDPG (or the `config` file's roster).
    - config: a run config file (TOML, as for `marl up`) or RunConfig to start from.
    - seed, and the config's sections as dicts: algo={"batch_size": 512}, learner=
      {"samples_per_insert": 40}, replay=..., worker={"envs": 8}, eval=...
    """

    # Whether code its checkpoint names may be imported (MARL.load); the caller's own is.
    _consent = consent.Scope()

    def __init__(
        self,
        env: Any = None,
        agents: Mapping[str, Agent | Callable[..., Any]] | None = None,
        *,
        config: str | Path | RunConfig | None = None,
        seed: int | None = None,
        **sections: Mapping[str, Any],
    ):
        if isinstance(config, RunConfig):
            data = config_dump.to_dict(config)
        elif config is not None:
            data = config_dump.to_dict(config_mod.load(config))
        else:
            data = {}
        if env is not None:
            data["env"] = env_config(env)
        elif config is None:
            raise ConfigError("MARL needs an env (or a config file naming one)")
        if agents is not None:
            data["roster"] = roster(agents)
        if seed is not None:
            data["seed"] = seed
        known = ("algo", "learner", "replay", "worker", "eval")
        for section, values in sections.items():
            if section not in known:
                raise ConfigError(
                    f"MARL({section}=...): unknown argument{_suggest(section, known)} (sections: "
                    f"{', '.join(known)}, each a dict)"
                )
            if not isinstance(values, Mapping):
                raise ConfigError(f"MARL({section}=...): expected a dict of [{section}] keys")
            data[section] = {**data.get(section, {}), **values}
        self._start(config_mod.from_dict(data))

    @_consented
    def _start(self, cfg: RunConfig, resume: Path | None = None) -> None:
        self.run = LocalRun(cfg, resume=resume)
        self.config = cfg  # as given: LocalRun's own copy pins one thread and no prefetching
        self.spec = self.run.spec
        self.teams = self.run.core.teams
        self.recent: collections.deque[Episode] = collections.deque(maxlen=100)
        self._latest: tuple[int, JointPolicy] | None = None

    @property
    @_consented
    def policy(self) -> JointPolicy:
        """Every team's policy with the latest weights (what `save` writes, `marl eval`
        scores): the rollout's own copy takes new weights only every learner.publish_every
        updates, as workers do."""
        core = self.run.core
        if self._latest is None or self._latest[0] != core.updates:
            policy = joint_policy(self.config.seed, self.spec, self.teams, EVALUATE)
            policy.load(core.policy_arrays(), core.version)
            self._latest = (core.updates, policy)
        return self._latest[1]

    @classmethod
    def load(cls, path: str | Path, allow_code: bool = False) -> MARL:
        """A system from a checkpoint: one saved here, or a run's checkpoint.pt. Code it names
        (a 'module:kind', a 'module:factory' env, scripted functions, and what its frozen
        teams' checkpoints name, to any depth) is refused unless `allow_code=True`, for all
        the system builds later: a checkpoint is data, and may come from anyone."""
        p = Path(path)
        system = cls.__new__(cls)
        system._consent = consent.Scope(allow_code, "allow_code=True", str(p))
        with consent.within(system._consent):
            cfg, _, _ = checkpoint.saved_run(p, checkpoint.load(p))
        system._start(cfg, resume=p)
        return system

    @property
    def timesteps(self) -> int:
        """Joint transitions trained on so far (env steps of all the rollout envs)."""
        return self.run.core.inserted

    @property
    def updates(self) -> int:
        return self.run.core.updates

    def team_returns(self) -> dict[str, float]:
        """Mean return of each team over the last 100 training episodes (with exploration)."""
        if not self.recent:
            return {}
        per_agent = np.array([e.agent_returns for e in self.recent])
        return {t.name: float(per_agent[:, list(t.members)].sum(axis=1).mean()) for t in self.teams}

    @_consented
    def learn(
        self,
        total_timesteps: int | None = None,
        progress: bool = True,
        callback: Callable[[MARL, dict[str, float]], None] | None = None,
        **unknown: Any,
    ) -> MARL:
        """Train until `total_timesteps` joint transitions have been collected in all (counting
        earlier calls and a loaded checkpoint's), holding the config's replay ratio. `progress`
        shows a bar with every team's recent return; `callback(system, losses)` runs after each
        update."""
        _no_unknown("learn", unknown, ("total_timesteps", "progress", "callback"))
        if hasattr(total_timesteps, "possible_agents") or hasattr(total_timesteps, "step"):
            raise ConfigError(
                "learn(env, ...): the env is given once, to MARL(env, agents=...); learn takes "
                "total_timesteps"
            )
        if not isinstance(total_timesteps, int) or total_timesteps < 0:
            raise ConfigError(
                f"total_timesteps must be a whole number >= 0, got {total_timesteps!r}"
            )
        bar = _Progress(self, total_timesteps) if progress else None

        def on_update(_core: Any, metrics: dict[str, float]) -> None:
            if callback is not None:
                callback(self, metrics)

        def on_episodes(episodes: list[Episode]) -> None:
            self.recent.extend(episodes)
            if bar is not None:
                bar.show()

        try:
            self.run.run(total_timesteps, on_update, on_episodes)
        finally:
            if bar is not None:
                bar.close()
        return self

    @_consented
    def test(self, episodes: int = 100, seed: int | None = None, **unknown: Any) -> dict[str, Any]:
        """Evaluation without exploration on `episodes` fixed seeds (the config's eval seed by
        default): the summed return's mean and std, each agent's and team's mean return, and
        the task's measures (e.g. reach on speaker-listener)."""
        _no_unknown("test", unknown, ("episodes", "seed"))
        if hasattr(episodes, "possible_agents") or hasattr(episodes, "step"):
            raise ConfigError(
                "test(env, ...): the env is given once, to MARL(env, agents=...); test takes "
                "episodes"
            )
        if not isinstance(episodes, int) or episodes < 1:
            raise ConfigError(f"episodes must be a whole number >= 1, got {episodes!r}")
        start = self.config.eval.seed if seed is None else seed
        return evaluate(self.policy, self.config.env, self.spec, episodes, start)

    @_consented
    def act(self, observations: Mapping[str, Any], explore: bool = False) -> dict[str, Any]:
        """Every agent's action, as the env takes it, for one step's observations (the dict a
        ParallelEnv's reset and step return)."""
        missing = [a.name for a in self.spec.agents if a.name not in observations]
        if missing:
            raise ConfigError(f"act: no observation for {', '.join(missing)}")
        obs = [flatten_obs(a, observations[a.name])[None] for a in self.spec.agents]
        actions = self.policy.act(obs, explore)
        return {a.name: a.to_env(actions[i][0]) for i, a in enumerate(self.spec.agents)}

    @_consented
    def render(self, path: str | Path, seed: int | None = None) -> int:
        """An animated GIF of one episode without exploration; returns the frames written."""
        from marl_zenoh.render import render_episode

        start = self.config.eval.seed if seed is None else seed
        return render_episode(self.config, self.spec, self.policy, Path(path), seed=start)

    def save(self, path: str | Path) -> Path:
        """A checkpoint (the services' format): `MARL.load` it, resume it with `marl learner
        --resume` (as <run-dir>/checkpoint.pt), play it as a frozen opponent, `marl eval` it."""
        p = Path(path)
        self.run.core.save(p)
        return p

    def save_config(self, path: str | Path) -> Path:
        """The run's config as a TOML file, for the services: `marl up --config FILE --run-dir
        DIR --resume` continues a system saved as DIR/checkpoint.pt."""
        p = Path(path)
        p.write_text(config_dump.to_toml(self.config))
        return p

    def close(self) -> None:
        self.run.close()

    def __enter__(self) -> MARL:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        names = self.spec.names
        teams = ", ".join(f"{t.name}: {t.kind} {[names[i] for i in t.members]}" for t in self.teams)
        return f"MARL({self.spec.env}, {teams}, {self.timesteps} timesteps)"


def _no_unknown(method: str, unknown: Mapping[str, Any], known: Iterable[str]) -> None:
    for key in unknown:
        raise ConfigError(f"{method}({key}=...): unknown argument{_suggest(key, known)}")


class _Progress:
    """A progress line on stderr (rich's bar where a terminal shows it)."""

    def __init__(self, system: MARL, total: int):
        self.system, self.total = system, total
        self.last = -1.0
        self.bar: Any = None
        try:
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
        except ImportError:  # pragma: no cover - rich is a dependency
            return
        self.bar = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(),
            TextColumn("{task.completed:,}/{task.total:,} steps"), TimeRemainingColumn(),
            TextColumn("{task.fields[returns]}"), transient=False,
        )  # fmt: skip
        self.task = self.bar.add_task("learn", total=total, returns="")
        self.bar.start()

    def returns(self) -> str:
        return "  ".join(f"{k} {v:.2f}" for k, v in self.system.team_returns().items())

    def show(self) -> None:
        done = self.system.timesteps
        if self.bar is not None:
            self.bar.update(self.task, completed=min(done, self.total), returns=self.returns())
        elif done - self.last >= self.total / 20:
            self.last = done
            print(f"learn {done}/{self.total}  {self.returns()}", file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.show()
            self.bar.stop()
