"""The acting half of the maddpg, ddpg and matd3 kinds: a worker's decentralised actors."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from torch import nn

from marl_zenoh import exploration
from marl_zenoh.algorithms.base import TeamPolicy, settings, stored
from marl_zenoh.algorithms.maddpg.settings import MADDPGConfig
from marl_zenoh.config import ConfigError
from marl_zenoh.networks import ArrayForward, actor_action_np, as_actors, make_actors
from marl_zenoh.roster import Team
from marl_zenoh.specs import EnvSpec


class DeterministicActors(TeamPolicy):
    """The decentralised actors mu_i(o_i) of a maddpg, ddpg or matd3 team, acting: the relaxed
    samples of the losses (the paper's exploration), or OU or Gaussian noise on the
    deterministic action, or without exploration the deterministic softmax or sigmoid.

    With an ensemble (algo.ensemble = K) each member holds K actors and each env row acts with
    one of them: drawn uniformly when the rows are first seen and again for a row whose episode
    ended (episodes_ended), so constant over an episode; recorded() says which, for the
    transitions. Evaluation without episodes_ended draws once per env, i.e. per episode on
    evaluate()'s one episode per env; fix_sub_policy(k) plays sub-policy k only."""

    def __init__(self, spec: EnvSpec, team: Team, seed: int):
        super().__init__(spec, team, seed)
        algo = self.cfg = settings(team, MADDPGConfig)
        self.temperature = algo.temperature
        self.process = algo.exploration or "relaxed"
        if self.process in ("epsilon", "boltzmann", "parameter"):
            raise ConfigError(f"team {team.name}: kind {team.kind} explores with relaxed, ou or "
                              f"gaussian noise; {self.process} exploration is dqn's")  # fmt: skip
        arch = {"layer_norm": algo.layer_norm, "obs_norm": algo.obs_norm}
        groups = [[i] for i in team.members]  # acting needs no sharing: one actor per member
        straight = algo.discrete_relaxation == "straight_through"
        self.actors = make_actors(spec, algo.hidden, algo.box_head, groups, straight, **arch)
        self.actors.requires_grad_(False)
        self.networks = self.actors
        self.heads = as_actors(self.actors)  # the same modules, typed; weights load in place
        self.sample_rng = np.random.default_rng([seed, 2])  # the relaxed samples' draws
        self.ou: list[exploration.OrnsteinUhlenbeck] = []
        self.ensemble = algo.ensemble
        self.sub_heads = [self.heads]  # [k][p]: member p's sub-policy k
        if self.ensemble > 1:
            more = [make_actors(spec, algo.hidden, algo.box_head, groups, straight, **arch)
                    .requires_grad_(False) for _ in range(1, self.ensemble)]  # fmt: skip
            lists = [self.actors, *more]
            # Per member all K actors, as the learner's policy_arrays sends them.
            self.networks = nn.ModuleList(
                nn.ModuleList(actors[p] for actors in lists) for p in range(len(self.agents))
            )
            self.sub_heads = [as_actors(actors) for actors in lists]
        # Acting runs the actors in numpy (ArrayForward); the torch modules hold the weights.
        self.numpy_nets = [[ArrayForward(h) for h in heads] for heads in self.sub_heads]
        self.index: np.ndarray | None = None  # [rows, members]: each row's sub-policies
        self.fixed: int | None = None
        self.index_rng = np.random.default_rng([seed, 1])  # not self.rng: noise draws stay

    def _draw(self, rows: int) -> np.ndarray:
        shape = (rows, len(self.agents))
        if self.fixed is not None:
            return np.full(shape, self.fixed, np.int64)
        return self.index_rng.integers(0, self.ensemble, shape)

    def episodes_ended(self, envs: np.ndarray) -> None:
        for process in self.ou:
            process.reset(envs)
        if self.index is not None and len(self.index) == len(envs) and envs.any():
            self.index[envs] = self._draw(int(envs.sum()))

    def recorded(self) -> dict[str, list[np.ndarray]]:
        if self.ensemble == 1 or self.index is None:
            return {}
        return {
            "policy_index": [self.index[:, p].astype(np.uint8) for p in range(len(self.agents))]
        }

    def choose(self, index: Sequence[np.ndarray]) -> None:
        if self.ensemble > 1:
            chosen = np.stack([np.asarray(i, np.int64) for i in index], axis=1)
            self.index = np.where(chosen < self.ensemble, chosen, 0)  # a forged one: 0

    def fix_sub_policy(self, k: int | None) -> None:
        if self.ensemble > 1:
            if k is not None and not 0 <= k < self.ensemble:
                raise ConfigError(f"team {self.team.name} has sub-policies 0..{self.ensemble - 1}, "
                                  f"not {k}")  # fmt: skip
            self.fixed, self.index = k, None

    def exploration(self) -> dict[str, float]:
        if self.process in ("ou", "gaussian"):
            return {"sigma": exploration.sigma(self.cfg, self.env_steps)}
        return {"temperature": self.temperature}

    def act(self, obs: Sequence[np.ndarray], explore: bool) -> list[np.ndarray]:
        """Stored actions [K, act_dim_i]: soft samples at the temperature, or the deterministic
        softmax(logits) or sigmoid(logits) with noise added, or without exploration as is."""
        out = []
        relaxed = explore and self.process == "relaxed"
        if self.ensemble > 1 and obs and (self.index is None or len(self.index) != len(obs[0])):
            self.index = self._draw(len(obs[0]))  # new rows: each draws its sub-policies
        temperature = self.temperature if relaxed else None
        for p, o in enumerate(obs):
            if self.ensemble == 1:
                a = self._head_act(0, p, o, temperature)
            else:
                a = self._ensemble_act(p, o, temperature)
            if explore and not relaxed:
                a = exploration.noisy(a, self._noise(p, a.shape))
            out.append(stored(self.agents[p], a))
        return out

    def _head_act(self, k: int, member: int, obs: np.ndarray, temperature: float | None
                  ) -> np.ndarray:  # fmt: skip
        """Sub-policy k of the member acting on these rows."""
        logits = self.numpy_nets[k][member](obs)
        actor = self.sub_heads[k][member]
        return actor_action_np(actor, logits, temperature, self.sample_rng).astype(np.float32)

    def _ensemble_act(self, member: int, obs: np.ndarray, temperature: float | None) -> np.ndarray:
        """Each row's action from the sub-policy it acts with."""
        assert self.index is not None
        index = self.index[:, member]
        out = np.empty((len(obs), self.agents[member].act_dim), np.float32)
        for k in np.unique(index):
            rows = index == k
            out[rows] = self._head_act(int(k), member, obs[rows], temperature)
        return out

    def _noise(self, member: int, shape: tuple[int, ...]) -> np.ndarray:
        scale = exploration.sigma(self.cfg, self.env_steps)
        if self.process == "gaussian":
            return (scale * self.rng.standard_normal(shape)).astype(np.float32)
        if len(self.ou) != len(self.heads) or self.ou[member].x.shape != shape:
            self.ou = [
                exploration.OrnsteinUhlenbeck(shape[0], a.act_dim, self.cfg.ou_theta,
                                              self.cfg.ou_mu, self.rng)
                for a in self.agents
            ]  # fmt: skip
        return self.ou[member].sample(scale)
