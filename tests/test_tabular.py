"""The table kinds (qlearning, minimaxq, phc) and the games shipped for them (marl_zenoh.envs):
each kind learns something checkable in a few thousand steps in-process, its tables travel as
parameters and checkpoints, what it cannot do is refused in one line, and the games follow
their rules and PettingZoo's parallel API."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test

from marl_zenoh import (
    DQN,
    MARL,
    PHC,
    ConfigError,
    Frozen,
    MinimaxQ,
    QLearning,
    Random,
    Scripted,
    config,
)
from marl_zenoh.algorithms import minimaxq, tabular
from marl_zenoh.algorithms.kinds import learner_for, policy_for
from marl_zenoh.envs import matrix, soccer, zero_sum_sides
from marl_zenoh.roster import resolve
from marl_zenoh.specs import AgentSpec, EnvSpec, env_spec, flatten_obs
from tests.helpers import ROOT, marl

MP = "marl_zenoh.envs.matrix:matching_pennies"
RPS = "marl_zenoh.envs.matrix:rock_paper_scissors"
PD = "marl_zenoh.envs.matrix:prisoners_dilemma"
SOCCER = "marl_zenoh.envs.soccer:parallel_env"
GAMES = ("soccer", "matching_pennies", "rock_paper_scissors", "prisoners_dilemma")
TABLE_CONFIGS = sorted(p for g in GAMES for p in (ROOT / "configs").glob(f"{g}_*.toml"))


def built(
    env: str, roster: dict[str, Any], options: dict[str, Any] | None = None, **algo: Any
) -> tuple[EnvSpec, list[Any]]:
    """The spec and teams of a run on `env` with this roster."""
    table = {"name": env, "options": options or {}}
    cfg = config.from_dict({"env": table, "roster": roster, "algo": algo})
    spec = env_spec(cfg.env)
    return spec, resolve(cfg, spec)


def learner_of(env: str, roster: dict[str, Any], **algo: Any) -> Any:
    """The learner of the roster's first team."""
    spec, teams = built(env, roster, **algo)
    return learner_for(spec, teams[0], 0, torch.device("cpu"))


def always_heads(obs: np.ndarray) -> int:
    return 0


def one_hot_rows(index: list[int], n: int) -> np.ndarray:
    return np.eye(n, dtype=np.float32)[index]


def last_policy(run: MARL, team: str) -> np.ndarray:
    return run.run.core.policy_arrays()[team][0]["policy"]


# -- the maximin solver ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "game, strategy",
    [("matching_pennies", [0.5, 0.5]), ("rock_paper_scissors", [1 / 3, 1 / 3, 1 / 3])],
)
def test_maximin_of_the_zero_sum_games_is_their_mixed_equilibrium(game, strategy) -> None:
    payoff = matrix.GAMES[game][1][:, :, 0]
    pi, value, lp = minimaxq.maximin(payoff)
    assert lp and value == pytest.approx(0.0, abs=1e-8)
    np.testing.assert_allclose(pi, strategy, atol=1e-8)
    np.testing.assert_allclose(matrix.EQUILIBRIA[game][0], strategy)


def test_maximin_of_a_saddle_point_is_pure_and_needs_no_program() -> None:
    pi, value, lp = minimaxq.maximin(np.array([[3.0, 2.0], [1.0, 0.0]]))
    assert not lp and value == 2.0 and pi.tolist() == [1.0, 0.0]
    # An unvisited state (all values equal) gives the uniform policy.
    pi, value, lp = minimaxq.maximin(np.ones((5, 5)))
    assert not lp and value == 1.0 and np.allclose(pi, 0.2)


def brute_force_maximin(payoff: np.ndarray, steps: int = 60) -> float:
    """max over a grid of the simplex of min_o pi . payoff[:, o]."""
    rows = payoff.shape[0]
    best = -np.inf
    for parts in itertools.product(range(steps + 1), repeat=rows - 1):
        if sum(parts) > steps:
            continue
        pi = np.array([*parts, steps - sum(parts)], np.float64) / steps
        best = max(best, float((pi @ payoff).min()))
    return best


