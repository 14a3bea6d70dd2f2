"""The transition schema, declared once, and the joint multi-agent replay built from it.

`Transitions` names the fields with their types; `FIELDS` says, per field, whether it exists
once per agent or once per joint transition, its dtype and its width. Replay storage, the
wire codec, concatenation, selection and the test builders all iterate over FIELDS, so a new
field is one line here. Each agent has its own observation and action width; one index
addresses the same joint transition in every agent's arrays, so a sample is consistent.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from marl_zenoh.config import MAX_ENSEMBLE
from marl_zenoh.specs import AgentSpec, EnvSpec
from marl_zenoh.sumtree import SumTree


class Transitions(NamedTuple):
    """n joint transitions; per-agent fields are tuples in spec order."""

    obs: tuple[np.ndarray, ...]  # [n, obs_dim_i] float32
    act: tuple[np.ndarray, ...]  # [n, act_dim_i] float32, stored form (specs.py)
    rew: tuple[np.ndarray, ...]  # [n] float32
    next_obs: tuple[np.ndarray, ...]  # [n, obs_dim_i] float32: the real next obs, never a reset's
    term: tuple[np.ndarray, ...]  # [n] bool: terminated (no bootstrap)
    trunc: np.ndarray  # [n] bool: the episode was cut by the time limit (bootstrap through it)
    version: np.ndarray  # [n] int64: weight version of the policy that chose the action
    steps: np.ndarray  # [n] uint8: env steps the transition spans (n-step returns; 1 plain)
    policy_index: tuple[np.ndarray, ...]  # [n] uint8: the sub-policy that acted (ensembles; 0)
    logp: tuple[np.ndarray, ...]  # [n] float32: log-probability of the action (on-policy kinds)
    env: np.ndarray  # [n] uint16: the env of its sender's VectorEnv it was stepped in

    def __len__(self) -> int:
        return int(self.trunc.shape[0])


@dataclass(frozen=True)
class Field:
    name: str
    dtype: str
    """numpy dtype, little-endian: how the field is stored and sent."""
    per_agent: bool
    width: Callable[[AgentSpec], int] | None = None
    """Vector width per agent; None: one value per transition."""
    finite: bool = False
    """Checked for NaN and infinities on the wire."""
    boolean: bool = False
    default: int | None = None
    """Value for a message or replay file from before the field existed (None: required)."""
    limit: int | None = None
    """Values must be below this (checked on the wire)."""
    tensor: str | None = None
    """The torch dtype a learner's Batch holds it in; None: not in the Batch."""
    extra: bool = False
    """Recorded at acting time by the kinds that declare it (registry.Kind.extras, filled
    from TeamPolicy.recorded()), not by the env step; the default where no kind does."""

    def shape(self, n: int, agent: AgentSpec | None) -> tuple[int, ...]:
        return (n, self.width(agent)) if self.width is not None and agent is not None else (n,)


FIELDS: tuple[Field, ...] = (
    Field("obs", "<f4", True, lambda a: a.obs_dim, finite=True, tensor="float32"),
    Field("act", "<f4", True, lambda a: a.act_dim, finite=True, tensor="float32"),
    Field("rew", "<f4", True, finite=True, tensor="float32"),
    Field("next_obs", "<f4", True, lambda a: a.obs_dim, finite=True, tensor="float32"),
    Field("term", "u1", True, boolean=True, tensor="float32"),
    Field("trunc", "u1", False, boolean=True),
    Field("version", "<i8", False),
    # Env steps the transition spans; 1 from senders before n-step returns existed.
    Field("steps", "u1", False, default=1, tensor="float32"),
    # Which of the agent's sub-policies acted (algo.ensemble; drawn per episode): sub-policy k
    # trains on the rows holding k. 0 for one policy, and from senders before ensembles.
    Field("policy_index", "u1", True, default=0, limit=MAX_ENSEMBLE, tensor="int64", extra=True),
    # log pi_b(a|o) of the policy that acted, for the on-policy kinds' importance ratios.
    Field("logp", "<f4", True, finite=True, default=0, tensor="float32", extra=True),
    # Which of the sender's envs: a transition's successor in its episode is the next row of
    # the same sender and env (on-policy advantages follow these chains).
    Field("env", "<u2", False, default=0),
)
assert tuple(f.name for f in FIELDS) == Transitions._fields, "FIELDS must follow Transitions"


