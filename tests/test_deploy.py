"""Checks of the Zenoh configs shipped in deploy/zenoh, against real Zenoh sessions.

Every test opens its own router on a free loopback port and closes every session it
opens (a callback subscriber keeps the process alive until its session is closed).
Waits are on events with timeouts, never fixed sleeps: a publisher's matching listener
says when the router has told it about the subscriber, and a marker published after
the message under test, from the same session on the same priority, says that the
message under test has been routed or dropped (Zenoh keeps that order per link).
The observer takes both on one subscription: each callback subscriber is served by its
own thread, so two subscriptions may see their samples in either order.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import pytest
import zenoh

from marl_zenoh import bus

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
K8S_DIR = ROOT / "deploy" / "k8s"
JSON5_FILES = sorted(ZENOH_DIR.glob("*.json5"))
ROUTER_FILES = ["router.json5", "router-auth.json5", "router-tls.json5"]
CLIENT_FILES = [
    "client-learner.json5",
    "client-worker.json5",
    "client-monitor.json5",
    "client-tls.json5",
]
ROLES = ["learner", "worker", "monitor"]
BLOCK_WAIT_US = 60_000_000  # transport/link/tx/queue/congestion_control/block/wait_before_close
TIMEOUT_S = 5.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def get(config: zenoh.Config, key: str):
    return json.loads(config.get_json(key))


def put(config: zenoh.Config, key: str, value) -> None:
    config.insert_json5(key, json.dumps(value))


def router_config(name: str, endpoint: str) -> zenoh.Config:
    config = zenoh.Config.from_file(ZENOH_DIR / name)
    put(config, "listen/endpoints", [endpoint])
    # A router waits scouting/delay (500 ms) for peers at open; there are none here.
    put(config, "scouting/delay", 0)
    return config


def client_config(
    endpoint: str,
    base: str | None = None,
    user: str | None = None,
    password: str | None = None,
) -> zenoh.Config:
    """What the program does for a client: a base file, then mode and connect on top."""
    config = zenoh.Config.from_file(ZENOH_DIR / base) if base else zenoh.Config()
    put(config, "mode", "client")
    put(config, "connect/endpoints", [endpoint])
    put(config, "scouting/multicast/enabled", False)
    if user is not None:
        put(config, "transport/auth/usrpwd/user", user)
        put(config, "transport/auth/usrpwd/password", password)
    return config


@contextmanager
def session(config: zenoh.Config) -> Iterator[zenoh.Session]:
    opened = zenoh.open(config)
    try:
        yield opened
    finally:
        opened.close()


def refused(config: zenoh.Config) -> bool:
    """Whether zenoh.open fails with this config (a session that opens is closed again)."""
    try:
        opened = zenoh.open(config)
    except zenoh.ZError:
        return True
    opened.close()
    return False


def wait_matching(entity, timeout: float = TIMEOUT_S) -> bool:
    """Wait until a publisher (or querier) knows of a matching subscriber (or queryable)."""
    event = threading.Event()

    def on_status(status) -> None:
        if status.matching:
            event.set()

    listener = entity.declare_matching_listener(on_status)  # closed when dropped: keep it
    try:
        if entity.matching_status.matching:  # a MatchingStatus object, not a bool
            return True
        return event.wait(timeout)
    finally:
        listener.undeclare()


class Recorder:
    """A subscriber callback that records payloads per key and signals each arrival."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: dict[str, list[str]] = {}
        self.events: dict[str, threading.Event] = {}

    def event(self, key: str) -> threading.Event:
        with self.lock:
            return self.events.setdefault(key, threading.Event())

    def __call__(self, sample) -> None:
        key = str(sample.key_expr)
        with self.lock:
            self.samples.setdefault(key, []).append(sample.payload.to_string())
        self.event(key).set()

    def got(self, key: str) -> list[str]:
        with self.lock:
            return list(self.samples.get(key, []))