@pytest.mark.parametrize("seed", range(8))
def test_the_linear_program_matches_a_brute_force_search_and_its_dual(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows, cols = int(rng.integers(2, 4)), int(rng.integers(2, 6))
    payoff = rng.normal(size=(rows, cols))
    pi, value, _ = minimaxq.maximin(payoff)
    assert pi.min() >= 0 and pi.sum() == pytest.approx(1.0)
    assert float((pi @ payoff).min()) == pytest.approx(value, abs=1e-7)  # pi secures the value
    grid = brute_force_maximin(payoff)
    assert grid <= value + 1e-7  # no strategy on the grid does better ...
    assert grid >= value - 0.1  # ... and the grid's best is close (its spacing is 1/60)
    # The column player's own maximin of the negated game has the opposite value (minimax).
    _, column_value, _ = minimaxq.maximin(-payoff.T)
    assert column_value == pytest.approx(-value, abs=1e-7)


# -- each kind learns ----------------------------------------------------------------------------


def test_qlearning_defects_in_the_prisoners_dilemma() -> None:
    agents = {"player_0": QLearning(), "player_1": QLearning()}
    with MARL(matrix.prisoners_dilemma, agents=agents, seed=0) as run:
        run.learn(4000, progress=False)
        for team in ("player_0", "player_1"):
            assert last_policy(run, team).tolist() == [[0.0, 1.0]]  # defect, the dominant action
        values = run.run.core.policy_arrays()["player_0"][0]["value"][0]
        assert values[1] > values[0]


@pytest.mark.parametrize(
    "env, size", [(matrix.matching_pennies, 2), (matrix.rock_paper_scissors, 3)]
)
def test_minimaxq_self_play_plays_the_mixed_equilibrium(env, size) -> None:
    """Each round its own game (gamma 0): Q(s, a, o) learns the payoffs, whose maximin is the
    equilibrium."""
    agents = {"player_0": MinimaxQ(alpha=0.05), "player_1": MinimaxQ(alpha=0.05)}
    with MARL(env, agents=agents, seed=1, algo={"gamma": 0.0}) as run:
        run.learn(3000, progress=False)
        for team in ("player_0", "player_1"):
            np.testing.assert_allclose(last_policy(run, team)[0], 1 / size, atol=0.1)
        learner = run.run.core.learners[0]
        assert learner.kind_metrics()["lp_solves"] > 0
        assert abs(learner.values(0)[0]) < 0.2  # V: the game's value, 0


def test_minimaxq_against_a_fixed_pure_opponent_still_plays_maximin() -> None:
    """Minimax-Q assumes the worst of its opponent: against one who always plays heads, its
    policy stays the equilibrium's (a best response would be all heads)."""
    agents = {"player_0": MinimaxQ(), "player_1": always_heads}
    with MARL(matrix.matching_pennies, agents=agents, seed=0, algo={"gamma": 0.5}) as run:
        run.learn(3000, progress=False)
        # Only o = heads was ever seen: Q(., tails) stays at q_init, and the maximin of that
        # matrix hedges between heads (wins against heads) and tails (safe at 0 elsewhere).
        q = run.run.core.learners[0].q[0][0]
        assert q[0, 0] > 0.5 and q[1, 0] < -0.5
        assert (q[:, 1] == 0).all()


def test_wolf_phcs_average_policy_in_self_play_is_the_equilibrium_of_matching_pennies() -> None:
    agents = {"player_0": PHC(wolf=True), "player_1": PHC(wolf=True)}
    with MARL(matrix.matching_pennies, agents=agents, seed=0, algo={"gamma": 0.0}) as run:
        run.learn(20_000, progress=False)
        learner = run.run.core.learners[0]
        assert np.abs(learner.average_policy(0)[0] - 0.5).sum() < 0.1
        assert 0 < learner.kind_metrics()["winning"] < 1


def phc_learner(**settings: Any) -> Any:
    roster = {"a": {"agents": ["player_0"], "kind": "phc", **settings},
              "b": {"agents": ["player_1"], "kind": "random"}}  # fmt: skip
    return learner_of(MP, roster)


def test_wolf_steps_small_when_winning_and_large_when_losing() -> None:
    learner = phc_learner(wolf=True, delta_win=0.01, delta_lose=0.04)
    learner.q[0][0] = [1.0, 0.0]  # heads is greedy
    learner.pi[0][0] = [0.8, 0.2]
    learner.avg[0][0] = [0.5, 0.5]  # with pi better than the average: winning
    learner.visits[0][0] = 1e9  # the average stays put
    learner.climb(0, 0)
    np.testing.assert_allclose(learner.pi[0][0], [0.81, 0.19])
    learner.pi[0][0] = [0.2, 0.8]  # worse than the average: losing
    learner.climb(0, 0)
    np.testing.assert_allclose(learner.pi[0][0], [0.24, 0.76])
    assert (learner.won, learner.climbs) == (1, 2)
    plain = phc_learner(delta_win=0.01)
    plain.q[0][0] = [1.0, 0.0]
    plain.pi[0][0] = [0.2, 0.8]
    plain.climb(0, 0)
    np.testing.assert_allclose(plain.pi[0][0], [0.21, 0.79])
    # A step never takes more than an action has.
    plain.pi[0][0] = [0.995, 0.005]
    plain.climb(0, 0)
    np.testing.assert_allclose(plain.pi[0][0], [1.0, 0.0])
    # delta_decay_steps = c: the steps shrink as c / (c + t) over the transitions learned.
    decaying = phc_learner(delta_win=0.01, delta_decay_steps=100)
    decaying.q[0][0] = [1.0, 0.0]
    decaying.pi[0][0] = [0.2, 0.8]
    decaying.seen = 300
    decaying.climb(0, 0)
    np.testing.assert_allclose(decaying.pi[0][0], [0.2025, 0.7975])


def test_wolf_needs_a_losing_step_larger_than_the_winning_one() -> None:
    with pytest.raises(ConfigError, match=r"delta_lose .* must exceed delta_win") as e:
        phc_learner(wolf=True, delta_win=0.05, delta_lose=0.01)
    assert "\n" not in str(e.value)


def test_ucb1_tries_every_action_once_then_the_best() -> None:
    spec, teams = built(RPS, {"a": {"agents": ["player_0"], "kind": "qlearning",
                                    "exploration": "ucb1", "ucb_c": 0.1},
                              "b": {"agents": ["player_1"], "kind": "random"}})  # fmt: skip
    policy = policy_for(spec, teams[0], 0)
    obs = [np.ones((1, 1), np.float32)]
    first = [int(np.argmax(policy.act(obs, explore=True)[0])) for _ in range(3)]
    assert sorted(first) == [0, 1, 2]
    policy.load([{"policy": np.full((1, 3), 1 / 3), "value": np.array([[0.0, 1.0, 0.0]]),
                  "count": np.full((1, 3), 10.0)}])  # fmt: skip
    picks = [int(np.argmax(policy.act(obs, explore=True)[0])) for _ in range(20)]
    assert picks.count(1) >= 18


def test_a_table_kind_plays_beside_a_deep_kind() -> None:
    agents = {"player_0": QLearning(), "player_1": DQN(hidden=16)}
    with MARL(matrix.prisoners_dilemma, agents=agents, seed=0, algo={"batch_size": 32},
              learner={"learning_starts": 200}) as run:  # fmt: skip
        run.learn(1500, progress=False)
        assert run.run.core.learners[0].seen > 1000
        assert run.run.core.learners[1].updates > 0
        assert last_policy(run, "player_0").tolist() == [[0.0, 1.0]]


# -- what a table cannot do ----------------------------------------------------------------------


def test_a_box_observation_is_refused_in_one_line() -> None:
    import mpe2.simple_spread_v3 as ss

    with pytest.raises(ConfigError) as e:
        MARL(ss.parallel_env(continuous_actions=False), agents={"agent_*": QLearning()})
    message = str(e.value)
    assert "\n" not in message
    assert "observes a Box(18)" in message and "use dqn" in message


def test_minimaxq_is_refused_on_a_game_that_is_not_zero_sum_in_one_line() -> None:
    with pytest.raises(ConfigError) as e:
        MARL(matrix.prisoners_dilemma, agents={"player_0": MinimaxQ(), "player_1": Random()})
    message = str(e.value)
    assert "\n" not in message
    assert "two-sided zero-sum" in message and "use qlearning or phc" in message


def test_minimaxq_members_must_be_on_one_side() -> None:
    with pytest.raises(ConfigError, match="not all on one side") as e:
        learner_of(SOCCER, {"both": {"agents": ["team1_0", "team2_0"], "kind": "minimaxq"}})
    assert "\n" not in str(e.value)


def test_a_table_too_large_is_refused() -> None:
    two_a_side = {"nb_pl_team1": 2, "nb_pl_team2": 2}
    roster = {"t1": {"agents": "team1_*", "kind": "qlearning"},
              "t2": {"agents": "team2_*", "kind": "minimaxq"}}  # fmt: skip
    with pytest.raises(ConfigError, match=r"team t2.*more than") as e:
        spec, teams = built(SOCCER, roster, two_a_side)
        policy_for(spec, teams[0], 0)  # qlearning's 640000 x 5 entries fit ...
        policy_for(spec, teams[1], 0)  # ... minimaxq's 640000 x 5 x 25 do not
    assert "\n" not in str(e.value)


def test_a_multidiscrete_observation_is_indexed_in_mixed_radix() -> None:
    agent = AgentSpec("a", 3 + 4 + 2, 2, True, obs_space={"multidiscrete": [3, 4, 2]})
    rows = [
        flatten_obs(agent, np.array(o)) for o in itertools.product(range(3), range(4), range(2))
    ]
    index = tabular.state_index(agent, np.stack(rows))
    assert index.tolist() == list(range(24))  # (2, 1, 0) -> 2 * 8 + 1 * 2 + 0, ...
    assert tabular.state_count(agent) == 24
    assert tabular.state_index(agent, flatten_obs(agent, np.array([2, 1, 0]))[None]).tolist() == [
        18
    ]
    discrete = AgentSpec("d", 7, 2, True, obs_space={"discrete": 7, "start": 0})
    assert tabular.state_index(discrete, flatten_obs(discrete, 5)[None]).tolist() == [5]
    assert tabular.joint_index([one_hot_rows([1, 4], 5), one_hot_rows([3, 0], 5)]).tolist() == [
        8,
        20,
    ]


# -- tables as parameters and checkpoints --------------------------------------------------------


@pytest.mark.parametrize("kind", [QLearning, MinimaxQ, PHC])
def test_tables_round_trip_through_parameters_state_and_checkpoints(kind, tmp_path: Path) -> None:
    extra = {"wolf": True} if kind is PHC else {}
    agents = {"team1_0": kind(**extra), "team2_0": kind(**extra)}
    with MARL(soccer.parallel_env, agents=agents, seed=0, algo={"gamma": 0.9}) as run:
        run.learn(1500, progress=False)
        params = run.run.core.policy_arrays()
        learner = run.run.core.learners[0]
        state = learner.state_dict()
        path = run.save(tmp_path / "soccer.pt")
        obs, _ = soccer.parallel_env().reset(seed=3)
        acted = run.act(obs)
    table = params["team1_0"][0]
    assert set(table) == {"policy", "value", "count"}
    assert table["policy"].shape == (20 * 20 * 2, 5) and table["count"].sum() > 1000
    np.testing.assert_allclose(table["policy"].sum(axis=1), 1.0, atol=1e-5)
    # A worker's policy loads them as a network's parameters and acts by them.
    policy = policy_for(run.spec, run.teams[0], 0)
    assert policy.shapes() == [{k: v.shape for k, v in table.items()}]
    policy.load(params["team1_0"])
    np.testing.assert_array_equal(policy.tables[0]["policy"], table["policy"])
    # The learner's state (a state dict of tensors and numbers) restores it exactly.
    fresh = learner_of(SOCCER, {"team1_0": {"agents": ["team1_0"], "kind": kind.kind, **extra},
                                "team2_0": {"agents": ["team2_0"], "kind": kind.kind, **extra}},
                       gamma=0.9)  # fmt: skip
    fresh.load_state_dict(state)
    for mine, theirs in zip(fresh.policy_arrays(), learner.policy_arrays(), strict=True):
        for k in mine:
            np.testing.assert_array_equal(mine[k], theirs[k])
    assert torch.load(path, weights_only=True)["teams"]["team1_0"]["seen"] == learner.seen
    # The checkpoint loads back as a system, and as a frozen opponent.
    loaded = MARL.load(path)
    for k, v in loaded.run.core.policy_arrays()["team1_0"][0].items():
        np.testing.assert_array_equal(v, table[k])
    assert loaded.teams[0].kind == kind.kind
    assert set(loaded.act(obs)) == set(acted) == {"team1_0", "team2_0"}
    loaded.close()
    frozen = MARL(soccer.parallel_env, agents={"team1_0": Frozen(path, source="team1_0"),
                                               "team2_0": Random()})  # fmt: skip
    assert np.isfinite(frozen.test(episodes=5)["return"])
    frozen.close()


def test_a_checkpoint_of_other_table_shapes_is_refused() -> None:
    small = learner_of(MP, {"a": {"agents": ["player_0"], "kind": "qlearning"},
                            "b": {"agents": ["player_1"], "kind": "random"}})  # fmt: skip
    big = learner_of(RPS, {"a": {"agents": ["player_0"], "kind": "qlearning"},
                           "b": {"agents": ["player_1"], "kind": "random"}})  # fmt: skip
    with pytest.raises(ValueError, match=r"shape \(1, 3\), here \(1, 2\)"):
        small.load_state_dict(big.state_dict())


def test_a_replay_batch_is_learned_row_by_row() -> None:
    roster = {"a": {"agents": ["player_0"], "kind": "qlearning", "alpha": 0.5},
              "b": {"agents": ["player_1"], "kind": "random"}}  # fmt: skip
    learner = learner_of(MP, roster, gamma=0.0)
    obs = [np.ones((2, 1), np.float32)] * 2
    act = [one_hot_rows([0, 0], 2), one_hot_rows([0, 1], 2)]
    rew = [np.array([1.0, -1.0], np.float32), np.array([-1.0, 1.0], np.float32)]
    term = [np.zeros(2, bool)] * 2
    metrics = learner.learn(obs, act, rew, obs, term, np.ones(2))
    assert learner.q[0][0].tolist() == [0.5 * (1 - 0.5) - 0.5, 0.0]  # +1 then -1, in order
    assert metrics["states_visited"] == 1 and learner.seen == 2


def test_importance_weights_scale_each_rows_step_and_td_errors_come_back() -> None:
    roster = {"a": {"agents": ["player_0"], "kind": "qlearning", "alpha": 0.5},
              "b": {"agents": ["player_1"], "kind": "random"}}  # fmt: skip
    learner = learner_of(MP, roster, gamma=0.0)
    obs = [np.ones((2, 1), np.float32)] * 2
    act = [one_hot_rows([0, 1], 2), one_hot_rows([0, 1], 2)]
    rew = [np.array([1.0, 1.0], np.float32)] * 2
    term = [np.zeros(2, bool)] * 2
    learner.learn(obs, act, rew, obs, term, np.ones(2), weights=np.array([0.0, 0.5]))
    assert learner.q[0][0].tolist() == [0.0, 0.25]  # weight 0: no step; 0.5: half of alpha
    assert learner.td_error.tolist() == [1.0, 1.0]


def test_learn_from_replay_trains_a_table_on_replay_batches() -> None:
    """learn_from = "replay": no rollout queue; each update draws algo.batch_size rows."""
    agents = {"player_0": QLearning(learn_from="replay"), "player_1": QLearning()}
    keys = {"learner": {"samples_per_insert": 2.0, "learning_starts": 64}}
    with MARL(config=config.from_dict({"env": {"name": PD}, **keys}), agents=agents, seed=0,
              algo={"batch_size": 32}) as run:  # fmt: skip
        run.learn(2000, progress=False)
        core = run.run.core
        replayed = core.learners[0]
        assert list(core.rollouts) == [1] and core.replay_updates > 0
        assert replayed.seen == 32 * replayed.updates == 32 * core.replay_updates
        assert core.sampled >= 1.5 * (core.inserted - 64)  # about 2 samples per insert
        assert last_policy(run, "player_0").tolist() == [[0.0, 1.0]]  # it learned to defect


def test_prioritized_replay_needs_a_table_that_learns_from_replay() -> None:
    table = config.from_dict(
        {
            "env": {"name": PD},
            "replay": {"prioritized": True},
            "learner": {"learning_starts": 64},
            "algo": {"batch_size": 32},
        }
    )
    agents = {"player_0": QLearning(), "player_1": QLearning()}
    with pytest.raises(config.ConfigError, match="no team of this run trains from replay"):
        MARL(config=table, agents=agents)
    agents["player_1"] = QLearning(learn_from="replay")
    with MARL(config=table, agents=agents, seed=0) as run:
        run.learn(500, progress=False)
        assert run.run.core.replay.tree is not None and run.run.core.replay_updates > 0
        assert run.run.core.learners[1].td_error.shape == (32,)
    with pytest.raises(config.ConfigError, match="learn_from"):
        config.from_dict({"env": {"name": PD}, "algo": {"name": "qlearning", "learn_from": "x"}})


# -- the games -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "factory",
    [matrix.matching_pennies, matrix.rock_paper_scissors, matrix.prisoners_dilemma,
     soccer.parallel_env, lambda: soccer.parallel_env(nb_pl_team1=2, nb_pl_team2=1)],
)  # fmt: skip
def test_each_game_passes_the_parallel_api_test(factory) -> None:
    parallel_api_test(factory(), num_cycles=100)


