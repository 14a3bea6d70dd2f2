"""What the table kinds (qlearning, minimaxq, phc) share: their settings, the state index of a
Discrete or MultiDiscrete observation, the acting half, and a learner that applies each
transition to its tables one row at a time.

A member's state is its observation's index: a Discrete(n) observation's value, a
MultiDiscrete(nvec) one's parts in mixed radix (the first part most significant). Box
observations are refused: a table needs states it can count.

What workers load, per member, is three arrays over (states, actions): `policy`, the
probabilities each state's action is drawn with (greedy for qlearning, ties shared; the maximin
strategy for minimaxq; the hill-climbed policy for phc); `value`, each action's value (its Q
value; for minimaxq its worst case over the opponents' actions); `count`, the transitions
learned from per state and action. They travel on the weights topic like a network's
parameters, versioned and checked the same way.

Acting samples the policy, also without exploration (a mixed strategy is the point of
minimaxq and phc). Exploring, `exploration = "epsilon"` (the default) replaces an action by a
uniformly random one with probability epsilon (`epsilon_start` to `epsilon_final` over
`epsilon_decay_steps` env steps of the run); `"ucb1"` takes the action of largest value +
`ucb_c` sqrt(2 ln N(s) / n(s, a)) (Auer et al., 2002), trying every action of a state once
first, with the learner's counts and those of the worker's own actions since it last loaded
them.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from marl_zenoh import exploration
from marl_zenoh.algorithms.base import (
    Batch,
    CurrentActions,
    Params,
    TeamLearner,
    TeamPolicy,
    settings,
)
from marl_zenoh.config import ConfigError, RolloutConfig, bounded
from marl_zenoh.replay import Transitions
from marl_zenoh.roster import Team
from marl_zenoh.specs import AgentSpec, EnvSpec

MAX_ENTRIES = 1 << 22
"""The most entries a member's table may hold (16 MiB of float32): beyond, a deep kind fits."""


@dataclass(frozen=True)
class TabularConfig(RolloutConfig):
    """config.AlgoConfig, the rollout queue's keys, and the keys every table kind adds. The
    network keys (hidden, actor_lr, critic_lr, tau, grad_clip, lr decay) mean nothing here."""

    exploration: str = bounded("", choices=("", "epsilon", "ucb1"))
    """"epsilon" (the default, also ""): a uniformly random action with probability epsilon;
    "ucb1": the action of largest value + ucb_c sqrt(2 ln N(s) / n(s, a)), untried ones first."""
    ucb_c: float = bounded(1.0, ge=0)
    """exploration = "ucb1": the weight of the exploration bonus."""
    alpha: float = bounded(0.1, gt=0, le=1)
    """The tables' learning rate at the start ..."""
    alpha_final: float = bounded(0.01, gt=0, le=1)
    """... decaying exponentially to this ..."""
    alpha_decay_steps: int = bounded(0, ge=0)
    """... over this many transitions learned from (0: alpha stays constant)."""
    q_init: float = 0.0
    """Every table value at the start (Littman, 1994, starts minimax-Q at 1)."""
    learn_from: str = bounded("rollout", choices=("rollout", "replay"))
    """"rollout" (the default): each transition once, in the order it arrived, rollout_rows
    at a time; "replay": batches of algo.batch_size rows drawn from replay at
    learner.samples_per_insert samples per transition, row by row. In order learned faster at
    equal wall time on soccer and the matrix games (benchmarks/table_data.py)."""
    rollout_rows: int = bounded(256, gt=0)
    """learn_from = "rollout": transitions per learner iteration, each learned from once, in
    the order it arrived; the new tables go out after each iteration."""
    max_lag: int = bounded(8, ge=0)
    """Transitions acted with tables more than this many iterations old are dropped (the
    tables learn off-policy, so this only bounds how far behind a worker may act)."""


