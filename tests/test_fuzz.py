"""Fuzz: 10 000 generated messages on every topic a process reads. No process dies, and every
message is counted under a reason (the learner's status `rejected` and workers' accepted
messages; a worker's `received` counts in its metrics)."""

from __future__ import annotations

import contextlib
import json
import random
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from marl_zenoh import bus, codec, control, signing, wire
from marl_zenoh import config as config_mod
from marl_zenoh.specs import env_spec
from tests.helpers import (
    WorkerMetrics,
    fast_learner_args,
    fast_worker_args,
    free_port,
    random_transitions,
    until,
    wait_for,
)

N = 10_000


def mutate(rng: random.Random, data: bytes) -> bytes:
    """One of: a flipped byte, a cut, a splice, random bytes, a random msgpack or JSON value."""
    choice = rng.randrange(7)
    b = bytearray(data)
    if choice == 0 and b:
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        return bytes(b)
    if choice == 1:
        return bytes(b[: rng.randrange(len(b) + 1)])
    if choice == 2 and b:
        i = rng.randrange(len(b))
        return bytes(b[:i] + rng.randbytes(rng.randint(1, 16)) + b[i:])
    if choice == 3:
        return rng.randbytes(rng.randint(0, 64))
    if choice == 4:
        return msgpack.packb(random_value(rng, 3))
    if choice == 5:
        return json.dumps(random_value(rng, 3, json_only=True)).encode()
    return data


def random_value(rng: random.Random, depth: int, json_only: bool = False) -> Any:
    kinds = ["int", "float", "str", "none", "list", "dict"] + ([] if json_only else ["bytes"])
    kind = rng.choice(kinds if depth else kinds[:4])
    if kind == "int":
        return rng.choice([0, -1, 1, 2**62, -(2**63), rng.randint(-1000, 1000)])
    if kind == "float":
        return rng.choice(
            [0.0, 1e308, -1e308, 0.5, float("nan")] if not json_only else [0.5, 1e308]
        )
    if kind == "str":
        return rng.choice(["", "schema", "kind", "weights", "transitions", "x" * 70, "w0"])
    if kind == "bytes":
        return rng.randbytes(rng.randint(0, 32))
    if kind == "list":
        return [random_value(rng, depth - 1, json_only) for _ in range(rng.randint(0, 4))]
    if kind == "dict":
        return {
            rng.choice(
                ["schema", "kind", "n", "seq", "learner", "workers", "reason", "a"]
            ): random_value(rng, depth - 1, json_only)
            for _ in range(rng.randint(0, 4))
        }
    return None