PAYOFFS = {
    "matching_pennies": {(0, 0): (1, -1), (0, 1): (-1, 1), (1, 0): (-1, 1), (1, 1): (1, -1)},
    # Paper (1) beats rock (0), scissors (2) paper, rock scissors: a wins where a - b = 1 mod 3.
    "rock_paper_scissors": {
        (a, b): {0: (0, 0), 1: (1, -1), 2: (-1, 1)}[(a - b) % 3] for a in range(3) for b in range(3)
    },
    "prisoners_dilemma": {(0, 0): (3, 3), (0, 1): (0, 5), (1, 0): (5, 0), (1, 1): (1, 1)},
}


@pytest.mark.parametrize("game", sorted(PAYOFFS))
def test_the_matrix_games_pay_as_their_tables(game: str) -> None:
    env = getattr(matrix, game)(max_cycles=len(PAYOFFS[game]))
    obs, _ = env.reset(seed=0)
    assert obs == {"player_0": 0, "player_1": 0}
    for k, ((a, b), pay) in enumerate(PAYOFFS[game].items()):
        obs, rew, term, trunc, _ = env.step({"player_0": a, "player_1": b})
        assert (rew["player_0"], rew["player_1"]) == pay
        assert not any(term.values())
        assert all(trunc.values()) == (k == len(PAYOFFS[game]) - 1)
    sides = zero_sum_sides(f"marl_zenoh.envs.matrix:{game}", ["player_0", "player_1"])
    assert (sides is not None) == (game != "prisoners_dilemma")