def publish_then_mark(
    publisher_session: zenoh.Session,
    key: str,
    marker_key: str,
    recorder: Recorder,
) -> list[str]:
    """Put on `key`, then on `marker_key`; once the marker arrives, say what `key` got."""
    block = zenoh.CongestionControl.BLOCK
    reliable = zenoh.Reliability.RELIABLE
    with (
        publisher_session.declare_publisher(
            key, congestion_control=block, reliability=reliable
        ) as data,
        publisher_session.declare_publisher(
            marker_key, congestion_control=block, reliability=reliable
        ) as marker,
    ):
        assert wait_matching(data), f"no subscriber ever matched {key}"
        assert wait_matching(marker), f"no subscriber ever matched {marker_key}"
        data.put("payload")
        marker.put("marker")
        assert recorder.event(marker_key).wait(TIMEOUT_S), f"marker {marker_key} never arrived"
    return recorder.got(key)


# ---------------------------------------------------------------------------------------
# (a) every shipped config loads, and says what the deployment relies on


def test_the_expected_configs_are_shipped() -> None:
    names = {path.name for path in JSON5_FILES}
    assert set(ROUTER_FILES + CLIENT_FILES) <= names
    assert (ZENOH_DIR / "credentials.txt.example").is_file()


@pytest.mark.parametrize("path", JSON5_FILES, ids=lambda path: path.name)
def test_every_json5_file_loads(path: Path) -> None:
    config = zenoh.Config.from_file(path)
    assert get(config, "scouting/multicast/enabled") is False
    assert get(config, "transport/shared_memory/enabled") is False  # it can drop silently


def test_built_in_configs_turn_shared_memory_off() -> None:
    for config in (bus.router_config(["tcp/127.0.0.1:0"]), bus.client_config(["tcp/127.0.0.1:1"])):
        assert get(config, "transport/shared_memory/enabled") is False


@pytest.mark.parametrize("name", ROUTER_FILES)
def test_router_configs_settings(name: str) -> None:
    config = zenoh.Config.from_file(ZENOH_DIR / name)
    assert get(config, "mode") == "router"
    assert get(config, "adminspace/enabled") is True
    assert get(config, "adminspace/permissions/read") is True
    wait_us = get(config, "transport/link/tx/queue/congestion_control/block/wait_before_close")
    assert wait_us == BLOCK_WAIT_US


@pytest.mark.parametrize("name", CLIENT_FILES)
def test_client_configs_are_clients(name: str) -> None:
    assert get(zenoh.Config.from_file(ZENOH_DIR / name), "mode") == "client"


