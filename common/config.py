"""Run configuration: frozen dataclasses loaded from TOML, with command-line overrides.

Each component receives only its own section. Every error names the file, the key and
what was expected, in one line, so a typo is a message and never a traceback.

Long because every key is declared here with its documentation and bounds, one place a user
reads to learn what a config may say.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import re
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marl_zenoh.algorithms import registry
from marl_zenoh.errors import CodeRefused, ConfigError
from marl_zenoh.overrides import merge_override, parse_override

# The most sub-policies per agent: the index travels in one byte and every sub-policy's
# parameters in each weights message.
MAX_ENSEMBLE = 64
# A named function ("package.module:function"), for the fields whose metadata says "named".
NAMED = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*")


def bounded(
    default: Any,
    *,
    gt: float | None = None,
    ge: float | None = None,
    le: float | None = None,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A config field's default with its bounds (> gt, >= ge, <= le) or its choices, in the
    field's metadata: check_value enforces them wherever the key is given."""
    meta = {
        k: v for k, v in (("gt", gt), ("ge", ge), ("le", le), ("choices", choices)) if v is not None
    }
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class EnvConfig:
    name: str = "simple_speaker_listener_v4"
    """An mpe2 scenario (e.g. simple_spread_v3) or 'module:factory' returning a ParallelEnv."""
    max_cycles: int = bounded(25, gt=0)
    """Episode length; episodes end by truncation here."""
    options: Mapping[str, Any] = field(default_factory=dict)
    """Extra keyword arguments for the env constructor (e.g. N = 3 for simple_spread)."""
    obs_bound: float = bounded(1e6, gt=0)
    """Observations beyond +-this are bad data, like NaN: a worker drops (and counts) the
    transitions that hold one, the learner refuses a message with one. A finite but huge
    observation turns every network it reaches non-finite."""