def test_fuzz_every_topic(procs, router, client, endpoint, small_config, tmp_path: Path,
                          secret: signing.Signer) -> None:  # fmt: skip
    learner = procs("learner", fast_learner_args(small_config, endpoint, tmp_path / "run"))
    w0 = procs("w0", fast_worker_args(small_config, endpoint, "w0"))
    metrics = WorkerMetrics(client)
    st = until(client, lambda s: s["updates"] > 10, "training")
    rng = random.Random(0)
    keys = bus.Keys("default")
    spec = env_spec(config_mod.load(small_config).env)

    def send(key: str, template: bytes, publisher: Any) -> None:
        for i in range(N):
            data = mutate(rng, template)
            # Most are signed (so the decoders behind the signature are exercised), some not.
            tag = secret.tag(key, data) if i % 10 else rng.choice([None, rng.randbytes(32)])
            bus.put(publisher, data, tag)

    # Transitions, to the learner.
    good = wire.encode_transitions(
        wire.TransitionMsg(
            "fuzz", "i1", 0, 0, random_transitions(3, spec=spec), [(25, (-1.0,) * spec.n_agents)]
        )
    )
    send(keys.transitions("fuzz"), good, bus.data_publisher(client, keys.transitions("fuzz")))
    # Weights, credit and stop, to the worker, as from a learner that is not the run's.
    weights = wire.encode_weights(
        wire.WeightsMsg(
            10**9, 0, st["spec"], "not-the-learner", {"all": [{"w": np.zeros(3, np.float32)}]}
        )
    )
    send(keys.weights, weights, bus.data_publisher(client, keys.weights))  # BLOCK: all arrive
    credit = control.encode_json({"learner": "not-the-learner", "workers": {"w0": [1, 10**6]}})
    send(keys.ctl("credit"), credit, bus.data_publisher(client, keys.ctl("credit")))
    stop = control.encode_json({"reason": "fuzz", "learner": "not-the-learner"})
    send(keys.ctl("stop"), stop, bus.data_publisher(client, keys.ctl("stop")))
    # Liveliness: odd worker names.
    tokens = [bus.declare_token(client, keys.alive("worker", name))
              for name in ["a" * 65, "ok-1", "x.y", "-", "_" * 64]]  # fmt: skip

    seen: dict[str, Any] = {}

    def learner_counted() -> dict[str, Any] | None:
        replies = bus.query(client, keys.status)  # may be slow while the flood drains
        if not replies:
            return None
        s = control.decode_status(replies[0][1])
        # Every message taken in is accepted (a worker's `messages` and `hellos`) or refused by
        # reason; `bad_name` is the one liveliness token refused below, not a message.
        accepted = sum(w["messages"] + w["hellos"] for w in s["workers"].values())
        counted = sum(s["rejected"].values()) - s["rejected"].get("bad_name", 0) + accepted
        seen.update(rejected=s["rejected"], accepted=accepted, counted=counted,
                    messages_in=s["messages_in"])  # fmt: skip
        w0 = s["workers"]["w0"]
        fuzz_done = s["messages_in"] - w0["messages"] - w0["hellos"] >= N
        token_refused = s["rejected"].get("bad_name", 0) >= 1  # liveliness comes on its own
        return s if fuzz_done and token_refused and counted == s["messages_in"] else None

    try:
        st = wait_for(learner_counted, 60, "the learner to count every fuzz message")
    except AssertionError:
        raise AssertionError(f"counted {seen}") from None
    assert st["rejected"].get("internal", 0) == 0, st["rejected"]
    assert st["rejected"].get("bad_name", 0) == 1  # the 65-character name

    def worker_counted() -> bool:
        return all(
            sum(metrics.received("w0", t).values()) >= N for t in ("weights", "credit", "stop")
        )

    try:
        wait_for(worker_counted, 90, "the worker to count every fuzz message")
    except AssertionError:
        raise AssertionError(f"counted {metrics.latest.get('w0', {}).get('received')}") from None
    for topic in ("weights", "credit", "stop"):
        assert "internal" not in metrics.received("w0", topic)
    assert learner.popen.poll() is None and w0.popen.poll() is None
    before = st["updates"]
    until(client, lambda s: s["updates"] > before + 20, "training after the fuzz", 60)
    for t in tokens:
        t.undeclare()


def test_fuzz_decoders_in_process() -> None:
    """Status replies (monitor, marl up), ctl/scale (marl up), metrics (monitor), and the wire
    decoders themselves: only WireError, never another exception."""
    from marl_zenoh.services.monitor import Watch, render

    rng = random.Random(1)
    spec = env_spec(config_mod.from_dict({}).env)
    good_status = json.dumps({"run": "r", "state": "training", "version": 1, "updates": 1,
        "transitions": 1, "replay_size": 1, "samples_per_insert": 1.0,
        "target_samples_per_insert": 1.0, "updates_per_s": 1.0, "transitions_per_s": 1.0,
        "episodes": 0, "workers": {"w": {"alive": True, "transitions": 1, "last_seq": 0,
        "gaps": 0, "lag": 0.0}}, "rejected": {}, "elapsed_s": 1.0, "env": "e",
        "learner": "l"}).encode()  # fmt: skip
    good_t = wire.encode_transitions(
        wire.TransitionMsg("w", "i", 0, 0, random_transitions(2, spec=spec))
    )
    session = bus.open_router([f"tcp/127.0.0.1:{free_port()}"])  # a real one, no peers
    watch = Watch(session, bus.Keys("r"))
    for _ in range(N):
        for fn, template in [
            (control.decode_status, good_status),
            (control.decode_scale, b'{"workers": 3}'),
            (lambda d: wire.decode_transitions(d, spec), good_t),
        ]:
            with contextlib.suppress(codec.WireError):
                fn(mutate(rng, template))
        record = mutate(rng, b'{"version": 1, "return": -3.0}')
        watch.metrics_in("marl/r/metrics/eval", record, None)
    snap = {"run": "r", "status": None, "metrics": watch.metrics, "topics": {}, "alive": {}}
    assert render(snap)
    assert "internal" not in watch.refused.snapshot()
    session.close()