def test_matrix_renderings() -> None:
    env = matrix.rock_paper_scissors(render_mode="ansi")
    env.reset()
    env.step({"player_0": 1, "player_1": 0})
    assert env.render() == "rock_paper_scissors round 1: paper vs rock -> 1, -1"
    frames = matrix.matching_pennies(render_mode="rgb_array")
    frames.reset()
    assert frames.render().shape == (40 + 2 * 90, 2 * 90, 3)


def soccer_at(pos: list[tuple[int, int]], holder: int, **kwargs: Any) -> soccer.Soccer:
    env = soccer.Soccer(draw_probability=0.0, **kwargs)
    env.reset(seed=0)
    env.pos[:] = pos
    env.holder = holder
    return env


def test_soccer_is_a_4x5_grid_with_the_ball_starting_with_either_player() -> None:
    env = soccer.parallel_env()
    assert env.possible_agents == ["team1_0", "team2_0"]
    assert env.observation_space("team1_0").nvec.tolist() == [20, 20, 2]
    assert env.action_space("team2_0").n == 5
    holders = {int(env.reset(seed=s)[0]["team1_0"][2]) for s in range(20)}
    assert holders == {0, 1}
    obs, _ = env.reset(seed=0)
    assert obs["team1_0"][:2].tolist() == [2 * 5 + 1, 1 * 5 + 3]  # Littman's starting cells
    sides = zero_sum_sides(SOCCER, ["team1_0", "team2_0"])
    assert sides == ((0,), (1,))
    big = soccer.parallel_env(nb_pl_team1=2, nb_pl_team2=2)
    assert big.possible_agents == ["team1_0", "team1_1", "team2_0", "team2_1"]
    assert big.observation_space("team1_0").nvec.tolist() == [20] * 4 + [4]