def _native(f: Field) -> np.dtype:
    """The in-memory dtype: booleans as bool, the rest as on the wire."""
    return np.dtype(np.bool_) if f.boolean else np.dtype(f.dtype).newbyteorder("=")


def build(spec: EnvSpec, make: Callable[[Field, AgentSpec | None], np.ndarray]) -> Transitions:
    """Transitions whose every array is make(field, agent) (agent None for per-step fields)."""
    values: dict[str, Any] = {}
    for f in FIELDS:
        if f.per_agent:
            values[f.name] = tuple(make(f, a) for a in spec.agents)
        else:
            values[f.name] = make(f, None)
    return Transitions(**values)


def blank(f: Field, n: int, agent: AgentSpec | None) -> np.ndarray:
    """n rows of a field at its default (0 where it has none)."""
    return np.full(f.shape(n, agent), f.default or 0, dtype=_native(f))


def empty(spec: EnvSpec, n: int) -> Transitions:
    """n zeroed transitions (steps 1)."""
    return build(spec, lambda f, a: blank(f, n, a))


def _map(parts: list[Transitions], fn: Callable[[list[np.ndarray]], np.ndarray]) -> Transitions:
    values: dict[str, Any] = {}
    for f in FIELDS:
        columns = [getattr(p, f.name) for p in parts]
        if f.per_agent:
            values[f.name] = tuple(fn([c[i] for c in columns]) for i in range(len(columns[0])))
        else:
            values[f.name] = fn(columns)
    return Transitions(**values)


def concat(parts: list[Transitions]) -> Transitions:
    return _map(parts, lambda arrays: np.concatenate(arrays, axis=0))


def select(t: Transitions, idx: np.ndarray | slice) -> Transitions:
    """The transitions at `idx` (an index array or a slice)."""
    return _map([t], lambda arrays: arrays[0][idx])


class Prioritized(NamedTuple):
    """The rows of a prioritized sample: slots, each slot's write serial when drawn (to tell
    a row overwritten since from the one drawn), and each row's importance weight."""

    idx: np.ndarray  # [n] int64
    serial: np.ndarray  # [n] int64
    weights: np.ndarray  # [n] float32: (N P(i))^-beta over the sample's largest, in (0, 1]