def _counted(receiver: Any) -> int:
    return sum(receiver.snapshot().values())


def test_every_receive_path_counts_each_message_once_and_never_raises(tmp_path: Path) -> None:
    """Random bytes, an empty message, a valid header under a bogus signature, a message one
    byte over its topic's limit, a valid message on an odd key: every receiver of the learner,
    a worker and the monitor takes each through its pipeline, counts it under exactly one
    outcome or reason, never `internal`, and never raises."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from marl_zenoh.rollout import joint_policy
    from marl_zenoh.roster import resolve
    from marl_zenoh.services.learner import Learner
    from marl_zenoh.services.monitor import Watch
    from marl_zenoh.services.runtime import StopFlag
    from marl_zenoh.services.worker_inbox import Credit, StopInbox, Trust, WeightsInbox

    signer = signing.Signer(b"fuzz secret")
    cfg = config_mod.from_dict({"algo": {"hidden": 8}})
    keys = bus.Keys("r")
    learner = Learner(cfg, keys, tmp_path, session=None)
    learner.signer = signer
    learner.transitions_in.signer = signer
    spec = learner.spec
    trust = Trust(signer)
    weights = WeightsInbox(spec, joint_policy(0, spec, resolve(cfg, spec), "w0"), trust)
    session = bus.open_router([f"tcp/127.0.0.1:{free_port()}"])
    watch = Watch(session, keys)
    receivers = {
        "transitions": learner.transitions_in,
        "learner metrics": learner.metrics_in,
        "credit": Credit("w0", trust).received,
        "stop": StopInbox(StopFlag(), trust).received,
        "weights": weights.received,
        "monitor metrics": watch.metrics_in,
        "monitor weights": watch.weights_in,
        "monitor control": watch.control_in,
        "monitor status": watch.status_in,
    }
    valid = {
        "transitions": wire.encode_transitions(
            wire.TransitionMsg("w0", "i", 0, 0, random_transitions(2, spec=spec))
        ),
        "weights": wire.encode_weights(
            wire.WeightsMsg(1, 0, "d", "l", {"all": [{"w": np.zeros(3, np.float32)}]})
        ),
    }
    header = msgpack.packb({"schema": codec.SCHEMA, "kind": "transitions", "pad": "x"})
    odd_keys = [keys.transitions("w0"), keys.transitions("a" * 300), "marl/r/transitions/é",
                "marl/r/metrics/worker/" + "x" * 200, keys.weights, keys.ctl("stop")]  # fmt: skip

    @settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
    @given(
        name=st.sampled_from(sorted(receivers)),
        key=st.sampled_from(odd_keys),
        form=st.sampled_from(["random", "empty", "header", "oversized", "valid", "mutated"]),
        raw=st.binary(max_size=300),
        tag=st.one_of(st.none(), st.binary(min_size=32, max_size=32)),
    )
    def one(name: str, key: str, form: str, raw: bytes, tag: bytes | None) -> None:
        receiver = receivers[name]
        template = valid.get(name.split()[-1], b'{"a": 1}')
        data = {"random": raw, "empty": b"", "header": header,
                "oversized": b"\x80" * (receiver.max_bytes + 1), "valid": template,
                "mutated": mutate(random.Random(len(raw)), template)}[form]  # fmt: skip
        before = _counted(receiver)
        if form == "oversized":
            receiver.oversize(key, len(data))
        else:
            receiver(key, data, tag)
        assert _counted(receiver) == before + 1, (name, form)
        assert "internal" not in receiver.snapshot(), (name, receiver.snapshot())

    try:
        one()
    finally:
        session.close()