@dataclass(frozen=True)
class AlgoConfig:
    """The settings every trainable kind reads. A kind's own keys extend this class in the
    kind's module (registry.Kind.config); a team's settings are an instance of its kind's."""

    name: str = "maddpg"
    """The kind that trains every agent when the run has no roster (a roster team's `kind` wins):
    any trainable kind of algorithms/registry.py (a wrong name's error lists them; the README
    and docs/concepts.md describe each)."""
    hidden: int = bounded(128, gt=0)
    """Units in each of the two hidden layers of actors and critics."""
    actor_lr: float = bounded(1e-3, gt=0)
    """Adam learning rate of the actors."""
    critic_lr: float = bounded(1e-3, gt=0)
    """Adam learning rate of the critics."""
    gamma: float = bounded(0.95, ge=0, le=1)
    """Discount factor."""
    tau: float = bounded(0.01, ge=0, le=1)
    """Soft target update rate: target <- tau * online + (1 - tau) * target."""
    batch_size: int = bounded(1024, gt=0)
    """Transitions per update, the same indices for every agent."""
    grad_clip: float = bounded(0.5, ge=0)
    """Max gradient norm for actor and critic steps (0 disables)."""
    box_head: str = bounded("sigmoid", choices=("sigmoid", "softmax"))
    """How actors fill a Box(0, 1) action: "sigmoid", each component on its own (the whole box,
    so an MPE agent can push along x and y at once), or "softmax", a point of the simplex (the
    paper's code; it halves the diagonal force and caps speaker-listener near -16.7, as
    benchmarks/ceiling.py measures). Discrete
    actions are always categorical."""
    layer_norm: bool = False
    """Layer normalisation of the hidden layers of actors and critics."""
    obs_norm: bool = False
    """Actors and critics see each observation standardised by the running mean and std of the
    observations the learner has trained on (sent to workers with the weights)."""
    n_step: int = bounded(1, gt=0, le=255)
    """Transitions span n env steps (fewer where the episode ends first): the discounted sum of
    n rewards, bootstrapped with gamma^n. Workers fold them; 1 is the paper's 1-step target."""
    share_params: bool = False
    """Agents of one team (agent_0, agent_1, ...: the same name up to _<n> and the same spaces)
    share one actor and one centralised critic, trained on all members' transitions; each
    member's critic input puts its own observation and action first."""
    others_actions: str = bounded("replay", choices=("replay", "current", "joint"))
    """The other agents' actions in an actor's loss: "replay", those in the sampled batch (the
    paper); "current", what their current actors do in the sampled states; "joint", the same
    with the gradient flowing through them too (a centralised policy gradient: each actor
    learns from every critic it moves, e.g. a team's shared actor from all its seats)."""
    exploration: str = bounded(
        "", choices=("", "relaxed", "ou", "gaussian", "epsilon", "boltzmann", "parameter")
    )
    """How acting explores on workers: "relaxed", the sampled soft actions of the losses (the
    paper's; maddpg, ddpg and matd3's default); "ou", Ornstein-Uhlenbeck noise added to the
    deterministic action; "gaussian", independent normal noise; "epsilon", a uniformly random
    action with probability epsilon (dqn's default); "boltzmann" (dqn), an action drawn from
    softmax(Q / T) with T = `temperature`, so an agent explores more where its values are close
    and its exploration depends on what it observes; "parameter" (dqn), the greedy action of
    a perturbed copy of the Q network (parameter noise: Plappert et al., 2018), each weight
    tensor w moved by noise_sigma * std(w) * N(0, 1), the noise drawn anew every
    `exploration_period` env steps of the run and the same on every worker, so for a period
    the whole run explores one consistent, observation-dependent deviation (long enough for a
    teammate to learn what it means); "" the kind's default (sac explores by sampling its
    stochastic policy and takes nothing else)."""
    noise_sigma: float = bounded(0.2, ge=0)
    """Scale of OU and Gaussian noise, on actions in [0, 1] ..."""
    noise_sigma_final: float = bounded(0.0, ge=0)
    """... decaying linearly to this ..."""
    noise_decay_steps: int = bounded(0, ge=0)
    """... over this many env steps of the whole run (0: sigma stays noise_sigma)."""
    epsilon_start: float = bounded(1.0, ge=0, le=1)
    """Epsilon-greedy: the chance of a random action at the start ..."""
    epsilon_final: float = bounded(0.05, ge=0, le=1)
    """... and at the end of the schedule ..."""
    epsilon_decay_steps: int = bounded(50_000, ge=0)
    """... reached after this many env steps of the whole run ..."""
    epsilon_decay: str = bounded("linear", choices=("linear", "exponential"))
    """... along a "linear" or "exponential" path."""
    expert: str = field(default="", metadata={"named": True})
    """A hand-written policy that guides early training: "package.module:function", called like
    a scripted team's function (one observation in, one action out as the env takes it). While
    exploring, each env's step takes the expert's actions for the whole team instead of the
    kind's with probability `expert_start`, decaying to `expert_final` over
    `expert_decay_steps` env steps of the run along `expert_decay`'s path; "" none."""
    expert_start: float = bounded(0.5, ge=0, le=1)
    """The chance of the expert's actions at the start ..."""
    expert_final: float = bounded(0.0, ge=0, le=1)
    """... and at the end of the schedule ..."""
    expert_decay_steps: int = bounded(50_000, ge=0)
    """... reached after this many env steps of the whole run (0: expert_start for ever) ..."""
    expert_decay: str = bounded("linear", choices=("linear", "exponential"))
    """... along a "linear" or "exponential" path."""
    lr_final_fraction: float = bounded(1.0, gt=0)
    """Learning rates decay linearly to this fraction of their start value ..."""
    lr_decay_updates: int = bounded(0, ge=0)
    """... over this many updates, then stay there (0: constant learning rates)."""
    ensemble: int = bounded(1, gt=0, le=MAX_ENSEMBLE)
    """maddpg, ddpg, matd3: K sub-policies (actors and target actors) per agent, the policy
    ensembles of Lowe et al. (2017, section 4.3). Each agent acts with one of them drawn
    uniformly at every episode's start; the drawn index travels with its transitions, and
    sub-policy k trains only on the rows it acted in. An agent's critic is shared by its
    sub-policies. 1: one policy per agent (up to MAX_ENSEMBLE)."""
    infer_policies: bool = False
    """maddpg, matd3: each agent learns an approximation of every other agent's policy its
    critic sees, from that agent's observations and the actions replay holds (maximum
    likelihood, section 4.2), and its critic target takes the approximation's a' instead of the
    other's own policy (also where none can be asked: a human)."""
    infer_window: int = bounded(4096, ge=0)
    """The inferred policies learn from the latest samples, as in the paper: each update's
    approximation step takes batch_size rows drawn from the last `infer_window` transitions
    inserted, so it follows the others' policies as they are now, not replay's mixture of
    their past ones. 0: the update's own batch, drawn from the whole replay. One window serves
    the run (set it in [algo])."""