class JointReplay:
    """Joint transitions in preallocated arrays, the oldest overwritten. `prioritized`: a sum
    tree (sumtree.py) also holds each row's priority, for sample_prioritized; a new row gets
    the largest priority any row has had (the paper's p_max), so it is drawn soon."""

    def __init__(self, spec: EnvSpec, capacity: int, prioritized: bool = False):
        self.spec = spec
        self.capacity = capacity
        self.store = empty(spec, capacity)  # preallocated; rows [0, size) are valid
        self.pos = 0  # next slot to write
        self.size = 0
        self.added = 0  # transitions ever added
        self.tree = SumTree(capacity) if prioritized else None
        self.max_priority = 1.0
        # Which transition (its number among all ever added) each slot holds; -1: unknown
        # (a replay file saved without priorities). Only kept with a tree.
        self.serial = np.full(capacity if prioritized else 0, -1, np.int64)

    def __len__(self) -> int:
        return self.size

    def _arrays(self, t: Transitions) -> list[tuple[str, np.ndarray]]:
        """(file key, array) for every array of `t`: per-agent ones as name_<agent index>."""
        return [(key, a) for key, _, a in self._fields(t)]

    @staticmethod
    def _fields(t: Transitions) -> list[tuple[str, Field, np.ndarray]]:
        out = []
        for f in FIELDS:
            value = getattr(t, f.name)
            if f.per_agent:
                out += [(f"{f.name}_{i}", f, a) for i, a in enumerate(value)]
            else:
                out.append((f.name, f, value))
        return out

    def add(self, t: Transitions) -> None:
        n = len(t)
        if n > self.capacity:  # only the newest `capacity` survive anyway
            t = select(t, slice(n - self.capacity, n))
            self.added += n - self.capacity
            n = self.capacity
        idx = (self.pos + np.arange(n)) % self.capacity
        for (_, dst), (_, src) in zip(self._arrays(self.store), self._arrays(t), strict=True):
            dst[idx] = src
        if self.tree is not None:
            self.tree.update(idx, self.max_priority)
            self.serial[idx] = self.added + np.arange(n)
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.added += n

    def sample_indices(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform indices, shared by all agents."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay")
        return rng.integers(0, self.size, size=n)

    def sample_prioritized(self, n: int, rng: np.random.Generator, beta: float) -> Prioritized:
        """n rows drawn in proportion to their priorities, stratified: the total split into n
        equal segments and one row drawn uniformly within each (Schaul et al., 2016, appendix
        B.2.1), with importance weights (N P(i))^-beta normalised by the sample's largest, so
        they only ever scale an update down."""
        if self.tree is None:
            raise ValueError("sample_prioritized needs a replay made with prioritized=True")
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay")
        total = self.tree.total
        idx = self.tree.find((np.arange(n) + rng.random(n)) * (total / n))
        weights = (self.size * self.tree.get(idx) / total) ** -beta
        weights = (weights / weights.max()).astype(np.float32)
        return Prioritized(idx, self.serial[idx].copy(), weights)

    def set_priorities(self, rows: Prioritized, priorities: np.ndarray) -> int:
        """New priorities for the rows of a sample; a slot written since it was drawn keeps its
        new row's priority. Returns how many were set."""
        assert self.tree is not None, "set_priorities needs a prioritized replay"
        keep = self.serial[rows.idx] == rows.serial
        values = np.asarray(priorities, np.float64)[keep]
        self.tree.update(rows.idx[keep], values)
        if values.size:
            self.max_priority = max(self.max_priority, float(values.max()))
        return int(keep.sum())

    def sample_recent(self, n: int, window: int, rng: np.random.Generator) -> Transitions:
        """n rows drawn uniformly from the last `window` written (0 or more than replay holds:
        from all of it)."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay")
        w = min(window, self.size) if window > 0 else self.size
        return self.gather((self.pos - 1 - rng.integers(0, w, size=n)) % self.capacity)

    def gather(self, idx: np.ndarray) -> Transitions:
        return select(self.store, idx)

    def sample(self, n: int, rng: np.random.Generator) -> Transitions:
        return self.gather(self.sample_indices(n, rng))

    # Save/restore as a plain .npz (no pickle).
    def save(self, path: Path) -> None:
        arrays = {key: a[: self.size] for key, a in self._arrays(self.store)}
        arrays["meta"] = np.array([self.pos, self.size, self.added, self.capacity], np.int64)
        if self.tree is not None:
            arrays["priority"] = self.tree.get(np.arange(self.size))
            arrays["serial"] = self.serial[: self.size]
            arrays["max_priority"] = np.array([self.max_priority])
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, **arrays)  # type: ignore[arg-type]
        tmp.replace(path)  # like the checkpoint: never a half-written file under the real name

    def load(self, path: Path) -> None:
        with np.load(path, allow_pickle=False) as data:
            pos, size, added, capacity = (int(x) for x in data["meta"])
            if capacity != self.capacity:
                raise ValueError(
                    f"replay capacity {capacity} in {path} != configured {self.capacity}"
                )
            for key, f, dst in self._fields(self.store):
                if key in data:
                    dst[:size] = data[key]
                elif f.default is not None:  # a file from before the field existed
                    dst[:size] = f.default
                else:
                    raise ValueError(f"{path}: no {key!r} array: not a replay of this run")
            if self.tree is not None:
                self._load_priorities(data, size)
        self.pos, self.size, self.added = pos, size, added

    def _load_priorities(self, data: Any, size: int) -> None:
        """The saved priorities; a file saved without them (uniform replay) gives every row
        the starting p_max, as new rows get."""
        self.tree = SumTree(self.capacity)
        self.serial[:] = -1
        if "priority" in data:
            self.max_priority = float(data["max_priority"][0])
            self.tree.update(np.arange(size), data["priority"])
            self.serial[:size] = data["serial"]
        else:
            self.max_priority = 1.0
            self.tree.update(np.arange(size), self.max_priority)