def test_soccer_goals_end_the_game_with_plus_and_minus_one() -> None:
    env = soccer_at([(1, 4), (3, 0)], holder=0)
    _, rew, term, _, info = env.step({"team1_0": soccer.E, "team2_0": soccer.STAND})
    assert rew == {"team1_0": 1.0, "team2_0": -1.0} and all(term.values()) and not env.agents
    assert info["team1_0"]["scored"] == 1
    env = soccer_at([(3, 4), (2, 0)], holder=1)
    _, rew, term, _, _ = env.step({"team1_0": soccer.STAND, "team2_0": soccer.W})
    assert rew == {"team1_0": -1.0, "team2_0": 1.0} and all(term.values())
    # Off the end outside the goal rows, or without the ball, the edge stops the move.
    for pos, holder in (([(0, 4), (3, 0)], 0), ([(1, 4), (3, 0)], 1)):
        env = soccer_at(pos, holder)
        _, rew, term, _, _ = env.step({"team1_0": soccer.E, "team2_0": soccer.STAND})
        assert rew == {"team1_0": 0.0, "team2_0": 0.0} and not any(term.values())
        assert tuple(env.pos[0]) == pos[0]


def test_soccer_moving_into_a_player_fails_and_hands_it_the_ball() -> None:
    env = soccer_at([(1, 1), (1, 2)], holder=0)
    env.step({"team1_0": soccer.E, "team2_0": soccer.STAND})
    assert env.pos.tolist() == [[1, 1], [1, 2]] and env.holder == 1
    env.step({"team1_0": soccer.E, "team2_0": soccer.STAND})  # without the ball: nothing
    assert env.pos.tolist() == [[1, 1], [1, 2]] and env.holder == 1