@dataclass(frozen=True)
class RolloutConfig(AlgoConfig):
    """AlgoConfig and the keys of a rollout queue (sources.RolloutSource), which the settings of
    every on-policy kind (registry.Kind.data "rollout") extend."""

    rollout_rows: int = bounded(3200, gt=0)
    """Joint transitions that make one iteration's batch (more, up to twice this, where workers
    delivered more while the last iteration trained)."""
    max_lag: int = bounded(1, ge=0)
    """Transitions acted with a policy more than this many iterations old are dropped (and
    counted) instead of trained on."""


@dataclass(frozen=True)
class AlgoSection(AlgoConfig):
    """The [algo] table: AlgoConfig's keys, and keys of particular kinds (each checked against
    the kinds that declare it), which apply to every team of a kind that has them."""

    kind_keys: Mapping[str, Any] = field(default_factory=dict)


KindKeys = dict[str, tuple[Any, Mapping[str, Any], tuple[str, ...]]]


def kind_keys() -> KindKeys:
    """The keys trainable kinds add to AlgoConfig: key -> (type, bounds, the kinds that have
    it). Where two kinds declare one key, the first registered gives its type and bounds."""
    return dict(_kind_keys(registry.kinds()))


@functools.lru_cache(maxsize=4)
def _kind_keys(kinds: tuple[registry.Kind, ...]) -> KindKeys:
    """kind_keys for this registry (resolving every kind's type hints is most of a config
    load's time otherwise); a kind registered later makes a new key and a new answer."""
    base = {f.name for f in dataclasses.fields(AlgoConfig)}
    out: KindKeys = {}
    for kind in kinds:
        if not kind.trainable:
            continue
        cls = kind.config_class()
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name in base:
                continue
            hint, bounds, owners = out.get(f.name, (hints[f.name], f.metadata, ()))
            out[f.name] = (hint, bounds, (*owners, kind.name))
    return out


@dataclass(frozen=True)
class ReplayConfig:
    capacity: int = bounded(1_000_000, gt=0)
    """Joint transitions kept; the oldest are overwritten."""
    prioritized: bool = False
    """Prioritized replay (Schaul et al., 2016) for the teams that train from replay: a row is
    drawn with probability p_i^alpha / sum_k p_k^alpha, p_i its last |TD error| (the mean
    over the teams trained on it of each one's mean over its critics) plus `epsilon`, new rows
    at the largest priority so far; each row's critic loss weighs (N P(i))^-beta, over the
    batch's largest."""
    alpha: float = bounded(0.6, ge=0)
    """How strongly priorities skew sampling: 0 is uniform."""
    beta: float = bounded(0.4, ge=0, le=1)
    """The importance weights' exponent at the start, rising linearly to 1 ..."""
    beta_steps: int = bounded(1_000_000, ge=0)
    """... over this many env steps of the whole run (0: 1 from the start)."""
    epsilon: float = bounded(1e-6, gt=0)
    """Added to every |TD error|, so no row's chance of being drawn falls to 0."""