def test_router_listens_on_7447_and_tls_router_on_7448() -> None:
    plain = zenoh.Config.from_file(ZENOH_DIR / "router.json5")
    tls = zenoh.Config.from_file(ZENOH_DIR / "router-tls.json5")
    assert get(plain, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert get(tls, "listen/endpoints") == ["tls/0.0.0.0:7448"]


def test_example_credentials_match_the_client_configs() -> None:
    lines = (ZENOH_DIR / "credentials.txt.example").read_text().split()
    dictionary = dict(line.split(":", 1) for line in lines)
    assert sorted(dictionary) == sorted(ROLES)
    for role in ROLES:
        config = zenoh.Config.from_file(ZENOH_DIR / f"client-{role}.json5")
        assert get(config, "transport/auth/usrpwd/user") == role
        assert get(config, "transport/auth/usrpwd/password") == dictionary[role]


# ---------------------------------------------------------------------------------------
# (b) router.json5 opens a real router; clients round-trip a BLOCK put through it


def test_router_json5_routes_a_block_put_between_clients() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    recorder = Recorder()
    with ExitStack() as stack:
        stack.enter_context(session(router_config("router.json5", endpoint)))
        subscriber = stack.enter_context(session(client_config(endpoint)))
        publisher = stack.enter_context(session(client_config(endpoint)))
        stack.enter_context(subscriber.declare_subscriber("marl/r/transitions/**", recorder))
        got = publish_then_mark(
            publisher, "marl/r/transitions/w1", "marl/r/transitions/marker", recorder
        )
        assert got == ["payload"]


def test_router_json5_admin_space_lists_the_router() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        router = stack.enter_context(session(router_config("router.json5", endpoint)))
        client = stack.enter_context(session(client_config(endpoint)))
        replies = client.get(f"@/{router.zid()}/router", timeout=TIMEOUT_S)
        keys = [str(reply.ok.key_expr) for reply in replies if reply.ok is not None]
        assert keys == [f"@/{router.zid()}/router"]


# ---------------------------------------------------------------------------------------
# (c) router-auth.json5: credentials and role-based access control


@pytest.fixture
def auth_router(tmp_path: Path) -> Iterator[str]:
    """A router from router-auth.json5 with a dictionary in tmp_path; yields its endpoint."""
    dictionary = tmp_path / "credentials.txt"
    dictionary.write_text("learner:l-secret\nworker:w-secret\nmonitor:m-secret\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = router_config("router-auth.json5", endpoint)
    put(config, "transport/auth/usrpwd/dictionary_file", str(dictionary))
    with session(config):
        yield endpoint


def test_auth_router_does_not_start_without_its_dictionary(tmp_path: Path) -> None:
    config = router_config("router-auth.json5", f"tcp/127.0.0.1:{free_port()}")
    put(config, "transport/auth/usrpwd/dictionary_file", str(tmp_path / "missing.txt"))
    assert refused(config)


PASSWORDS = {"learner": "l-secret", "worker": "w-secret", "monitor": "m-secret"}


def auth_client(endpoint: str, user: str) -> zenoh.Config:
    return client_config(endpoint, f"client-{user}.json5", user, PASSWORDS[user])


@pytest.mark.parametrize(
    ("user", "password"),
    [("worker", "wrong"), ("learner", "w-secret"), ("stranger", "w-secret"), (None, None)],
    ids=["wrong-password", "another-users-password", "unknown-user", "no-credentials"],
)
def test_auth_router_refuses_bad_credentials(auth_router: str, user, password) -> None:
    assert refused(client_config(auth_router, user=user, password=password))


@pytest.mark.parametrize("user", ROLES)
def test_auth_router_accepts_the_right_password(auth_router: str, user: str) -> None:
    with session(auth_client(auth_router, user)) as client:
        assert str(client.zid())


def test_shipped_client_configs_log_in_with_the_example_credentials(tmp_path: Path) -> None:
    dictionary = tmp_path / "credentials.txt"
    shutil.copy(ZENOH_DIR / "credentials.txt.example", dictionary)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = router_config("router-auth.json5", endpoint)
    put(config, "transport/auth/usrpwd/dictionary_file", str(dictionary))
    with session(config):
        for role in ROLES:
            with session(client_config(endpoint, f"client-{role}.json5")):
                pass


# What reaches a monitor subscribed to marl/r/** when `user` puts on `key`. The monitor
# may receive everything, so only the router's ingress rules decide. The marker key is
# one the publishing role may always put on.
ACL_CASES = [
    ("worker", "marl/r/weights", False),
    ("worker", "marl/r/ctl/credit", False),
    ("worker", "marl/r/ctl/stop", False),
    ("worker", "marl/r/learner/status", False),
    ("worker", "marl/r/transitions/w1", True),
    ("learner", "marl/r/weights", True),
    ("learner", "marl/r/ctl/credit", True),
    ("learner", "marl/r/ctl/stop", True),
]


@pytest.mark.parametrize(("user", "key", "delivered"), ACL_CASES)
def test_acl_decides_who_may_publish(auth_router: str, user: str, key: str, delivered) -> None:
    recorder = Recorder()
    with ExitStack() as stack:
        monitor = stack.enter_context(session(auth_client(auth_router, "monitor")))
        publisher = stack.enter_context(session(auth_client(auth_router, user)))
        stack.enter_context(monitor.declare_subscriber("marl/r/**", recorder))
        got = publish_then_mark(publisher, key, f"marl/r/metrics/{user}", recorder)
        assert got == (["payload"] if delivered else [])


def test_acl_forged_weights_are_what_the_check_above_would_see_without_acl(
    tmp_path: Path,
) -> None:
    """The same worker put on weights arrives when access control is off: the denial
    seen in test_acl_decides_who_may_publish is the ACL's doing, not the test's."""
    dictionary = tmp_path / "credentials.txt"
    dictionary.write_text("worker:w-secret\nmonitor:m-secret\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = router_config("router-auth.json5", endpoint)
    put(config, "transport/auth/usrpwd/dictionary_file", str(dictionary))
    put(config, "access_control/enabled", False)
    recorder = Recorder()
    with ExitStack() as stack:
        stack.enter_context(session(config))
        monitor = stack.enter_context(session(auth_client(endpoint, "monitor")))
        worker = stack.enter_context(session(auth_client(endpoint, "worker")))
        stack.enter_context(monitor.declare_subscriber("marl/r/**", recorder))
        got = publish_then_mark(worker, "marl/r/weights", "marl/r/metrics/worker", recorder)
        assert got == ["payload"]


def test_acl_worker_receives_learner_weights_and_reaches_its_status(auth_router: str) -> None:
    recorder = Recorder()
    with ExitStack() as stack:
        learner = stack.enter_context(session(auth_client(auth_router, "learner")))
        worker = stack.enter_context(session(auth_client(auth_router, "worker")))
        stack.enter_context(
            learner.declare_queryable(
                "marl/r/learner/status", lambda query: query.reply(query.key_expr, '{"ok": true}')
            )
        )
        # One subscription: the ACL lets a worker receive weights and ctl/** out of it.
        stack.enter_context(worker.declare_subscriber("marl/r/**", recorder))
        got = publish_then_mark(learner, "marl/r/weights", "marl/r/ctl/credit", recorder)
        assert got == ["payload"]

        querier = stack.enter_context(
            worker.declare_querier("marl/r/learner/status", timeout=TIMEOUT_S)
        )
        assert wait_matching(querier), "the worker never saw the status queryable"
        replies = [reply.ok.payload.to_string() for reply in querier.get() if reply.ok]
        assert replies == ['{"ok": true}']


def test_acl_learner_receives_worker_transitions_and_liveliness(auth_router: str) -> None:
    recorder = Recorder()
    alive = threading.Event()

    def on_alive(sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT and str(sample.key_expr).endswith("/w1"):
            alive.set()

    with ExitStack() as stack:
        learner = stack.enter_context(session(auth_client(auth_router, "learner")))
        worker = stack.enter_context(session(auth_client(auth_router, "worker")))
        monitor = stack.enter_context(session(auth_client(auth_router, "monitor")))
        stack.enter_context(learner.declare_subscriber("marl/r/**", recorder))
        got = publish_then_mark(
            worker, "marl/r/transitions/w1", "marl/r/metrics/worker/w1", recorder
        )
        assert got == ["payload"]

        # What the learner does (history=True) and what `marl monitor` does (a get).
        stack.enter_context(worker.liveliness().declare_token("marl/r/alive/worker/w1"))
        stack.enter_context(
            learner.liveliness().declare_subscriber("marl/r/alive/worker/*", on_alive, history=True)
        )
        assert alive.wait(TIMEOUT_S), "the learner never saw the worker's liveliness token"
        replies = monitor.liveliness().get("marl/r/alive/**", timeout=TIMEOUT_S)
        tokens = {str(reply.ok.key_expr) for reply in replies if reply.ok is not None}
        assert tokens == {"marl/r/alive/worker/w1"}


def test_acl_monitor_reads_the_admin_space_and_status(auth_router: str) -> None:
    with ExitStack() as stack:
        learner = stack.enter_context(session(auth_client(auth_router, "learner")))
        monitor = stack.enter_context(session(auth_client(auth_router, "monitor")))
        stack.enter_context(
            learner.declare_queryable(
                "marl/r/learner/status", lambda query: query.reply(query.key_expr, "{}")
            )
        )
        querier = stack.enter_context(monitor.declare_querier("marl/r/learner/status"))
        assert wait_matching(querier), "the monitor never saw the status queryable"
        assert [reply.ok.payload.to_string() for reply in querier.get() if reply.ok] == ["{}"]
        replies = monitor.get("@/**", timeout=TIMEOUT_S)
        keys = [str(reply.ok.key_expr) for reply in replies if reply.ok is not None]
        assert any(key.endswith("/router") for key in keys), keys


# ---------------------------------------------------------------------------------------
# router-tls.json5 / client-tls.json5 with certificates from make-test-certs.sh


@pytest.fixture
def certs(tmp_path: Path) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    out = tmp_path / "certs"
    subprocess.run(
        ["sh", str(ZENOH_DIR / "make-test-certs.sh"), str(out)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return out


def tls_router(certs: Path, endpoint: str) -> zenoh.Config:
    config = router_config("router-tls.json5", endpoint)
    put(config, "transport/link/tls/root_ca_certificate", str(certs / "ca.pem"))
    put(config, "transport/link/tls/listen_certificate", str(certs / "router.pem"))
    put(config, "transport/link/tls/listen_private_key", str(certs / "router-key.pem"))
    return config


def tls_client(certs: Path, endpoint: str, name: str | None = "client") -> zenoh.Config:
    config = client_config(endpoint, "client-tls.json5")
    put(config, "transport/link/tls/root_ca_certificate", str(certs / "ca.pem"))
    cert = str(certs / f"{name}.pem") if name else None
    key = str(certs / f"{name}-key.pem") if name else None
    put(config, "transport/link/tls/connect_certificate", cert)
    put(config, "transport/link/tls/connect_private_key", key)
    return config


def test_tls_router_routes_between_mtls_clients(certs: Path) -> None:
    endpoint = f"tls/localhost:{free_port()}"
    recorder = Recorder()
    with ExitStack() as stack:
        stack.enter_context(session(tls_router(certs, endpoint)))
        subscriber = stack.enter_context(session(tls_client(certs, endpoint, "learner")))
        publisher = stack.enter_context(session(tls_client(certs, endpoint, "worker")))
        stack.enter_context(subscriber.declare_subscriber("marl/r/transitions/**", recorder))
        got = publish_then_mark(
            publisher, "marl/r/transitions/w1", "marl/r/transitions/marker", recorder
        )
        assert got == ["payload"]


def test_tls_router_refuses_a_client_without_certificate(certs: Path) -> None:
    endpoint = f"tls/localhost:{free_port()}"
    with session(tls_router(certs, endpoint)):
        assert refused(tls_client(certs, endpoint, name=None))
        assert not refused(tls_client(certs, endpoint, name="worker"))


def test_tls_router_refuses_plain_tcp(certs: Path) -> None:
    port = free_port()
    with session(tls_router(certs, f"tls/localhost:{port}")):
        assert refused(client_config(f"tcp/127.0.0.1:{port}"))


# ---------------------------------------------------------------------------------------
# deploy/k8s/configmap.yaml holds copies of repository files


def configmap_entries(text: str) -> dict[str, str]:
    """The `  key: |` block scalars (body indented by 4) of a ConfigMap's `data:`."""
    entries: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in text.splitlines()[text.splitlines().index("data:") + 1 :]:
        if current is not None and (line.startswith("    ") or not line.strip()):
            current.append(line[4:])
        elif line.startswith("  ") and line.rstrip().endswith(": |"):
            current = entries.setdefault(line.strip()[: -len(": |")], [])
        else:
            current = None
    return {name: "\n".join(body).rstrip("\n") + "\n" for name, body in entries.items()}


@pytest.mark.parametrize(
    ("entry", "source"),
    [
        ("simple_speaker_listener.toml", ROOT / "configs" / "simple_speaker_listener.toml"),
        ("router.json5", ZENOH_DIR / "router.json5"),
    ],
)
def test_k8s_configmap_holds_current_copies(entry: str, source: Path) -> None:
    if not source.is_file():
        pytest.skip(f"{source} does not exist")
    entries = configmap_entries((K8S_DIR / "configmap.yaml").read_text())
    assert entry in entries, f"configmap.yaml has no {entry}"
    assert entries[entry] == source.read_text().rstrip("\n") + "\n", (
        f"deploy/k8s/configmap.yaml holds an old copy of {source.relative_to(ROOT)}; "
        "regenerate it (see the head of configmap.yaml)"
    )