def test_soccer_executes_the_actions_in_a_random_order() -> None:
    """Both players step into the cell between them: whoever moves first takes it, and the
    other's move fails (handing over the ball if it held it). Over many steps both orders
    come up about equally."""
    first = []
    env = soccer.Soccer(draw_probability=0.0)
    env.reset(seed=5)
    for _ in range(400):
        env.pos[:] = [(1, 1), (1, 3)]
        env.holder = 0
        env.step({"team1_0": soccer.E, "team2_0": soccer.W})
        assert env.pos.tolist() in ([[1, 2], [1, 3]], [[1, 1], [1, 2]])
        moved = env.pos.tolist()[0] == [1, 2]
        assert env.holder == (0 if moved else 1)
        first.append(moved)
    assert 0.4 < np.mean(first) < 0.6


def test_soccer_ends_each_step_as_a_draw_with_probability_a_tenth() -> None:
    env = soccer.parallel_env(max_cycles=10_000)
    env.reset(seed=0)
    lengths, t = [], 0
    while len(lengths) < 3000:
        t += 1
        _, rew, term, trunc, _ = env.step({"team1_0": soccer.STAND, "team2_0": soccer.STAND})
        assert rew == {"team1_0": 0.0, "team2_0": 0.0} and not any(trunc.values())
        if all(term.values()):
            lengths.append(t)
            t = 0
            env.reset()
    assert np.mean(lengths) == pytest.approx(10.0, rel=0.06)  # geometric, p = 0.1
    env = soccer.parallel_env(max_cycles=3, draw_probability=0.0)
    env.reset(seed=0)
    for _ in range(3):
        _, _, term, trunc, _ = env.step({"team1_0": soccer.STAND, "team2_0": soccer.STAND})
    assert all(trunc.values()) and not any(term.values())


