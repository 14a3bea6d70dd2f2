"""The seam between the processes and the kinds of agents.

A worker needs, per team, a TeamPolicy: act on a batch of its members' observations (explore
or not), load new parameters, say whether it trains. The learner needs, per team, a
TeamLearner: its members' next actions a' for every centralised critic's target, its current
actions for the others' actor losses, an update from a joint batch, its state for checkpoints,
and the parameters its workers' policies load. Every kind implements both and registers them
in `registry.py`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, NamedTuple, Protocol, TypeVar, runtime_checkable

import numpy as np
import torch

from marl_zenoh.algorithms import registry
from marl_zenoh.config import AlgoConfig, ConfigError
from marl_zenoh.replay import FIELDS, Transitions
from marl_zenoh.roster import Team
from marl_zenoh.specs import AgentSpec, EnvSpec


class Batch(NamedTuple):
    """A sampled joint batch as tensors; the agent axis is the tuple index (spec order)."""

    obs: tuple[torch.Tensor, ...]
    act: tuple[torch.Tensor, ...]
    rew: tuple[torch.Tensor, ...]
    next_obs: tuple[torch.Tensor, ...]
    term: tuple[torch.Tensor, ...]  # float 0/1
    steps: torch.Tensor  # float: env steps each transition spans (n-step returns)
    policy_index: tuple[torch.Tensor, ...]  # int64: the sub-policy that acted (algo.ensemble)
    logp: tuple[torch.Tensor, ...]  # log-probability of the action (on-policy kinds)
    next_policy: dict[int, Callable[[], torch.Tensor]]
    """What the learner knows of agent k's policy at next_obs, for the quality metrics of the
    other teams' inferred policies (algo.infer_policies): the probabilities of a categorical
    policy, the action of a deterministic Box one. Each team's next_actions fills its members'
    (joint_update asks every team's before any update); evaluated only when read."""
    recent: Batch | None = None
    """The latest transitions, where a team infers the others' policies (algo.infer_window):
    what the approximations learn from."""
    weights: torch.Tensor | None = None
    """replay.prioritized: each joint transition's importance weight [B], by which its rows'
    critic (or Q) loss terms are weighed; and a kind that reports TD errors sets its
    TeamLearner.td_error in the update. None: uniform replay, every weight 1 (the plain mean,
    computed as before)."""


BATCH_FIELDS = tuple(f for f in FIELDS if f.tensor is not None)
"""The schema's fields a Batch holds, in its order, each as the dtype its Field names."""
assert tuple(f.name for f in BATCH_FIELDS) == Batch._fields[: len(BATCH_FIELDS)], (
    "Batch must hold FIELDS' tensor fields first, in their order"
)


def to_batch(t: Transitions, device: torch.device) -> Batch:
    values: dict[str, Any] = {}
    for f in BATCH_FIELDS:
        dtype = getattr(torch, str(f.tensor))
        column = getattr(t, f.name)
        if f.per_agent:
            values[f.name] = tuple(torch.as_tensor(a, device=device, dtype=dtype) for a in column)
        else:
            values[f.name] = torch.as_tensor(column, device=device, dtype=dtype)
    return Batch(**values, next_policy={})


def select_rows(batch: Batch, rows: torch.Tensor) -> Batch:
    """The batch's transitions at `rows` (indices), every agent's."""
    values: dict[str, Any] = {}
    for f in BATCH_FIELDS:
        column = getattr(batch, f.name)
        values[f.name] = tuple(x[rows] for x in column) if f.per_agent else column[rows]
    weights = None if batch.weights is None else batch.weights[rows]
    return Batch(**values, next_policy={}, weights=weights)


Params = list[dict[str, np.ndarray]]
"""A team's network parameters as float32 arrays, one dict per member: what workers load."""

CurrentActions = Callable[[], Sequence[torch.Tensor]]
"""Every agent's action from its team's current policy on the batch's observations, without
gradient: computed once per update, on the first call."""


def one_hot(agent: AgentSpec, probs: np.ndarray) -> np.ndarray:
    """The stored form of a categorical choice: argmax of each segment, one-hot."""
    out = np.zeros_like(probs, dtype=np.float32)
    start = 0
    for n in agent.segments:
        pick = np.argmax(probs[:, start : start + n], axis=-1)
        out[np.arange(len(probs)), start + pick] = 1.0
        start += n
    return out


def stored(agent: AgentSpec, soft: np.ndarray) -> np.ndarray:
    """What replay stores for a soft action: a Box action as is, a categorical one as the
    one-hot of what is executed (the argmax of a Gumbel-perturbed softmax is an exact sample)."""
    return one_hot(agent, soft) if agent.discrete else soft.astype(np.float32, copy=False)


def uniform_actions(agent: AgentSpec, n: int, rng: np.random.Generator) -> np.ndarray:
    """n uniformly random actions of the agent's space, stored form."""
    if not agent.discrete:
        return rng.random((n, agent.act_dim), dtype=np.float32)
    out = np.zeros((n, agent.act_dim), np.float32)
    start = 0
    for size in agent.segments:
        out[np.arange(n), start + rng.integers(0, size, n)] = 1.0
        start += size
    return out


Settings = TypeVar("Settings", bound=AlgoConfig)


def settings(team: Team, cls: type[Settings]) -> Settings:
    """The team's settings as its kind's settings class (registry.Kind.config)."""
    if not isinstance(team.algo, cls):
        raise TypeError(
            f"team {team.name}: settings {type(team.algo).__name__}, not {cls.__name__}"
        )
    return team.algo


def data_of(team: Team) -> str:
    """Where a team learns from: "replay" or "rollout" (its kind's registry.Kind.data, unless
    its settings choose: the table kinds' learn_from), "" for a team that does not train."""
    if not team.trainable:
        return ""
    return str(getattr(team.algo, "learn_from", "") or registry.get(team.kind).data)


def check_options(team: Team) -> None:
    """algo.ensemble and algo.infer_policies only for the kinds that support them (their
    registry entry): a one-line ConfigError otherwise. The kinds that never train ignore
    [algo], not their own roster entry."""
    if team.trainable:
        ensemble, infer = team.algo.ensemble, team.algo.infer_policies
    else:
        own = team.config.algo
        ensemble, infer = own.get("ensemble", 1), own.get("infer_policies", False)
    where = f"team {team.name} (kind {team.kind})"
    hint = "set it in the [roster.<team>] entries of the kinds that have it"
    for option, on in (("ensemble", ensemble != 1), ("infer_policies", infer)):
        if on and option not in registry.get(team.kind).options:
            able = ", ".join(k.name for k in registry.kinds() if option in k.options)
            why = " (its critic sees only its own agent)" if team.kind == "ddpg" else ""
            raise ConfigError(f"{where}: algo.{option} is for {able}{why}; {hint}")


class TeamPolicy(ABC):
    """Acting for one team, on workers, the evaluator and (for the kinds that do not train)
    the learner."""

    trainable: ClassVar[bool] = True

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        check_options(team)
        self.spec = spec
        self.team = team
        self.agents = [spec.agents[i] for i in team.members]
        self.rng = np.random.default_rng(seed)
        # A seed every worker of the run shares (JointPolicy's run_seed): for noise that must
        # be the same on all of them. By default this policy's own.
        self.shared_seed = seed

    @abstractmethod
    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        """Stored-form actions [K, act_dim] for each member from its observations [K, obs_dim]."""

    networks: torch.nn.ModuleList | None = None
    """A trainable kind's acting networks, one per member: what `load` fills."""
    env_steps = 0
    """The run's global env step, as last set."""

    def shapes(self) -> list[dict[str, tuple[int, ...]]]:
        """The parameters `load` takes, per member (nothing for kinds that do not train)."""
        return [] if self.networks is None else shapes_of(list(self.networks))

    def load(self, params: Params) -> None:
        if self.networks is None:
            raise TypeError(f"kind {self.team.kind} loads no weights")
        load_arrays(list(self.networks), params)

    def episodes_ended(self, envs: np.ndarray) -> None:  # noqa: B027 (a hook)
        """The envs (a boolean mask) whose episode just ended: per-episode noise restarts."""

    def set_progress(self, env_steps: int) -> None:
        """The run's global env step, for exploration schedules."""
        self.env_steps = env_steps

    def exploration(self) -> dict[str, float]:
        """The exploration schedule's current values, for metrics."""
        return {}

    def recorded(self) -> dict[str, list[np.ndarray]]:
        """What the last `act` recorded beside the actions, per extra field the kind declares
        (registry.Kind.extras), one array of rows per member: e.g. "policy_index", the
        sub-policy each row acted with. Nothing by default."""
        return {}

    def substituted(  # noqa: B027 (a hook)
        self,
        obs: Sequence[np.ndarray],
        chosen: Sequence[np.ndarray],
        taken: Sequence[np.ndarray],
        rows: np.ndarray,
    ) -> None:
        """The last `act` chose `chosen` and the env takes `taken` instead in `rows` (a boolean
        mask over envs; algo.expert's actions, stored form, per member): a kind whose recorded
        extras or own counts follow the action makes them follow the one taken (ppo's logp,
        the table kinds' ucb1 counts). Nothing by default: what the other kinds record (the
        sub-policy that acted) holds for any action."""


@runtime_checkable
class SubPolicies(Protocol):
    """A policy of K sub-policies per member (policy ensembles, algo.ensemble)."""

    def choose(self, index: Sequence[np.ndarray]) -> None:
        """Act with these sub-policies (per member, one per row) until the rows change: the
        learner asks a frozen ensemble for the a' of the sub-policy that acted."""

    def fix_sub_policy(self, k: int | None) -> None:
        """Act with sub-policy k only (None: one drawn per episode, the default)."""


class TeamLearner(ABC):
    """Training for one team in the learner."""

    trainable: ClassVar[bool] = True
    reports_td_error: ClassVar[bool] = False
    """Whether `update`, given a batch with importance weights (Batch.weights), sets td_error:
    what replay.prioritized needs of every team that trains from replay."""
    td_error: torch.Tensor | None = None
    """|TD error| of each joint transition of the last weighted batch [B], detached: the mean
    over the team's critics (each member's, each twin's) of |Q(x, a) - y|."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device):
        check_options(team)
        self.spec = spec
        self.team = team
        self.members = list(team.members)
        self.device = device
        self.updates = 0

    def prepare(self, sample: Transitions) -> None:  # noqa: B027 (a hook)
        """Before the batch is made: schedules and input statistics that follow the data."""

    @abstractmethod
    def next_actions(self, batch: Batch) -> list[torch.Tensor]:
        """a' for each member on batch.next_obs, from the policy other critics' targets use."""

    @abstractmethod
    def current_actions(self, batch: Batch) -> list[torch.Tensor]:
        """Each member's action now on batch.obs, without gradient."""

    def update(
        self, batch: Batch, next_actions: Sequence[torch.Tensor], current: CurrentActions
    ) -> dict[str, float]:
        """One update on the joint batch; next_actions and current() hold every agent's."""
        return {}

    def learn_from(self, t: Transitions, chains: np.ndarray) -> dict[str, float]:
        """An on-policy kind's iteration (registry.Kind.data "rollout") on its rollout queue's
        batch: `chains[r]`, the row after row r in its episode (-1: none)."""
        raise NotImplementedError(f"kind {self.team.kind} trains from replay, not a rollout")

    def policy_arrays(self) -> Params:
        """What this team's workers load (nothing for kinds that do not train)."""
        return []

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:  # noqa: B027 (a hook)
        pass


def adam(params: Any, lr: float) -> torch.optim.Adam:
    """Adam with its fused step (one kernel per parameter tensor, CPU and CUDA): the same
    update as the per-op one, a few percent faster per learner update (docs/speed.md)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def arrays_of(modules: Sequence[torch.nn.Module]) -> Params:
    """Module parameters and buffers as float32 arrays, one dict per module."""
    return [
        {k: v.detach().cpu().numpy().astype(np.float32) for k, v in m.state_dict().items()}
        for m in modules
    ]


def load_arrays(modules: Sequence[torch.nn.Module], params: Params) -> None:
    for module, p in zip(modules, params, strict=True):
        module.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in p.items()})


def shapes_of(modules: Sequence[torch.nn.Module]) -> list[dict[str, tuple[int, ...]]]:
    return [{k: tuple(v.shape) for k, v in m.state_dict().items()} for m in modules]