def check_table(spec: EnvSpec, team: Team, extra: int = 1) -> None:
    """A one-line ConfigError for what a table kind cannot do: observe a Box, act otherwise
    than in one Discrete space, explore otherwise than by epsilon or ucb1, normalise or share,
    or hold a table of more than MAX_ENTRIES (states x actions x `extra`) entries."""
    algo, kind = team.algo, team.kind
    where = f"team {team.name}: kind {kind}"
    if algo.exploration not in ("", "epsilon", "ucb1"):
        raise ConfigError(
            f"{where} explores by epsilon or ucb1, not algo.exploration = {algo.exploration!r}"
        )
    for key in ("obs_norm", "share_params", "layer_norm"):
        if getattr(algo, key):
            raise ConfigError(f"{where} keeps tables, which have no algo.{key}; leave it false")
    for i in team.members:
        agent = spec.agents[i]
        if not agent.discrete or agent.nvec:
            raise ConfigError(
                f"{where} acts in one Discrete space, {agent.name} acts in "
                f"{agent.space_name}; use dqn for other categorical actions"
            )
        states = state_count(agent)
        if states == 0:
            raise ConfigError(
                f"{where} keeps a table over Discrete or MultiDiscrete observations, and "
                f"{agent.name} observes a Box({agent.obs_dim}), which has no states to count: "
                "use dqn (or another deep kind) for Box observations, or an env that gives "
                "discrete ones"
            )
        entries = states * agent.act_dim * extra
        if entries > MAX_ENTRIES:
            raise ConfigError(
                f"{where}: {agent.name}'s table would hold {entries} entries ({states} states "
                f"x {agent.act_dim} actions" + (f" x {extra}" if extra > 1 else "") + "), more "
                f"than {MAX_ENTRIES}: use dqn for observations this large"
            )


def state_count(agent: AgentSpec) -> int:
    """States of the agent's observation space: Discrete(n) n, MultiDiscrete(nvec) prod(nvec);
    0 for a Box."""
    layout = agent.obs_space or {}
    if "discrete" in layout:
        return int(layout["discrete"])
    if "multidiscrete" in layout:
        return math.prod(int(n) for n in layout["multidiscrete"])
    return 0


def state_index(agent: AgentSpec, obs: np.ndarray) -> np.ndarray:
    """The state of each flattened observation row [K, obs_dim] (one-hot parts): its index in
    mixed radix, the first part most significant; int64 [K]."""
    layout = agent.obs_space or {}
    obs = np.asarray(obs)
    if "discrete" in layout:
        return np.argmax(obs, axis=-1).astype(np.int64)
    index = np.zeros(obs.shape[0], np.int64)
    start = 0
    for n in layout["multidiscrete"]:
        index = index * int(n) + np.argmax(obs[:, start : start + n], axis=-1)
        start += n
    return index


def joint_index(actions: Sequence[np.ndarray]) -> np.ndarray:
    """Several agents' Discrete actions (stored one-hot rows) as one joint action in mixed
    radix, the first agent most significant; int64 [K]."""
    index = np.zeros(len(actions[0]), np.int64)
    for a in actions:
        index = index * a.shape[1] + np.argmax(a, axis=-1)
    return index


def q_step(q: np.ndarray, s: int, a: int, r: float, s2: int, cont: float, alpha: float) -> float:
    """Q-learning's update of Q(s, a), alpha of the way to r + cont * max Q(s2) (cont: the
    discount, 0 where the episode ended); returns the TD error."""
    target = r + (cont * float(q[s2].max()) if cont else 0.0)
    td = target - float(q[s, a])
    q[s, a] += alpha * td
    return td


def greedy_policy(q: np.ndarray) -> np.ndarray:
    """Each row's greedy distribution over the last axis: uniform over its largest values."""
    best = q == q.max(axis=-1, keepdims=True)
    return (best / best.sum(axis=-1, keepdims=True)).astype(np.float32)