@dataclass(frozen=True)
class LearnerConfig:
    samples_per_insert: float = bounded(20.0, gt=0)
    """Sampled transitions per inserted transition, held whatever the number of workers."""
    learning_starts: int = bounded(25_600, ge=0)
    """Transitions in replay before the first update."""
    insert_slack: int = bounded(20_000, ge=0)
    """How many transitions workers may run ahead of the ratio (their credit)."""
    publish_every: int = bounded(10, gt=0)
    """Publish actor weights every this many updates."""
    max_env_steps: int = bounded(0, ge=0)
    """Stop after this many inserted transitions (0: no limit)."""
    max_seconds: float = bounded(0.0, ge=0)
    """Stop after this many seconds of wall time (0: no limit)."""
    checkpoint_every_s: float = bounded(300.0, ge=0)
    """Seconds between periodic checkpoints (0: only the final one)."""
    metrics_every_s: float = bounded(2.0, ge=0)
    """Seconds between metrics records and publications."""
    save_replay: bool = False
    """Also store the replay buffer in checkpoints (large)."""
    worker_timeout_s: float = bounded(5.0, gt=0)
    """A worker holding unused credit that sends nothing this long is marked gone, credit freed."""
    max_workers: int = bounded(256, gt=0)
    """Worker ids the learner keeps books for; new ids beyond it are refused (gone ones expire)."""
    threads: int = bounded(0, ge=0)
    """Torch threads for the learner's updates; 0: every core this process may use, up to 8.
    Workers mostly wait for credit, so their cores are the learner's to use (workers act on one
    thread each)."""
    precision: str = bounded("auto", choices=("auto", "fp32", "bf16"))
    """Arithmetic of the updates: "fp32"; "bf16", bfloat16 autocast for the hidden layers (each
    network's output layer stays fp32, so Q values keep their resolution); "auto", bf16 on
    hardware with bf16 matrix units (CPUs with AMX or AVX-512 BF16, CUDA GPUs that have them),
    else fp32."""
    prefetch: bool = True
    """Sample and prepare the next batch in a background thread while an update runs."""
    device: str = bounded("auto", choices=("auto", "cpu", "cuda"))
    """Where updates run: "cpu", "cuda" (an error when no GPU is present) or "auto" (cuda if
    present). Workers always act on CPU."""


@dataclass(frozen=True)
class WorkerConfig:
    envs: int = bounded(8, gt=0, le=65535)
    """Envs stepped in lockstep per worker, with one batched inference per step."""
    batch_transitions: int = bounded(200, gt=0)
    """Joint transitions per published message."""
    metrics_every_s: float = bounded(10.0, ge=0)
    """Seconds between a worker's metrics messages (steps, refused messages by reason)."""


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = bounded(100, gt=0)
    """Episodes per evaluation, each on its own fixed seed."""
    seed: int = bounded(1_000_000, ge=0)
    """First evaluation seed; episode i uses seed + i."""
    every_s: float = bounded(30.0, gt=0)
    """Seconds between evaluations by the evaluator process."""


# One replay, one batch and one n-step fold (with one discount) serve every team.
RUN_WIDE = ("n_step", "batch_size", "gamma", "infer_window")


@dataclass(frozen=True)
class TeamConfig:
    """One roster entry: which agents, their kind, and the [algo] settings this team changes."""

    agents: tuple[str, ...]
    """Agent names or shell-style patterns (adversary_*), matched against the env's agents."""
    kind: str
    """A registered kind (algorithms/registry.py), or "package.module:kind" for another
    package's."""
    function: str = ""
    """scripted: 'package.module:function', called with one observation, returning one action
    as the env takes it (an int for Discrete, a vector for Box)."""
    checkpoint: str = ""
    """frozen: a checkpoint of this project whose actor this team plays ..."""
    source: str = ""
    """... the actor of this agent in that checkpoint (default: the agent of the same name)."""
    algo: Mapping[str, Any] = field(default_factory=dict)
    """The team's own [algo] keys (learning rates, exploration, sharing, ...), over [algo]."""


