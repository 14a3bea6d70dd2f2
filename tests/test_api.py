"""The in-process library API (marl_zenoh.MARL): through the same code as the services, and
checkpoints that move between the two."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import mpe2.simple_speaker_listener_v4 as sl
import numpy as np
import pytest
import torch

from marl_zenoh import DQN, MADDPG, MARL, ConfigError, Frozen, Random, config, config_dump
from marl_zenoh.learner import LocalRun
from marl_zenoh.services.learner import Learner
from marl_zenoh.specs import env_spec
from marl_zenoh.wire import TransitionMsg, encode_transitions
from tests.helpers import ROOT, marl

TINY = {
    "algo": {"hidden": 32, "batch_size": 64},
    "learner": {"learning_starts": 300, "samples_per_insert": 4.0, "publish_every": 5},
    "worker": {"envs": 2},
}


def discrete_env():
    return sl.parallel_env(continuous_actions=False)


def two_kinds(**extra) -> MARL:
    return MARL(
        discrete_env(), agents={"speaker_0": DQN(), "listener_0": MADDPG()}, **{**TINY, **extra}
    )


@pytest.mark.process
def test_learn_test_save_load_and_marl_eval_agree(tmp_path: Path) -> None:
    system = two_kinds()
    assert system.config.env.options == {"continuous_actions": False}  # read off the env object
    assert [t.kind for t in system.teams] == ["dqn", "maddpg"]
    system.learn(total_timesteps=1200, progress=False)
    assert system.timesteps >= 1200 and system.updates > 0
    result = system.test(episodes=5)
    assert set(result["teams"]) == {"speaker_0", "listener_0"}
    assert set(result["agents"]) == {"speaker_0", "listener_0"} and "reach" in result
    path = system.save(tmp_path / "sl.pt")
    loaded = MARL.load(path)
    assert (loaded.timesteps, loaded.updates) == (system.timesteps, system.updates)
    assert loaded.test(episodes=5)["return"] == result["return"]
    obs, _ = discrete_env().reset(seed=3)
    assert loaded.act(obs) == system.act(obs)
    ev = marl("eval", "--checkpoint", str(path), "--episodes", "5", "--json", timeout=120)
    assert ev.returncode == 0, ev.stderr
    assert json.loads(ev.stdout)["return"] == pytest.approx(result["return"], abs=1e-9)
    # Training on continues where it stopped; the budget counts every call.
    system.learn(total_timesteps=1500, progress=False)
    assert 1500 <= system.timesteps < 1600


def test_a_saved_system_is_a_frozen_opponent(tmp_path: Path) -> None:
    system = two_kinds()
    system.learn(total_timesteps=800, progress=False)
    path = system.save(tmp_path / "sl.pt")
    both = MARL(
        discrete_env(),
        agents={"speaker_0": Frozen(path), "listener_0": Random()},
        **TINY,
    )
    for seed in range(5):
        obs, _ = discrete_env().reset(seed=seed)
        assert both.act(obs)["speaker_0"] == system.act(obs)["speaker_0"]
    assert not any(t.trainable for t in both.teams)


@pytest.mark.process
def test_saved_system_resumes_under_marl_up_and_its_checkpoint_loads_back(tmp_path: Path) -> None:
    system = two_kinds(seed=4)
    system.learn(total_timesteps=1000, progress=False)
    run_dir = tmp_path / "run"
    system.save(run_dir / "checkpoint.pt")
    cfg_file = system.save_config(tmp_path / "sl.toml")
    assert config.load(cfg_file) == system.config
    up = subprocess.run(
        [sys.executable, "-m", "marl_zenoh.services.cli", "up", "--config", str(cfg_file),
         "--workers", "1", "--run-dir", str(run_dir), "--resume",
         "--set", f"learner.max_env_steps={system.timesteps + 600}"],
        cwd=ROOT, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert up.returncode == 0, up.stdout[-3000:]
    resumed = MARL.load(run_dir / "checkpoint.pt")  # written by the services' learner
    assert resumed.timesteps >= system.timesteps + 600
    assert resumed.updates > system.updates
    assert resumed.run.core.version > system.run.core.version
    assert np.isfinite(resumed.test(episodes=3)["return"])


def test_in_process_and_distributed_take_the_same_first_update(tmp_path: Path) -> None:
    """The services' learner (fed through the wire codec, as from a worker) and the in-process
    run, from one seed and one batch of transitions, make bit-identical first updates. One
    torch thread in both: a different thread count may reorder float sums."""
    cfg = config.load(ROOT / "configs/simple_speaker_listener_dqn.toml", [
        "algo.hidden=32", "algo.batch_size=64", "learner.learning_starts=200",
        "learner.threads=1", "worker.envs=2",
    ])  # fmt: skip
    local = LocalRun(cfg)
    distributed = Learner(cfg, None, tmp_path, session=None)  # type: ignore[arg-type]
    try:
        distributed.core.next_weights()  # the services' learner publishes version 1 first
        seq = 0
        while not local.core.ready():
            t, _ = local.rollout.step()
            local.core.add(t)
            msg = TransitionMsg("w0", "inc", seq, seq * len(t), t)
            distributed.handle("marl/default/transitions/w0", encode_transitions(msg))
            seq += 1
        assert distributed.core.inserted == local.core.inserted and distributed.core.ready()
        local.core.update()
        distributed.core.update()
        for a, b in zip(local.core.learners, distributed.core.learners, strict=True):
            sa, sb = a.state_dict(), b.state_dict()
            flat_a = torch.nn.utils.parameters_to_vector(_tensors(sa))
            flat_b = torch.nn.utils.parameters_to_vector(_tensors(sb))
            assert torch.equal(flat_a, flat_b), a.team.name
        assert local.core.updates == distributed.core.updates == 1
    finally:
        local.close()
        distributed.core.close()


def _tensors(state) -> list[torch.Tensor]:
    if isinstance(state, torch.Tensor):
        return [state.float().flatten()] if state.is_floating_point() else []
    if isinstance(state, dict):
        return [t for k in sorted(state) for t in _tensors(state[k])]
    if isinstance(state, list | tuple):
        return [t for v in state for t in _tensors(v)]
    return []


def top_level_script(obs: np.ndarray) -> int:
    return int(np.argmax(obs[:3]))


def test_a_plain_function_is_a_scripted_agent() -> None:
    system = MARL(discrete_env(), agents={"speaker_0": top_level_script, "listener_0": MADDPG()},
                  **TINY)  # fmt: skip
    assert system.teams[0].kind == "scripted"
    obs, _ = discrete_env().reset(seed=1)
    assert system.act(obs)["speaker_0"] == top_level_script(obs["speaker_0"])


def test_teams_by_pattern_and_default_maddpg() -> None:
    import mpe2.simple_adversary_v3 as adv

    agents = {"adversary_*": Random(), "good": MADDPG(agents="agent_*")}
    system = MARL(adv.parallel_env(), agents=agents, **TINY)
    assert {t.name: t.kind for t in system.teams} == {"adversary": "random", "good": "maddpg"}
    plain = MARL("simple_spread_v3", **TINY)
    assert [(t.name, t.kind) for t in plain.teams] == [("all", "maddpg")]


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: MARL(42), "env must be a PettingZoo ParallelEnv"),
        (lambda: MARL(sl.env()), "AEC env: give its parallel form"),
        (lambda: MARL(discrete_env(), agents={"speakr_0": DQN()}), "matches no agent"),
        (
            lambda: MARL(
                sl.parallel_env(continuous_actions=True),
                agents={"speaker_0": DQN(), "listener_0": MADDPG()},
            ),
            "kind dqn (team speaker_0) cannot act in Box",
        ),
        (lambda: MARL(discrete_env(), agents={"speaker_0": lambda o: 0}), "top level of a module"),
        (lambda: MARL(discrete_env(), agents={"speaker_0": DQN(lr=3)}), "unknown setting"),
        (lambda: MARL(discrete_env(), algo=3), "expected a dict of [algo] keys"),
        (lambda: MARL(discrete_env(), agents=["speaker_0"]), "agents must map"),
        (lambda: MARL.load("/nonexistent/sl.pt"), "not found"),
    ],
)
def test_notebook_mistakes_are_one_clear_error(make, message) -> None:
    with pytest.raises(ConfigError) as err:
        make()
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_checkpoint_of_another_env_is_refused(tmp_path: Path) -> None:
    system = two_kinds()
    path = system.save(tmp_path / "sl.pt")
    with pytest.raises(ConfigError, match="agent_0"):
        MARL("simple_spread_v3", agents={"agent_0": Frozen(path), "agent_[12]": MADDPG()}, **TINY)


def test_config_round_trips_through_toml() -> None:
    for path in sorted((ROOT / "configs").glob("*.toml")):
        cfg = config.load(path)
        assert config.from_dict(tomllib.loads(config_dump.to_toml(cfg))) == cfg, path.name
    assert env_spec(config.load(ROOT / "configs/simple_tag.toml").env).n_agents == 4


def test_any_parallel_env_by_its_factory() -> None:
    """A non-mpe2 env (MultiDiscrete actions, Discrete observations) from its top-level factory:
    the config names the function, so workers and checkpoints can rebuild it."""
    from tests.envs import matching

    system = MARL(matching, **TINY)
    assert system.config.env.name == "tests.envs:matching"
    system.learn(total_timesteps=600, progress=False)
    assert system.updates > 0 and np.isfinite(system.test(episodes=2)["return"])
    with pytest.raises(ConfigError, match="pass the function that makes it"):
        MARL(matching(max_cycles=5))


def test_a_function_of_the_running_script_is_refused_where_it_is_given() -> None:
    """Workers, checkpoints and `marl eval` in other processes cannot import __main__."""

    def policy(obs: np.ndarray) -> int:
        return 0

    def make(max_cycles: int = 25):
        return discrete_env()

    policy.__module__ = make.__module__ = "__main__"  # as a function of a script or notebook
    policy.__qualname__, make.__qualname__ = "policy", "make"
    for build in (lambda: MARL(discrete_env(), agents={"speaker_0": policy}),
                  lambda: MARL(make)):  # fmt: skip
        with pytest.raises(ConfigError, match=r"\(__main__\).*move it into a module") as err:
            build()
        assert "\n" not in str(err.value)


def test_an_mpe2_env_from_a_factory_keeps_its_task_measures() -> None:
    from tests.envs import speaker_listener

    system = MARL(speaker_listener, agents={"speaker_0": Random(), "listener_0": Random()},
                  **TINY)  # fmt: skip
    result = system.test(episodes=3)
    assert {"reach", "distance"} <= result.keys()


def test_an_env_whose_agents_leave_is_refused_before_training() -> None:
    from tests.envs import leaving

    with pytest.raises(ConfigError, match=r"pointer_0 left the episode at step 3") as err:
        MARL(leaving, **TINY)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (
            lambda: DQN(name="speaker"),
            r"DQN\(name=...\): unknown setting \(a team's name is its key",
        ),
        (lambda: DQN(model=object()), r"hidden=N sets their width"),
        (lambda: DQN(lr=1e-3), r"use actor_lr= and critic_lr="),
        (lambda: MADDPG(actr_lr=1e-3), r"did you mean actor_lr"),
        (lambda: MADDPG(actor_lr="fast"), r"actor_lr=...\) must be float"),
        (lambda: MADDPG(gamma=0.9), r"whole run; pass MARL\(algo=\{'gamma': ...\}\)"),
        (lambda: MARL(discrete_env(), agents_list=[DQN()]), r"pass agents=\{agent name"),
        (lambda: MARL(discrete_env(), learnr={}), r"did you mean learner\?"),
        (
            lambda: two_kinds().learn(discrete_env(), nb_timesteps=10),
            r"nb_timesteps.*total_timesteps",
        ),
        (lambda: two_kinds().learn(discrete_env()), r"the env is given once, to MARL"),
        (lambda: two_kinds().test(nb_episodes=3), r"test\(episodes=N\)"),
    ],
)
def test_keywords_of_the_original_package_fail_where_written(make, message) -> None:
    with pytest.raises(ConfigError, match=message) as err:
        make()
    assert "\n" not in str(err.value)