def sample(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One draw from each row's distribution [K, A]; int64 [K]."""
    cum = np.cumsum(probs, axis=-1)
    u = rng.random(len(probs))[:, None] * cum[:, -1:]
    return np.minimum((u >= cum).sum(axis=-1), probs.shape[-1] - 1).astype(np.int64)


def one_hot(index: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((len(index), n), np.float32)
    out[np.arange(len(index)), index] = 1.0
    return out


class TablePolicy(TeamPolicy):
    """A table kind acting: each member's action drawn from its policy table at its state, or
    when exploring epsilon-greedily or by UCB1 (see the module's docstring)."""

    @staticmethod
    def check_supported(spec: EnvSpec, team: Team) -> None:
        """The kind's one-line refusals (its module's check_supported, which its learner makes
        too): by default what no table kind can do."""
        check_table(spec, team)

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        self.check_supported(spec, team)
        self.cfg = settings(team, TabularConfig)
        self.tables: list[dict[str, np.ndarray]] = []
        for agent in self.agents:
            shape = (state_count(agent), agent.act_dim)
            self.tables.append(
                {
                    "policy": np.full(shape, 1.0 / agent.act_dim, np.float32),
                    "value": np.full(shape, self.cfg.q_init, np.float32),
                    "count": np.zeros(shape, np.float32),
                }
            )
        # ucb1: this worker's own actions since the counts it last loaded.
        self.local = [np.zeros_like(t["count"]) for t in self.tables]

    def shapes(self) -> list[dict[str, tuple[int, ...]]]:
        return [{k: tuple(v.shape) for k, v in t.items()} for t in self.tables]

    def load(self, params: Params) -> None:
        if len(params) != len(self.tables):
            raise ValueError(
                f"team {self.team.name}: {len(params)} tables for {len(self.tables)} members"
            )
        for table, p in zip(self.tables, params, strict=True):
            for k, v in table.items():
                v[...] = np.asarray(p[k], np.float32).reshape(v.shape)
        for local in self.local:
            local[...] = 0.0

    def exploration(self) -> dict[str, float]:
        if self.cfg.exploration == "ucb1":
            return {"ucb_c": self.cfg.ucb_c}
        return {"epsilon": exploration.epsilon(self.cfg, self.env_steps)}

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        eps = exploration.epsilon(self.cfg, self.env_steps)
        out = []
        for m, (agent, o) in enumerate(zip(self.agents, obs, strict=True)):
            s, table = state_index(agent, o), self.tables[m]
            if explore and self.cfg.exploration == "ucb1":
                a = self._ucb(m, s)
            else:
                a = sample(table["policy"][s], self.rng)
                if explore:
                    random = self.rng.random(len(s)) < eps
                    a[random] = self.rng.integers(0, agent.act_dim, int(random.sum()))
            out.append(one_hot(a, agent.act_dim))
        return out

    def substituted(
        self,
        obs: Sequence[np.ndarray],
        chosen: Sequence[np.ndarray],
        taken: Sequence[np.ndarray],
        rows: np.ndarray,
    ) -> None:
        """ucb1: the worker's own counts hold the action taken (an expert's), as the learner's
        will once it has learned from the transition."""
        if self.cfg.exploration != "ucb1":
            return
        for m, (agent, o, c, t) in enumerate(zip(self.agents, obs, chosen, taken, strict=True)):
            s = state_index(agent, o[rows])
            np.add.at(self.local[m], (s, np.argmax(c[rows], axis=-1)), -1.0)
            np.add.at(self.local[m], (s, np.argmax(t[rows], axis=-1)), 1.0)

    def _ucb(self, m: int, s: np.ndarray) -> np.ndarray:
        n = self.tables[m]["count"][s] + self.local[m][s]
        total = np.maximum(n.sum(axis=-1, keepdims=True), 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):  # untried: inf below
            bonus = self.cfg.ucb_c * np.sqrt(2.0 * np.log(total) / n)
        score = np.where(n > 0, self.tables[m]["value"][s] + bonus, np.inf)
        ties = score == score.max(axis=-1, keepdims=True)
        a = np.argmax(ties * self.rng.random(score.shape), axis=-1)  # a tie broken at random
        np.add.at(self.local[m], (s, a), 1.0)
        return a


class TableLearner(TeamLearner):
    """A table kind's learner: every transition it gets is applied to each member's tables in
    turn, one row at a time, in the order given: as they arrived (from the rollout queue) or
    as sampled (from replay). Subclasses hold the tables and say how a row changes them."""

    reports_td_error = True

    def __init__(self, spec: EnvSpec, team: Team, seed: int, device: torch.device):
        super().__init__(spec, team, seed, device)
        self.cfg = settings(team, TabularConfig)
        self.agents = [spec.agents[i] for i in self.members]
        self.rng = np.random.default_rng(seed)
        self.count = [np.zeros((state_count(a), a.act_dim), np.float64) for a in self.agents]
        self.seen = 0  # transitions learned from, per member

    # -- what a kind defines ---------------------------------------------------------------

    @abstractmethod
    def learn_row(
        self, m: int, s: int, a: int, o: int, r: float, s2: int, cont: float, alpha: float
    ) -> float:
        """Member m learns from one transition: state s, own action a, the opponents' joint
        action o (minimaxq; 0 otherwise), reward r, next state s2, and cont, the discount of
        the bootstrap (0 at a termination). Returns the TD error."""

    @abstractmethod
    def policy_table(self, m: int) -> np.ndarray:
        """Member m's acting policy [states, actions]."""

    @abstractmethod
    def value_table(self, m: int) -> np.ndarray:
        """Member m's value of each action [states, actions]."""

    def opponents(self, act: Sequence[np.ndarray]) -> np.ndarray:
        """The opponents' joint action per row (minimaxq's); zeros for the others."""
        return np.zeros(len(act[0]), np.int64)

    def kind_state(self) -> dict[str, Any]:
        """The kind's own tables, as tensors, for checkpoints."""
        return {}

    def load_kind_state(self, state: dict[str, Any]) -> None:
        pass

    def kind_metrics(self) -> dict[str, float]:
        return {}

    # -- the rows --------------------------------------------------------------------------

    def alpha(self) -> float:
        cfg = self.cfg
        return exploration.exponential(cfg.alpha, cfg.alpha_final, cfg.alpha_decay_steps, self.seen)

    def learn(
        self,
        obs: Sequence[np.ndarray],
        act: Sequence[np.ndarray],
        rew: Sequence[np.ndarray],
        next_obs: Sequence[np.ndarray],
        term: Sequence[np.ndarray],
        steps: np.ndarray,
        weights: np.ndarray | None = None,
    ) -> dict[str, float]:
        """Every row in order, for every member; per-agent arguments in spec order. `weights`
        (prioritized replay): each row's importance weight, scaling alpha for that row; then
        td_error holds each row's |TD error|, the mean over the members."""
        o = self.opponents(act).tolist()
        discount = self.cfg.gamma ** np.asarray(steps, np.float64)
        columns = []
        for i, agent in zip(self.members, self.agents, strict=True):
            cont = discount * (1.0 - np.asarray(term[i], np.float64))
            columns.append(
                (
                    state_index(agent, obs[i]).tolist(),
                    np.argmax(act[i], axis=-1).tolist(),
                    np.asarray(rew[i], np.float64).tolist(),
                    state_index(agent, next_obs[i]).tolist(),
                    cont.tolist(),
                )
            )
        row_td = np.zeros(len(o))
        w = [1.0] * len(o) if weights is None else np.asarray(weights, np.float64).tolist()
        alpha = self.alpha()
        for k in range(len(o)):
            for m, (s, a, r, s2, cont) in enumerate(columns):
                step = alpha * w[k]
                row_td[k] += abs(self.learn_row(m, s[k], a[k], o[k], r[k], s2[k], cont[k], step))
                self.count[m][s[k], a[k]] += 1.0
            self.seen += 1
            if self.cfg.alpha_decay_steps:
                alpha = self.alpha()
        self.updates += 1
        rows = max(len(o) * len(columns), 1)
        td_abs = float(row_td.sum())
        if weights is not None:
            self.td_error = torch.as_tensor(row_td / max(len(columns), 1), dtype=torch.float32)
        visited = sum(int((c.sum(axis=-1) > 0).sum()) for c in self.count)
        return {
            "td_abs": td_abs / rows,
            "alpha": alpha,
            "states_visited": float(visited),
            **self.kind_metrics(),
        }

    def learn_from(self, t: Transitions, chains: np.ndarray) -> dict[str, float]:
        """A rollout queue's batch: each transition once, in the order it arrived."""
        return self.learn(t.obs, t.act, t.rew, t.next_obs, t.term, t.steps)

    def update(
        self, batch: Batch, next_actions: Sequence[torch.Tensor], current: CurrentActions
    ) -> dict[str, float]:
        """A replay batch, row by row in the order sampled."""

        def arrays(column: Sequence[torch.Tensor]) -> list[np.ndarray]:
            return [c.detach().cpu().float().numpy() for c in column]

        return self.learn(
            arrays(batch.obs),
            arrays(batch.act),
            arrays(batch.rew),
            arrays(batch.next_obs),
            arrays(batch.term),
            batch.steps.detach().cpu().numpy(),
            None if batch.weights is None else batch.weights.detach().cpu().numpy(),
        )

    # -- what others ask -------------------------------------------------------------------

    def _draw(self, obs: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        out = []
        for m, (i, agent) in enumerate(zip(self.members, self.agents, strict=True)):
            s = state_index(agent, obs[i].detach().cpu().numpy())
            a = sample(self.policy_table(m)[s], self.rng)
            out.append(torch.as_tensor(one_hot(a, agent.act_dim), device=self.device))
        return out

    def next_actions(self, batch: Batch) -> list[torch.Tensor]:
        """A draw from each member's policy at o' (greedy for qlearning)."""
        return self._draw(batch.next_obs)

    def current_actions(self, batch: Batch) -> list[torch.Tensor]:
        return self._draw(batch.obs)

    def policy_arrays(self) -> Params:
        return [
            {
                "policy": self.policy_table(m).astype(np.float32),
                "value": self.value_table(m).astype(np.float32),
                "count": self.count[m].astype(np.float32),
            }
            for m in range(len(self.members))
        ]

    def state_dict(self) -> dict[str, Any]:
        return {
            "count": [torch.from_numpy(c.copy()) for c in self.count],
            "seen": self.seen,
            "updates": self.updates,
            "rng": self.rng.bit_generator.state,
            **self.kind_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        counts = [c.numpy() for c in state["count"]]
        check_shapes("count", counts, self.count)
        self.count = [c.astype(np.float64) for c in counts]
        self.seen, self.updates = int(state["seen"]), int(state["updates"])
        self.rng.bit_generator.state = state["rng"]
        self.load_kind_state(state)


def check_shapes(name: str, saved: Sequence[np.ndarray], here: Sequence[np.ndarray]) -> None:
    """A ValueError naming the table whose saved shape differs from this run's."""
    if len(saved) != len(here):
        raise ValueError(f"{name}: {len(saved)} members saved, {len(here)} here")
    for m, (a, b) in enumerate(zip(saved, here, strict=True)):
        if tuple(a.shape) != tuple(b.shape):
            raise ValueError(f"{name}[{m}] has shape {tuple(a.shape)}, here {tuple(b.shape)}")


def tensors(tables: Sequence[np.ndarray]) -> list[torch.Tensor]:
    return [torch.from_numpy(np.array(t, copy=True)) for t in tables]


def arrays_from(
    name: str, saved: Sequence[torch.Tensor], here: Sequence[np.ndarray], dtype: Any = np.float64
) -> list[np.ndarray]:
    """Saved tables as arrays shaped like this run's (a ValueError otherwise)."""
    out = [t.numpy().astype(dtype) for t in saved]
    check_shapes(name, out, here)
    return out