@dataclass(frozen=True)
class RunConfig:
    seed: int = bounded(0, ge=0)
    """Fixes network init, sampling and every worker's env seeds."""
    env: EnvConfig = field(default_factory=EnvConfig)
    algo: AlgoSection = field(default_factory=AlgoSection)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    worker: WorkerConfig = field(default_factory=WorkerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    roster: Mapping[str, TeamConfig] = field(default_factory=dict)
    """Teams by name ([roster.<team>] tables); empty: one team "all", every agent of algo.name."""


def team_algo(run: RunConfig, team: TeamConfig) -> AlgoConfig:
    """A team's settings, an instance of its kind's settings class: [algo]'s keys that its kind
    has, the team's own keys on top, and its kind as the name. A kind that never trains reads
    AlgoConfig's keys under the run's default kind (algo.name)."""
    kind = registry.get(team.kind)
    cls = kind.config_class()
    own = {f.name for f in dataclasses.fields(cls)}
    values = {f.name: getattr(run.algo, f.name) for f in dataclasses.fields(AlgoConfig)}
    values.update({k: v for k, v in run.algo.kind_keys.items() if k in own})
    name = team.kind if kind.trainable else run.algo.name
    return typing.cast(AlgoConfig, cls(**{**values, **team.algo, "name": name}))


def _trained_kinds(run: RunConfig) -> list[str]:
    """The run's default kind (algo.name) and its teams' kinds that train, each once."""
    kinds = [run.algo.name, *(t.kind for t in run.roster.values())]
    return list(dict.fromkeys(k for k in kinds if registry.get(k).trainable))


def check_kind_keys(run: RunConfig) -> None:
    """Every key of a particular kind in [algo] belongs to the run's default kind (algo.name)
    or to the kind of some team of the run: a ConfigError naming the kinds that have it
    otherwise (a --set that would change nothing)."""
    trained = _trained_kinds(run)
    read = {f.name for k in trained for f in dataclasses.fields(registry.get(k).config_class())}
    owners = kind_keys()
    for key in run.algo.kind_keys:
        if trained and key not in read:
            raise ConfigError(
                f"algo.{key} is a key of {', '.join(owners[key][2])}, and no team of this run "
                f"is of that kind (kinds: {', '.join(trained)})"
            )


def check_prioritized(run: RunConfig) -> None:
    """replay.prioritized only where some team trains from replay: a one-line ConfigError
    otherwise (the on-policy and table kinds learn from rollouts, and nothing would change)."""
    entries = [(run.algo.name, {}), *((t.kind, t.algo) for t in run.roster.values())]
    keys = run.algo.kind_keys
    if run.replay.prioritized and not any(
        registry.get(kind).trains_from_replay({**keys, **algo}) for kind, algo in entries
    ):
        able = ", ".join(k.name for k in registry.kinds() if k.trainable and k.data == "replay")
        raise ConfigError(
            f"replay.prioritized: no team of this run trains from replay (kinds: "
            f"{', '.join(_trained_kinds(run)) or 'none that train'}); it is for {able}, "
            'and the table kinds with learn_from = "replay"'
        )


def unread_kind_keys_dropped(run: RunConfig) -> RunConfig:
    """The run less the [algo] keys no kind of it reads: a checkpoint's saved config may hold
    keys of kinds the run has none of, which are dropped there rather than refused."""
    read = {f.name for k in _trained_kinds(run) for f in dataclasses.fields(
        registry.get(k).config_class())}  # fmt: skip
    kept = {k: v for k, v in run.algo.kind_keys.items() if k in read}
    algo = dataclasses.replace(run.algo, kind_keys=types.MappingProxyType(kept))
    return dataclasses.replace(run, algo=algo)


def check_value(name: str, value: Any, hint: Any, bounds: Mapping[str, Any] | None = None) -> Any:
    """`value` for the dotted key `name` (e.g. algo.actor_lr, used in messages), of type
    `hint`, within `bounds` (a field's metadata: gt, ge, le, choices). Returns the value as
    stored (an int given for a float becomes a float); a one-line ConfigError otherwise."""
    bounds = bounds or {}
    origin = typing.get_origin(hint)
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif hint is str:
        ok = isinstance(value, str)
    elif origin in (Mapping, dict) or hint is Mapping:
        ok = isinstance(value, Mapping)
        value = types.MappingProxyType(dict(value)) if ok else value
    else:  # pragma: no cover - only the types above are used in this module
        raise TypeError(f"unsupported config type {hint}")
    if not ok:
        want = getattr(hint, "__name__", str(hint))
        raise ConfigError(f"{name} must be {want}, got {value!r}")
    if hint is float and not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    if "gt" in bounds and value <= bounds["gt"]:
        raise ConfigError(f"{name} must be > {bounds['gt']}, got {value!r}")
    if "ge" in bounds and "le" in bounds and not bounds["ge"] <= value <= bounds["le"]:
        raise ConfigError(f"{name} must be in [{bounds['ge']}, {bounds['le']}], got {value!r}")
    if "ge" in bounds and value < bounds["ge"]:
        raise ConfigError(f"{name} must be >= {bounds['ge']}, got {value!r}")
    if "le" in bounds and value > bounds["le"]:
        raise ConfigError(f"{name} must be at most {bounds['le']}, got {value!r}")
    if bounds.get("named") and value and not NAMED.fullmatch(value):
        raise ConfigError(f"{name} must look like 'package.module:function', got {value!r}")
    choices = registry.names(trainable=True) if name == "algo.name" else bounds.get("choices")
    if choices and value not in choices:
        shown = ", ".join(c if c else '"" (the default)' for c in choices)
        raise ConfigError(f"{name} must be one of {shown}, got {value!r}")
    return value


def field_bounds(cls: type) -> dict[str, Mapping[str, Any]]:
    """Each field's bounds (its metadata), by name."""
    return {f.name: f.metadata for f in dataclasses.fields(cls)}


def unknown_key(name: str, known: Iterable[str], section: str, declared: str) -> ConfigError:
    """The one line for a key no table has: the closest keys (a typo's did-you-mean), else the
    section's keys where they fit in a short line, else where they are declared. `name` is the
    dotted key, `section` its table ("" for the top level), `declared` what declares its keys."""
    prefix, _, key = name.rpartition(".")
    keys = sorted(set(known))
    close = difflib.get_close_matches(key, keys, n=3, cutoff=0.6)
    if close:
        dotted = [f"{prefix}.{k}" if prefix else k for k in close]
        return ConfigError(f"unknown key {name!r}; did you mean {' or '.join(dotted)}?")
    where = f" in [{section}]" if section else ""
    if len(", ".join(keys)) <= 80:
        return ConfigError(f"unknown key {name!r} (known{where}: {', '.join(keys)})")
    table = f"[{section}]" if section else "the top level"
    return ConfigError(f"unknown key {name!r} (no key of {table} is close; {declared})")


def _build_team(name: str, data: Any, roster: Mapping[str, Any]) -> TeamConfig:
    where = f"roster.{name}"
    if not isinstance(data, Mapping):
        raise ConfigError(f"[{where}] must be a table, got {data!r}")
    data = dict(data)
    agents = data.pop("agents", None)
    if isinstance(agents, str):
        agents = [agents]
    if agents is None:  # e.g. a --set for a team the config does not have
        teams = [t for t, d in roster.items() if isinstance(d, Mapping) and "agents" in d]
        named = f"the teams that do: {', '.join(teams)}" if teams else "no team does"
        raise ConfigError(
            f"{where} names no agents ({where}.agents: a name, a pattern or a list of them); "
            f"{named}"
        )
    if not agents or not all(isinstance(a, str) and a for a in agents):
        raise ConfigError(f"{where}.agents must be a name, a pattern or a list of them")
    kind = data.pop("kind", None)
    try:
        registry.get(kind if isinstance(kind, str) else repr(kind))
    except registry.UnknownKind as e:
        raise ConfigError(f"{where}.kind {e}") from None
    own: dict[str, Any] = {}
    for key in ("function", "checkpoint", "source"):
        if key in data:
            own[key] = check_value(f"{where}.{key}", data.pop(key), str)
    if kind == "scripted" and not own.get("function"):
        raise ConfigError(f"{where}: a scripted team needs function = 'package.module:function'")
    if kind == "frozen" and not own.get("checkpoint"):
        raise ConfigError(f"{where}: a frozen team needs checkpoint = 'PATH'")
    if kind != "frozen" and ("checkpoint" in own or "source" in own):
        raise ConfigError(f"{where}: checkpoint and source are for frozen teams only")
    if kind != "scripted" and "function" in own:
        raise ConfigError(f"{where}: function is for scripted teams only")
    settings = registry.get(kind).config_class()
    hints = typing.get_type_hints(settings)
    algo: dict[str, Any] = {}
    for key, value in data.items():
        if key in RUN_WIDE:
            raise ConfigError(f"{where}.{key}: {key} holds for the whole run; set it in [algo]")
        if key not in hints or key == "name":
            others = kind_keys().get(key)
            if others:
                raise ConfigError(
                    f"{where}.{key} is a key of {', '.join(others[2])}, not of kind {kind}"
                )
            known = {"agents", "kind", "function", "checkpoint", "source", *hints} - {"name"}
            declared = f"kind {kind}'s settings, {settings.__name__}, declare them"
            raise unknown_key(f"{where}.{key}", known, where, declared)
        algo[key] = check_value(f"{where}.{key}", value, hints[key], field_bounds(settings)[key])
    if algo.get("expert") and not registry.get(kind).trainable:
        raise ConfigError(f"{where}.expert: kind {kind} learns nothing for an expert to guide; "
                          "algo.expert is for teams of a kind that trains")  # fmt: skip
    return TeamConfig(tuple(agents), kind, algo=types.MappingProxyType(algo), **own)


def _build(cls: type, data: Mapping[str, Any], section: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if cls is AlgoSection:
        del fields["kind_keys"]
    kwargs: dict[str, Any] = {}
    by_kind: dict[str, Any] = {}
    # The roster first: a roster naming another package's kind imports it, and with it the
    # keys that kind adds to [algo].
    for key, value in sorted(data.items(), key=lambda kv: kv[0] != "roster"):
        name = f"{section}.{key}" if section else key
        extra = kind_keys() if cls is AlgoSection else {}
        if key not in fields and key in extra:
            hint, bounds, _ = extra[key]
            by_kind[key] = check_value(name, value, hint, bounds)
            continue
        if key not in fields:
            declared = f"{cls.__name__} in common/config.py declares them"
            if cls is AlgoSection:
                declared = "AlgoConfig in common/config.py and each kind's settings declare them"
            raise unknown_key(name, {*fields, *extra}, section, declared)
        hint = hints[key]
        if cls is RunConfig and key == "roster":
            if not isinstance(value, Mapping):
                raise ConfigError(f"[roster] must hold [roster.<team>] tables, got {value!r}")
            kwargs[key] = types.MappingProxyType(
                {team: _build_team(team, entry, value) for team, entry in value.items()}
            )
        elif dataclasses.is_dataclass(hint):
            if not isinstance(value, Mapping):
                raise ConfigError(f"[{name}] must be a table, got {value!r}")
            kwargs[key] = _build(hint, value, name)  # type: ignore[arg-type]
        else:
            kwargs[key] = check_value(name, value, hint, fields[key].metadata)
    if by_kind:
        kwargs["kind_keys"] = types.MappingProxyType(by_kind)
    return cls(**kwargs)


def from_dict(
    data: Mapping[str, Any], overrides: Iterable[str] = (), source: str = "", saved: bool = False
) -> RunConfig:
    """Build a RunConfig from nested mappings plus 'section.key=value' overrides. `saved`: a
    config a checkpoint holds, whose [algo] keys of kinds the run lacks are dropped, not
    refused."""
    merged = _to_plain(data)
    for text in overrides:
        keys, value = parse_override(text)
        merge_override(merged, keys, value)
    try:
        run = typing.cast(RunConfig, _build(RunConfig, merged, ""))
        if saved:
            return unread_kind_keys_dropped(run)
        check_kind_keys(run)
        check_prioritized(run)
        return run
    except CodeRefused:
        raise  # it names its file already
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}" if source else str(e)) from None


def _to_plain(data: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _to_plain(v) if isinstance(v, Mapping) else v for k, v in data.items()}


def load(path: str | Path, overrides: Iterable[str] = ()) -> RunConfig:
    """Load a TOML run config; raises ConfigError with a one-line reason."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {p} not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    return from_dict(data, overrides, source=str(p))
