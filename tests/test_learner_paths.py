"""The learner's fast paths keep its meaning: bf16 autocast with fp32 outputs, batches
prepared in a thread, the thread count measured, the device chosen."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from marl_zenoh import config
from marl_zenoh.compute import ThreadTuner, describe, learner_device
from marl_zenoh.config import ConfigError
from marl_zenoh.learner import LearnerCore
from marl_zenoh.networks import Critic
from marl_zenoh.specs import env_spec
from tests.helpers import random_transitions

SL = {"env": {"name": "simple_speaker_listener_v4"}, "algo": {"hidden": 16, "batch_size": 64}}


def core(**learner: object) -> LearnerCore:
    cfg = config.from_dict({**SL, "learner": {"learning_starts": 0, **learner}})
    c = LearnerCore(cfg, env_spec(cfg.env))
    c.add(random_transitions(500, c.spec))
    return c


def test_bf16_hidden_layers_and_fp32_outputs() -> None:
    critic = Critic(22, 16)
    x = [torch.randn(8, 22)]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        q = critic(x, [])
        hidden = critic.net[0](x[0])  # a hidden layer
    assert hidden.dtype == torch.bfloat16 and q.dtype == torch.float32
    assert torch.allclose(q, critic(x, []), atol=0.05)  # close to the fp32 value


def test_a_bf16_update_trains_like_an_fp32_one() -> None:
    a, b = core(precision="fp32", prefetch=False), core(precision="bf16", prefetch=False)
    assert not a.bf16 and b.bf16
    before = [p.clone() for p in b.learners[0].critics.parameters()]
    ma, mb = a.update(), b.update()
    assert all(np.isfinite(v) for v in mb.values())
    assert all(p.dtype == torch.float32 for p in b.learners[0].critics.parameters())
    assert any(not torch.equal(x, y) for x, y in zip(before, b.learners[0].critics.parameters(),
                                                     strict=True))  # fmt: skip
    key = "listener_0/critic_loss"
    assert mb[key] == pytest.approx(ma[key], rel=0.1)  # the same batch, the same loss nearly


def test_prefetched_batches_are_the_ones_sampling_would_draw() -> None:
    """Without inserts between updates the prefetcher draws the same batches in the same
    order as sampling inline, so the updates are identical."""
    a, b = core(precision="fp32", prefetch=False), core(precision="fp32", prefetch=True)
    for _ in range(3):
        assert a.update() == b.update()
    b.close()
    assert b.source.prefetcher is None


def test_prefetching_never_reads_a_row_being_written() -> None:
    c = core(precision="fp32", prefetch=True)
    for _ in range(20):  # inserts race the background sample: the lock orders them
        c.add(random_transitions(100, c.spec, seed=1))
        c.update()
    assert c.inserted == 2500
    c.close()


def test_thread_tuner_keeps_the_faster_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = {"t": 0.0}
    monkeypatch.setattr("marl_zenoh.learner.time.perf_counter", lambda: clock["t"])
    tuner = ThreadTuner(2, every_s=5.0, probe=4)
    cost = {1: 0.1, 2: 0.3}  # one thread runs faster: the cores are busy

    def run(n: int) -> None:
        for _ in range(n):
            seconds = cost[torch.get_num_threads()]
            clock["t"] += seconds + 1.0  # waits for data between updates do not count
            tuner.after_update(seconds)

    run(4)  # a window with 2 threads, then a probe with 1
    assert tuner.trying == 1
    run(4)
    assert tuner.current == 1 and tuner.trying is None and torch.get_num_threads() == 1
    cost.update({1: 0.3, 2: 0.1})  # the cores freed up
    run(4 * 3)  # windows on 1 thread until the next probe finds 2 faster
    assert tuner.current == 2
    torch.set_num_threads(1)


def test_device_choice() -> None:
    lc = config.LearnerConfig
    assert learner_device(lc(device="auto")).type == (
        "cuda" if torch.cuda.is_available() else "cpu"
    )
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA device"):
            learner_device(lc(device="cuda"))


def test_the_device_is_said_as_the_log_and_status_say_it() -> None:
    assert describe(torch.device("cpu"), False) == "cpu, fp32"
    assert describe(torch.device("cpu"), True) == "cpu, bf16 autocast"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_updates_run_on_the_gpu() -> None:
    c = core(device="cuda", prefetch=False)
    assert all(np.isfinite(v) for v in c.update().values())
    assert next(c.learners[0].critics.parameters()).device.type == "cuda"
    assert describe(c.device, c.bf16).startswith(f"{c.device} ({torch.cuda.get_device_name()})")
