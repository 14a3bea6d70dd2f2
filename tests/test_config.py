from pathlib import Path

import pytest

from marl_zenoh import config, config_dump
from marl_zenoh.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_configs_load_and_name_real_envs(path: Path) -> None:
    from marl_zenoh.specs import env_spec

    cfg = config.load(path)
    assert env_spec(cfg.env).n_agents >= 1


def test_defaults_and_overrides() -> None:
    cfg = config.from_dict({}, ["algo.actor_lr=3e-4", "worker.envs=3", "env.name=simple_v3"])
    assert cfg.algo.actor_lr == 3e-4
    assert cfg.worker.envs == 3
    assert cfg.env.name == "simple_v3"
    assert cfg.algo.gamma == 0.95  # untouched defaults stay


def test_int_accepted_for_float_but_not_the_reverse() -> None:
    assert config.from_dict({"algo": {"actor_lr": 1}}).algo.actor_lr == 1.0
    with pytest.raises(ConfigError, match=r"algo\.batch_size must be int, got 1.5"):
        config.from_dict({"algo": {"batch_size": 1.5}})


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"algo": {"lrr": 1}}, r"unknown key 'algo.lrr' \(no key of \[algo\] is close; Algo"),
        ({"nonsense": {}}, r"unknown key 'nonsense' \(known: algo, env, eval, learner, replay,"),
        (
            {"replay": {"size": 9}},
            r"unknown key 'replay.size' \(known in \[replay\]: alpha, beta, beta_steps, capacity, "
            r"epsilon, prioritized\)$",
        ),
        ({"algo": 3}, r"\[algo\] must be a table"),
        ({"algo": {"gamma": 1.5}}, r"gamma must be in \[0, 1\]"),
        ({"algo": {"hidden": 0}}, r"hidden must be > 0"),
        (
            {"algo": {"name": "ppo"}},
            # and any kind a test file registered
            r"algo\.name must be one of maddpg, ddpg, matd3, dqn, sac(, [a-z]+)*, got 'ppo'",
        ),
        ({"algo": {"box_head": "tanh"}}, r"algo\.box_head must be one of sigmoid, softmax"),
        ({"algo": {"others_actions": "x"}}, r"algo\.others_actions must be one of replay, curr"),
        ({"algo": {"share_params": 1}}, r"algo\.share_params must be bool, got 1"),
        ({"algo": {"n_step": 300}}, r"algo\.n_step must be at most 255"),
        ({"learner": {"insert_slack": -1}}, r"insert_slack must be >= 0"),
        ({"worker": {"envs": True}}, r"worker\.envs must be int, got True"),
    ],
)
def test_errors_name_the_key(data: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        config.from_dict(data)


@pytest.mark.parametrize(
    ("data", "overrides", "message"),
    [
        ({"algo": {"hiden": 64}}, [], "unknown key 'algo.hiden'; did you mean algo.hidden?"),
        ({}, ["algo.hiden=64"], "unknown key 'algo.hiden'; did you mean algo.hidden?"),
        # a key of one kind (dqn's) is among the candidates of [algo]
        ({"algo": {"epsilon_decay_step": 9}}, [],
         "unknown key 'algo.epsilon_decay_step'; did you mean algo.epsilon_decay_steps or "
         "algo.epsilon_decay or algo.delta_decay_steps?"),
        ({"learner": {"sample_per_insert": 3}}, [],
         "unknown key 'learner.sample_per_insert'; did you mean learner.samples_per_insert?"),
        ({"roster": {"t": {"agents": "*", "kind": "matd3", "hiden": 64}}}, [],
         "unknown key 'roster.t.hiden'; did you mean roster.t.hidden?"),
    ],
)  # fmt: skip
def test_a_typo_gets_one_short_line_with_a_did_you_mean(
    data: dict, overrides: list[str], message: str
) -> None:
    with pytest.raises(ConfigError) as e:
        config.from_dict(data, overrides)
    assert str(e.value) == message


def test_file_errors_are_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[algo\nx=1")
    with pytest.raises(ConfigError, match="not valid TOML") as e:
        config.load(bad)
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="not found"):
        config.load(tmp_path / "missing.toml")
    typo = tmp_path / "typo.toml"
    typo.write_text("[learner]\nsample_per_insert = 3\n")
    with pytest.raises(ConfigError) as e:
        config.load(typo)
    assert str(e.value) == (
        f"{typo}: unknown key 'learner.sample_per_insert'; did you mean learner.samples_per_insert?"
    )


def test_a_setting_for_a_team_the_config_lacks_names_its_teams() -> None:
    """A typo in a team's name under --set makes a team without agents: the error says which
    teams there are."""
    assert set(config.load(ROOT / "configs/simple_tag.toml").roster) == {"predators", "prey"}
    with pytest.raises(
        ConfigError,
        match=r"roster\.predator names no agents \(roster\.predator\.agents: a name, a pattern "
        r"or a list of them\); the teams that do: predators, prey$",
    ):
        config.load(ROOT / "configs/simple_tag.toml", ["roster.predator.critic_lr=1e-3"])
    with pytest.raises(ConfigError, match=r"roster\.x names no agents .*; no team does$"):
        config.from_dict({}, ["roster.x.epochs=3"])


def test_bad_override_syntax() -> None:
    with pytest.raises(ConfigError, match=r"section\.key=value"):
        config.from_dict({}, ["algo.actor_lr"])


def test_unknown_env_is_a_clear_error() -> None:
    from marl_zenoh.specs import env_spec

    with pytest.raises(ConfigError, match="unknown env 'cartpole'"):
        env_spec(config.from_dict({"env": {"name": "cartpole"}}).env)
    with pytest.raises(ConfigError, match=r"mpe2 [\d.]+ has no scenario"):
        env_spec(config.from_dict({"env": {"name": "simple_nothing_v1"}}).env)


def test_an_empty_choice_is_shown_as_the_default() -> None:
    with pytest.raises(ConfigError, match=r'must be one of "" \(the default\), relaxed, ou'):
        config.from_dict({"algo": {"exploration": "soft"}})


def test_a_scenario_version_the_installed_mpe2_lacks_names_the_one_it_has() -> None:
    """mpe2 renames scenarios between releases (simple_spread_v3 became _v4 in 1.2)."""
    from importlib import metadata

    from marl_zenoh.specs import make_env

    have = "simple_spread_v3" if metadata.version("mpe2") < "1.2" else "simple_spread_v4"
    other = "simple_spread_v4" if have == "simple_spread_v3" else "simple_spread_v3"
    with pytest.raises(ConfigError, match=rf"mpe2 [\d.]+ has {have} instead; .* made for mpe2"):
        make_env(config.EnvConfig(name=other))


@pytest.mark.parametrize("key", ["learner.samples_per_insert", "learner.max_seconds",
                                 "algo.actor_lr", "algo.tau", "algo.noise_sigma"])  # fmt: skip
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_numbers_are_refused(key: str, value: str) -> None:
    with pytest.raises(ConfigError, match=rf"{key} must be a finite number, got -?(nan|inf)"):
        config.from_dict({}, [f"{key}={value}"])


def test_a_saved_config_with_every_kinds_keys_loads_and_a_written_one_is_refused() -> None:
    """Checkpoints written before each kind had its own settings hold every kind's keys in
    [algo]; reading one drops the keys its kinds lack. A config a person writes is refused
    for such a key, naming the kinds that have it."""
    old = config_dump.to_dict(config.from_dict({}))
    old["algo"].update({"hysteresis": 1.0, "double_q": True, "alpha_lr": 3e-4,
                        "critic_input": "all", "logit_reg": 1e-3})  # fmt: skip
    cfg = config.from_dict(old, saved=True)
    assert dict(cfg.algo.kind_keys) == {"logit_reg": 1e-3}
    with pytest.raises(config.ConfigError, match=r"algo.hysteresis is a key of dqn, and no team"):
        config.from_dict(old)