def test_soccer_renders_as_text_and_frames() -> None:
    env = soccer.parallel_env(render_mode="ansi")
    env.reset(seed=0)
    env.holder = 0
    assert env.render().splitlines() == [
        " . . . . . ",
        "|. . . 2 .|",
        "|. A . . .|",
        " . . . . . ",
    ]
    frames = soccer.parallel_env(render_mode="rgb_array")
    frames.reset(seed=0)
    assert frames.render().shape == (40 + 4 * 80, 2 * 20 + 5 * 80, 3)


def test_the_hand_built_player_scores_against_a_random_one() -> None:
    agents = {"team1_0": Scripted(soccer.hand_built_team1), "team2_0": Random()}
    with MARL(soccer.parallel_env, agents=agents, seed=0) as run:
        result = run.test(episodes=200)
    assert result["agents"]["team1_0"] > 0.3


# -- configs and processes -----------------------------------------------------------------------


@pytest.mark.parametrize("path", TABLE_CONFIGS, ids=lambda p: p.name)
def test_each_table_config_trains_in_process(path: Path) -> None:
    with MARL(config=path) as run:
        run.learn(600, progress=False)
        assert all(learner.seen > 0 for learner in run.run.core.learners if learner.trainable)


@pytest.mark.process
def test_a_table_run_goes_through_marl_up_with_two_workers(procs, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    up = procs("up", ["up", "--config", str(ROOT / "configs/soccer_minimaxq.toml"),
                      "--run-dir", str(run_dir), "--workers", "2",
                      "--set", "learner.max_env_steps=6000"])  # fmt: skip
    assert up.wait(180) == 0, up.output()[-3000:]
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert records[-1]["gaps"] == 0 and records[-1]["rejected"] == {}
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    for team in ("team1", "team2"):
        assert state["teams"][team]["seen"] > 3000
    # allow_code: consent.check asks for it even for this package's own games (the env and
    # scripted names under marl_zenoh.envs), which a checkpoint from elsewhere can only name.
    system = MARL.load(run_dir / "checkpoint.pt", allow_code=True)
    result = system.test(episodes=10, seed=7)
    system.close()
    gif = tmp_path / "soccer.gif"
    args = ["--episodes", "10", "--seed", "7", "--json", "--render", str(gif), "--allow-code"]
    ev = marl("eval", "--checkpoint", str(run_dir / "checkpoint.pt"), *args, timeout=120)
    assert ev.returncode == 0, ev.stderr
    assert json.loads(ev.stdout)["teams"] == pytest.approx(result["teams"])
    assert gif.stat().st_size > 1000
