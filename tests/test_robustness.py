"""Bad input from users and from the bus: a clear line, nothing lost, the run goes on."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from marl_zenoh import config
from marl_zenoh.learner import LearnerCore
from marl_zenoh.replay import select
from marl_zenoh.specs import env_spec
from tests.helpers import free_port, marl, random_transitions, wait_for


@pytest.mark.process
def test_resuming_another_envs_checkpoint_is_refused_before_anything_starts(
    tmp_path: Path, small_config: Path
) -> None:
    other = config.from_dict({"env": {"name": "simple_v3"}, "algo": {"hidden": 8}})
    run_dir = tmp_path / "run"
    LearnerCore(other, env_spec(other.env), device="cpu").save(run_dir / "checkpoint.pt")
    out = marl("up", "--config", str(small_config), "--run-dir", str(run_dir), "--resume")
    assert out.returncode == 2, out
    assert out.stderr.strip().splitlines() == [
        f"marl up: error: {run_dir / 'checkpoint.pt'}: a checkpoint of env simple_v3, and this "
        "run is on simple_speaker_listener_v4"
    ]
    assert "router" not in out.stdout  # nothing was started


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b'{"return": 1' + b"0" * 400 + b"}", "bad_value"),
        (b'{"steps_per_s": NaN}', "bad_value"),
        (b'{"return": -Infinity}', "bad_value"),
        (b'{"return": 1e400}', "bad_value"),
        (b'{"name": "' + b"x" * 5000 + b'"}', "bad_value"),
        (b'{"a": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "not_json"),
    ],
)
def test_json_records_from_the_bus_hold_only_what_can_be_formatted(data, reason) -> None:
    from marl_zenoh import codec, control

    with pytest.raises(codec.WireError) as err:
        control.decode_json(data)
    assert err.value.reason == reason
    assert (
        control.decode_json(b'{"return": -12.5, "steps": 4000, "teams": {"a": 1}}')["steps"] == 4000
    )


def test_a_number_too_large_for_a_float_never_reaches_the_progress_line() -> None:
    from marl_zenoh.services.launcher import progress_line

    st = {"elapsed_s": 1.0, "state": "training", "transitions": 10, "transitions_per_s": 1.0,
          "updates": 1, "updates_per_s": 1.0, "version": 1, "samples_per_insert": 1.0,
          "workers": {}, "rejected": {}}  # fmt: skip
    assert "| eval" not in progress_line(st, {"return": "x", "teams": 3})  # wrong types: no eval


@pytest.mark.process
def test_an_outsiders_eval_record_cannot_stop_marl_up(procs, small_config, tmp_path) -> None:
    from marl_zenoh import bus

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    up = procs("up", ["up", "--config", str(small_config), "--run-dir", str(tmp_path / "run"),
                      "--listen", endpoint, "--workers", "1", "--every", "0.5"])  # fmt: skip
    wait_for(lambda: " steps " in up.output(), 60, "marl up's first progress line")
    session = bus.open_client(bus.Link((endpoint,), wait_s=10))
    try:
        pub = bus.metrics_publisher(session, bus.Keys("default").metrics("eval"))
        for body in (b'{"return": 1' + b"0" * 400 + b"}", b'{"return": NaN}', b"[]"):
            bus.put(pub, body)
        lines = up.output().count(" steps ")
        wait_for(lambda: up.output().count(" steps ") > lines + 1, 30, "progress lines after")
    finally:
        session.close()
    up.signal(signal.SIGINT)
    assert up.wait(60) == 130, up.output()[-2000:]
    assert "eval record refused (bad_value)" in up.output()
    assert "Traceback" not in up.output()


def test_a_checkpoint_the_disk_refuses_leaves_the_last_good_one(tmp_path: Path) -> None:
    """A real write error from the kernel (the file-size limit: EFBIG, as a full disk's
    ENOSPC): the save fails, no partial file stays, the earlier checkpoint still loads."""
    import resource

    from marl_zenoh import checkpoint

    cfg = config.from_dict({"algo": {"hidden": 8}})
    core = LearnerCore(cfg, env_spec(cfg.env), device="cpu")
    path = tmp_path / "checkpoint.pt"
    core.save(path)
    good = path.read_bytes()
    core.updates = 7
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (len(good) // 2, hard))
    try:
        with pytest.raises(OSError):
            core.save(path)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    assert path.read_bytes() == good and not path.with_suffix(".tmp").exists()
    assert checkpoint.load(path)["counters"]["updates"] == 0


def test_bad_rows_are_found_and_told_apart() -> None:
    from marl_zenoh import codec, plausible, wire
    from marl_zenoh.specs import AgentSpec, EnvSpec

    spec = EnvSpec("t", 25, (AgentSpec("a", 3, 2, False), AgentSpec("b", 2, 2, False)))
    t = random_transitions(6, spec)
    t.obs[0][1, 0] = np.nan
    t.next_obs[1][2, 1] = 2e6
    t.rew[1][3] = 5e6
    t.logp[0][4] = -1e30
    good, counts = plausible.row_defects(t, obs_bound=1e6)
    assert good.tolist() == [True, False, False, False, False, True]
    assert counts == {"non_finite": 1, "obs_bound": 1, "rew_bound": 1, "logp_bound": 1}
    clean = wire.TransitionMsg("w", "i", 0, 0, select(t, good), [], 1, ("", 0))
    data = wire.encode_transitions(clean)
    assert len(wire.decode_transitions(data, spec, 1e6).transitions) == 2
    with pytest.raises(codec.WireError, match=r"observations beyond 0\.5"):
        wire.decode_transitions(data, spec, obs_bound=0.5)
    rogue = wire.TransitionMsg("w", "i", 0, 0, select(t, slice(4, 5)), [], 1, ("", 0))
    with pytest.raises(codec.WireError, match=r"log-probability beyond 1000 in row 0"):
        wire.decode_transitions(wire.encode_transitions(rogue), spec, 1e6)


def test_non_finite_weights_are_never_handed_out_or_saved(tmp_path: Path) -> None:
    from marl_zenoh.learner import NonFinite

    cfg = config.from_dict({"algo": {"hidden": 8}})
    core = LearnerCore(cfg, env_spec(cfg.env), device="cpu")
    assert core.fresh_weights() is not None and core.version == 1
    core.save(tmp_path / "c.pt")
    with torch.no_grad():
        next(core.trainable[0].actors[0].parameters()).fill_(float("nan"))  # type: ignore[attr-defined]
    assert core.fresh_weights() is None and core.version == 1
    assert (core.non_finite_weights, core.bad_streak) == (1, 1)
    with pytest.raises(NonFinite):
        core.save(tmp_path / "c.pt")
    assert checkpoint_ok(tmp_path / "c.pt")


def checkpoint_ok(path: Path) -> bool:
    from marl_zenoh import checkpoint

    return bool(checkpoint.load(path)["counters"]["version"] == 1)


@pytest.mark.process
def test_a_flaky_env_neither_starves_its_worker_nor_poisons_the_learner(
    procs, small_config: Path, tmp_path: Path
) -> None:
    """NaN observations every 4th episode and one 1e20: the worker drops those transitions and
    says so, keeps getting credit and training goes on; the learner refuses nothing and its
    weights stay finite."""
    config = tmp_path / "flaky.toml"
    config.write_text(small_config.read_text().replace(
        'name = "simple_speaker_listener_v4"', 'name = "tests.envs:flaky"'))  # fmt: skip
    run_dir = tmp_path / "run"
    up = procs("up", ["up", "--config", str(config), "--run-dir", str(run_dir), "--workers", "1",
                      "--set", "learner.max_env_steps=3000"])  # fmt: skip
    assert up.wait(180) == 0, up.output()[-3000:]
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    last = records[-1]
    assert last["transitions"] >= 3000 and last["updates"] > 0
    assert last["rejected"] == {} and last["gaps"] == 0
    worker_log = (run_dir / "logs" / "w0.log").read_text()
    assert "the env produced bad data (non_finite)" in worker_log
    assert "the env produced bad data (obs_bound)" in worker_log
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert all(torch.isfinite(v).all() for m in state["policies"]["all"] for v in m.values())


@pytest.mark.process
def test_an_env_with_its_own_horizon_trains(procs, small_config: Path, tmp_path: Path) -> None:
    """Episodes of 15 under env.max_cycles = 10: the worker cuts them at 10 and says so, the
    learner refuses nothing and trains."""
    config = tmp_path / "own.toml"
    config.write_text(small_config.read_text().replace(
        'name = "simple_speaker_listener_v4"', 'name = "tests.envs:own_horizon"'))  # fmt: skip
    run_dir = tmp_path / "run"
    up = procs("up", ["up", "--config", str(config), "--run-dir", str(run_dir), "--workers", "1",
                      "--set", "env.max_cycles=10",
                      "--set", "learner.max_env_steps=3000"])  # fmt: skip
    assert up.wait(180) == 0, up.output()[-3000:]
    last = json.loads((run_dir / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["transitions"] >= 3000 and last["updates"] > 0 and last["rejected"] == {}
    assert "past env.max_cycles = 10" in (run_dir / "logs" / "w0.log").read_text()


@pytest.mark.process
def test_a_run_whose_every_batch_is_refused_says_why_and_stops(
    procs, router, endpoint, small_config: Path, tmp_path: Path
) -> None:
    """A learner stricter than its worker (observations beyond 0.001 refused): the worker's
    log says why its batches are refused, and the learner stops with exit 1 and the reason
    instead of running on with nothing."""
    from tests.helpers import fast_learner_args, fast_worker_args

    learner = procs("learner", fast_learner_args(small_config, endpoint, tmp_path / "run",
                    "--set", "env.obs_bound=0.001", "--set", "learner.max_seconds=8"))  # fmt: skip
    worker = procs("w0", fast_worker_args(small_config, endpoint, "w0"))
    assert learner.wait(90) == 1, learner.output()[-3000:]
    assert "nothing accepted in" in learner.output() and "obs_bound" in learner.output()
    wait_for(lambda: "learner refuses every batch it was sent lately: obs_bound" in
             worker.output(), 30, "the worker to say why")  # fmt: skip
    assert worker.wait(60) == 0, worker.output()[-2000:]
