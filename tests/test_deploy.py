"""Checks of the Zenoh configs shipped in deploy/zenoh, against real Zenoh sessions.

Every test opens its own router on a free loopback port and closes every session it
opens (a callback subscriber keeps the process alive until its session is closed).
Waits are on events with timeouts, never fixed sleeps: a publisher's matching listener
says when the router has told it about the subscriber, and a marker published after
the message under test, from the same session on the same priority, says that the
message under test has been routed or dropped (Zenoh keeps that order per link).
The observer takes both on one subscription: each callback subscriber is served by its
own thread, so two subscriptions may see their samples in either order.

The tests that open a router (a Zenoh session in router mode, here in the test's process) are
marked `process`, as the runs of `marl` processes are; those that read and generate files are
in the fast tier.
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import pytest
import zenoh

from marl_zenoh import bus

ROOT = Path(__file__).resolve().parents[1]
DEPLOY_DIR = ROOT / "deploy"
ZENOH_DIR = DEPLOY_DIR / "zenoh"
K8S_DIR = DEPLOY_DIR / "k8s"
COMPOSE_FILE = DEPLOY_DIR / "docker" / "compose.yaml"
MAKE_ROUTER_AUTH = ZENOH_DIR / "make-router-auth.py"
MAKE_SECRETS = DEPLOY_DIR / "make-secrets.sh"
JSON5_FILES = sorted(ZENOH_DIR.glob("*.json5"))
ROUTER_FILES = ["router.json5", "router-auth.json5", "router-tls.json5"]
CLIENT_FILES = [
    "client-learner.json5",
    "client-worker.json5",
    "client-evaluator.json5",
    "client-monitor.json5",
    "client-tls.json5",
]
ROLES = ["learner", "worker", "evaluator", "monitor"]
RUN = "default"  # the run deploy/zenoh/router-auth.json5 is made for
# What deploy/make-secrets.sh writes: the bundle the compose and Kubernetes files mount, with
# its default 4 worker slots, each its own login. The shipped router-auth.json5 has the same
# slots (make-router-auth.py's default).
SLOTS = [f"w{i}" for i in range(4)]
# The login each role's tests use; a worker's is slot w1's, which may write only w1's keys.
WORKER = f"worker-w1@{RUN}"
LOGINS = {"learner": f"learner@{RUN}", "worker": WORKER, "evaluator": f"evaluator@{RUN}",
          "monitor": f"monitor@{RUN}"}  # fmt: skip
BUNDLE = (
    {"router-auth.json5", "credentials.txt", "run.secret"}
    | {f"client-{role}.json5" for role in ROLES if role != "worker"}
    | {f"client-worker-{w}.json5" for w in SLOTS}
)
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


def query(client: zenoh.Session, selector: str) -> list[tuple[str, str]] | None:
    """A get's (key, payload) replies, or None if it did not complete within TIMEOUT_S.
    Replies go to a callback and the wait is Python's: iterating a get's channel can block past
    its timeout (seen on a router's get of its own admin space, forever), and a blocked
    iteration cannot be interrupted."""
    replies: list[tuple[str, str]] = []
    done = threading.Event()

    def on_reply(reply) -> None:
        if reply.ok is not None:
            replies.append((str(reply.ok.key_expr), reply.ok.payload.to_string()))

    client.get(selector, zenoh.handlers.Callback(on_reply, done.set), timeout=TIMEOUT_S)
    return list(replies) if done.wait(TIMEOUT_S + 1.0) else None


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
        recorder.event(marker_key).clear()  # a marker of an earlier call has arrived already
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
    assert MAKE_ROUTER_AUTH.is_file() and MAKE_SECRETS.is_file()
    assert not (DEPLOY_DIR / "docker" / "compose.auth.yaml").exists()  # auth is the default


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
    """One line per user of the shipped router config: a login per worker slot, none shared;
    the shipped worker file is slot w0's."""
    lines = (ZENOH_DIR / "credentials.txt.example").read_text().split()
    dictionary = dict(line.split(":", 1) for line in lines)
    assert list(dictionary) == users_of("--run", RUN)
    assert f"worker@{RUN}" not in dictionary
    for role in ROLES:
        user = f"worker-w0@{RUN}" if role == "worker" else f"{role}@{RUN}"
        config = zenoh.Config.from_file(ZENOH_DIR / f"client-{role}.json5")
        assert get(config, "transport/auth/usrpwd/user") == user
        assert get(config, "transport/auth/usrpwd/password") == dictionary[user]


# ---------------------------------------------------------------------------------------
# (b) router.json5 opens a real router; clients round-trip a BLOCK put through it


@pytest.mark.process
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


@pytest.mark.process
def test_router_json5_admin_space_lists_the_router() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        router = stack.enter_context(session(router_config("router.json5", endpoint)))
        client = stack.enter_context(session(client_config(endpoint)))
        replies = query(client, f"@/{router.zid()}/router")
        assert replies is not None, "the router's admin space never answered"
        assert [key for key, _ in replies] == [f"@/{router.zid()}/router"]


# ---------------------------------------------------------------------------------------
# (c) router-auth.json5: credentials and per-run, per-role access control


def make_router_auth(*args: str) -> str:
    """The output of deploy/zenoh/make-router-auth.py with these arguments."""
    out = subprocess.run(
        [sys.executable, str(MAKE_ROUTER_AUTH), *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return out.stdout


def password(user: str) -> str:
    return f"pw-{user}"


def dictionary_for(tmp_path: Path, users: list[str]) -> Path:
    path = tmp_path / "credentials.txt"
    path.write_text("".join(f"{u}:{password(u)}\n" for u in users))
    return path


def users_of(*args: str) -> list[str]:
    return make_router_auth("--users", *args).split()


OBSERVER = "observer"


def add_observer(config: zenoh.Config) -> None:
    """A test-only user that may subscribe to and receive everything: the witness for keys that
    no shipped role may read from a publisher's link (another run's, say)."""
    acl = json.loads(config.get_json("access_control"))
    acl["rules"] += [
        {"id": "observe", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber"], "key_exprs": ["**"]},
        {"id": "observed", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete"], "key_exprs": ["**"]},
    ]  # fmt: skip
    acl["subjects"].append({"id": OBSERVER, "usernames": [OBSERVER]})
    acl["policies"].append({"rules": ["observe", "observed"], "subjects": [OBSERVER]})
    put(config, "access_control", acl)


def auth_router_config(tmp_path: Path, text: str, users: list[str], endpoint: str) -> zenoh.Config:
    """A router from a router-auth config's text, with a dictionary in tmp_path for `users`."""
    path = tmp_path / "router-auth.json5"
    path.write_text(text)
    config = router_config(str(path), endpoint)
    put(config, "transport/auth/usrpwd/dictionary_file", str(dictionary_for(tmp_path, users)))
    return config


@pytest.fixture
def auth_router(tmp_path: Path) -> Iterator[str]:
    """A router from the shipped router-auth.json5 with a dictionary in tmp_path holding every
    role of the run plus the test's observer; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    users = [*users_of("--run", RUN), OBSERVER]
    text = (ZENOH_DIR / "router-auth.json5").read_text()
    config = auth_router_config(tmp_path, text, users, endpoint)
    add_observer(config)
    with session(config):
        yield endpoint


def test_router_auth_json5_is_the_generators_output() -> None:
    """The shipped file is make-router-auth.py's for the run `default`: edit the script."""
    assert (ZENOH_DIR / "router-auth.json5").read_text() == make_router_auth("--run", RUN), (
        "deploy/zenoh/router-auth.json5 differs from its generator's output; regenerate it: "
        "python3 deploy/zenoh/make-router-auth.py --run default -o deploy/zenoh/router-auth.json5"
    )


def test_the_generators_default_is_one_login_per_worker_slot() -> None:
    """No login shared by the workers unless asked for: the slots of make-secrets.sh, w0 to
    w3, or --slots N; the shared worker@RUN only with --shared-workers."""
    slots = [f"worker-{w}@{RUN}" for w in SLOTS]
    assert users_of("--run", RUN) == [f"learner@{RUN}", *slots, f"evaluator@{RUN}",
                                      f"monitor@{RUN}"]  # fmt: skip
    assert make_router_auth("--run", RUN) == make_router_auth(
        "--run", RUN, "--workers", f"{RUN}={','.join(SLOTS)}"
    ).replace(f" --workers {RUN}={','.join(SLOTS)}", "")
    assert users_of("--run", RUN, "--slots", "2")[1:3] == [f"worker-w0@{RUN}", f"worker-w1@{RUN}"]
    assert users_of("--run", RUN, "--shared-workers")[1] == f"worker@{RUN}"
    # The header says how the file was made, so the test above can compare.
    assert "make-router-auth.py --run default --slots 2\n" in make_router_auth("--slots", "2")


@pytest.mark.parametrize(
    "args",
    [
        ["--run", "a/b"],
        ["--run", "*"],
        ["--workers", "default=w/1"],
        ["--workers", "**=w1"],
        ["--workers", "default"],
    ],
    ids=["slash-in-run", "wildcard-run", "slash-in-worker", "wildcard-workers-run", "no-ids"],
)
def test_generator_refuses_names_unsafe_in_key_expressions(args: list[str]) -> None:
    out = subprocess.run(
        [sys.executable, str(MAKE_ROUTER_AUTH), *args], capture_output=True, text=True, timeout=60
    )
    assert out.returncode != 0 and out.stderr.strip()


def test_acl_keys_have_no_variables() -> None:
    """Why per-worker scoping needs one user per worker: Zenoh refuses `${...}` in a rule's key."""
    config = zenoh.Config.from_file(ZENOH_DIR / "router-auth.json5")
    rules = json.loads(config.get_json("access_control/rules"))
    rules[0]["key_exprs"] = ["marl/default/transitions/${username}"]
    with pytest.raises(zenoh.ZError, match=r"\$"):
        put(config, "access_control/rules", rules)


WRITES = {"put", "delete", "liveliness_token", "declare_queryable", "reply"}


def acl_table(config: zenoh.Config) -> dict[str, dict[str, set[str]]]:
    """Per username, per ingress message kind, the key expressions it may send."""
    acl = json.loads(config.get_json("access_control"))
    rules = {rule["id"]: rule for rule in acl["rules"]}
    subjects = {subject["id"]: subject["usernames"] for subject in acl["subjects"]}
    table: dict[str, dict[str, set[str]]] = {}
    for policy in acl["policies"]:
        for subject in policy["subjects"]:
            for name in subjects[subject]:
                for rule in (rules[r] for r in policy["rules"]):
                    assert rule["permission"] == "allow"
                    if "ingress" in rule["flows"]:
                        for message in rule["messages"]:
                            kinds = table.setdefault(name, {}).setdefault(message, set())
                            kinds.update(rule["key_exprs"])
    return table


def writes(table: dict[str, dict[str, set[str]]], user: str) -> dict[str, set[str]]:
    return {m: keys for m, keys in table.get(user, {}).items() if m in WRITES}


# The ACL table of docs/robustness.md and deploy/zenoh/README.md: what each user of the run may
# send that changes the run (P = marl/default). Reads are checked below to stay in the run.
P = f"marl/{RUN}"
SHIPPED_WRITES = {
    f"learner@{RUN}": {
        "put": {f"{P}/weights", f"{P}/ctl/*", f"{P}/metrics/learner"},
        "delete": {f"{P}/weights", f"{P}/ctl/*", f"{P}/metrics/learner"},
        "liveliness_token": {f"{P}/alive/learner/*"},
        "declare_queryable": {f"{P}/weights", f"{P}/learner/status"},
        "reply": {f"{P}/weights", f"{P}/learner/status"},
    },
    **{
        f"worker-{w}@{RUN}": {
            "put": {f"{P}/transitions/{w}", f"{P}/metrics/worker/{w}"},
            "liveliness_token": {f"{P}/alive/worker/{w}"},
        }
        for w in SLOTS
    },
    f"evaluator@{RUN}": {
        "put": {f"{P}/metrics/eval"},
        "liveliness_token": {f"{P}/alive/evaluator/*"},
    },
    f"monitor@{RUN}": {},
}


def test_acl_table_of_the_shipped_config() -> None:
    table = acl_table(zenoh.Config.from_file(ZENOH_DIR / "router-auth.json5"))
    assert set(table) == set(SHIPPED_WRITES)
    for user, expected in SHIPPED_WRITES.items():
        assert writes(table, user) == expected, user
    # Every key any user may send or ask for is its own run's (the monitor also reads the
    # router's admin space, which holds no run data).
    for user, kinds in table.items():
        for message, keys in kinds.items():
            allowed_outside = {"@/**"} if (user, message) == (f"monitor@{RUN}", "query") else set()
            assert {k for k in keys if not k.startswith(f"{P}/")} == allowed_outside, (
                user,
                message,
            )


def test_acl_per_worker_users_write_only_their_own_keys() -> None:
    table = acl_table(zenoh.Config.from_json5(make_router_auth("--workers", f"{RUN}=w1,w2")))
    assert f"worker@{RUN}" not in table and f"worker-w0@{RUN}" not in table  # only these ids
    for w in ("w1", "w2"):
        assert writes(table, f"worker-{w}@{RUN}") == {
            "put": {f"{P}/transitions/{w}", f"{P}/metrics/worker/{w}"},
            "liveliness_token": {f"{P}/alive/worker/{w}"},
        }
    assert users_of("--run", RUN, "--workers", f"{RUN}=w1,w2") == [
        f"learner@{RUN}", f"worker-w1@{RUN}", f"worker-w2@{RUN}", f"evaluator@{RUN}",
        f"monitor@{RUN}",
    ]  # fmt: skip


@pytest.mark.process
def test_auth_router_does_not_start_without_its_dictionary(tmp_path: Path) -> None:
    config = router_config("router-auth.json5", f"tcp/127.0.0.1:{free_port()}")
    put(config, "transport/auth/usrpwd/dictionary_file", str(tmp_path / "missing.txt"))
    assert refused(config)


def auth_client(endpoint: str, user: str, base: str | None = None) -> zenoh.Config:
    role = user.split("@")[0].split("-")[0]
    base = base or (f"client-{role}.json5" if role in ROLES else None)
    return client_config(endpoint, base, user, password(user))


@pytest.mark.process
@pytest.mark.parametrize(
    ("user", "password_"),
    [
        (WORKER, "wrong"),
        (f"learner@{RUN}", password(WORKER)),
        ("stranger", password(WORKER)),
        ("worker-w1", password(WORKER)),
        (f"worker@{RUN}", password(f"worker@{RUN}")),
        (None, None),
    ],
    ids=[
        "wrong-password",
        "another-users-password",
        "unknown-user",
        "role-without-run",
        "shared-worker-login",
        "no-credentials",
    ],
)
def test_auth_router_refuses_bad_credentials(auth_router: str, user, password_) -> None:
    assert refused(client_config(auth_router, user=user, password=password_))


@pytest.mark.process
@pytest.mark.parametrize("role", ROLES)
def test_auth_router_accepts_the_right_password(auth_router: str, role: str) -> None:
    with session(auth_client(auth_router, LOGINS[role])) as client:
        assert str(client.zid())


@pytest.mark.process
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


# What reaches the run's learner, subscribed to all of marl/default/**, when `user` puts on
# `key`. The learner may receive everything of its run, so only the router's ingress rules
# decide. The marker is a key the publishing user may always put on.
MARKERS = {
    "worker": f"{P}/metrics/worker/w1",
    "evaluator": f"{P}/metrics/eval",
    "learner": f"{P}/metrics/learner",
}
ACL_CASES = [
    ("worker", f"{P}/transitions/w1", True),
    ("worker", f"{P}/transitions/w2", False),  # another slot's id
    ("worker", f"{P}/metrics/worker/w2", False),
    ("worker", f"{P}/weights", False),
    ("worker", f"{P}/ctl/credit", False),
    ("worker", f"{P}/ctl/stop", False),
    ("worker", f"{P}/ctl/scale", False),
    ("worker", f"{P}/learner/status", False),
    ("worker", f"{P}/metrics/learner", False),
    ("worker", f"{P}/metrics/eval", False),
    ("evaluator", f"{P}/transitions/w1", False),
    ("evaluator", f"{P}/weights", False),
    ("evaluator", f"{P}/ctl/stop", False),
    ("learner", f"{P}/weights", True),
    ("learner", f"{P}/ctl/credit", True),
    ("learner", f"{P}/ctl/stop", True),
    ("learner", f"{P}/ctl/scale", True),
    ("learner", f"{P}/transitions/w1", False),
]


@pytest.mark.process
@pytest.mark.parametrize(("role", "key", "delivered"), ACL_CASES)
def test_acl_decides_who_may_publish(auth_router: str, role: str, key: str, delivered) -> None:
    recorder = Recorder()
    with ExitStack() as stack:
        learner = stack.enter_context(session(auth_client(auth_router, f"learner@{RUN}")))
        publisher = stack.enter_context(session(auth_client(auth_router, LOGINS[role])))
        stack.enter_context(learner.declare_subscriber(f"{P}/**", recorder))
        got = publish_then_mark(publisher, key, MARKERS[role], recorder)
        assert got == (["payload"] if delivered else [])


@pytest.mark.process
def test_acl_forged_weights_are_what_the_check_above_would_see_without_acl(
    tmp_path: Path,
) -> None:
    """The same worker put on weights arrives when access control is off: the denial
    seen in test_acl_decides_who_may_publish is the ACL's doing, not the test's."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = auth_router_config(
        tmp_path,
        (ZENOH_DIR / "router-auth.json5").read_text(),
        [WORKER, f"learner@{RUN}"],
        endpoint,
    )
    put(config, "access_control/enabled", False)
    recorder = Recorder()
    with ExitStack() as stack:
        stack.enter_context(session(config))
        learner = stack.enter_context(session(auth_client(endpoint, f"learner@{RUN}")))
        worker = stack.enter_context(session(auth_client(endpoint, WORKER)))
        stack.enter_context(learner.declare_subscriber(f"{P}/**", recorder))
        got = publish_then_mark(worker, f"{P}/weights", MARKERS["worker"], recorder)
        assert got == ["payload"]


def probe_until(sender: zenoh.Session, key: str, *recorders: Recorder, before=()) -> None:
    """Put `before`'s keys, then `key`, until every recorder has `key`. One session's
    declarations take effect in order and one sender's puts arrive in order, so by then every
    subscription its holder declared earlier is decided, and each of the last round's `before`
    probes that could reach it has. (Not the router's admin space: a router session's get of
    its own admin space can block for ever, and did, in about one run in three.)"""
    block = zenoh.CongestionControl.BLOCK
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        for earlier in before:
            sender.put(earlier, "probe", congestion_control=block)
        sender.put(key, "probe", congestion_control=block)
        if all(r.event(key).wait(0.05) for r in recorders):
            return
        assert time.monotonic() < deadline, f"{key} never reached every subscriber"


def hostile_put(client: zenoh.Session, key: str, value: str) -> None:
    """A put sent whether or not the client knows of a subscriber (a declared publisher would
    send nothing towards a run whose subscribers it may not see: a hostile client would)."""
    client.put(key, value, congestion_control=zenoh.CongestionControl.BLOCK)


@pytest.fixture
def two_runs(tmp_path: Path) -> Iterator[tuple[str, zenoh.Session]]:
    """A router made by make-router-auth.py for the runs `default` and `other`, plus the
    observer; yields its endpoint and the router's own session."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["--run", RUN, "--run", "other"]
    config = auth_router_config(
        tmp_path, make_router_auth(*args), [*users_of(*args), OBSERVER], endpoint
    )
    add_observer(config)
    with session(config) as router:
        yield endpoint, router


@pytest.mark.process
@pytest.mark.parametrize(
    ("user", "key"),
    [
        (WORKER, "marl/other/transitions/w1"),
        (WORKER, "marl/other/metrics/worker/w1"),
        (f"learner@{RUN}", "marl/other/weights"),
        (f"learner@{RUN}", "marl/other/ctl/stop"),
    ],
)
def test_acl_no_credential_writes_another_runs_keys(two_runs, user: str, key: str) -> None:
    """A user of run `default` is refused on run `other`'s keys: the observer (who receives
    everything) gets the marker the user put on its own run after it, and not the put; the
    same put from run `other`'s own user reaches the observer and that run's learner."""
    endpoint, router = two_runs
    marker = MARKERS[user.split("@")[0].split("-")[0]]
    observed = Recorder()
    theirs = Recorder()
    with ExitStack() as stack:
        observer = stack.enter_context(session(auth_client(endpoint, OBSERVER)))
        other_learner = stack.enter_context(session(auth_client(endpoint, "learner@other")))
        stack.enter_context(observer.declare_subscriber("marl/**", observed))
        stack.enter_context(other_learner.declare_subscriber("marl/other/**", theirs))
        probe_until(router, "marl/other/probe", observed, theirs)  # both subscriptions taken

        forger = stack.enter_context(session(auth_client(endpoint, user)))
        hostile_put(forger, key, "forged")
        hostile_put(forger, marker, "marker")
        assert observed.event(marker).wait(TIMEOUT_S), "the observer never got the marker"
        assert observed.got(key) == []

        own = stack.enter_context(session(auth_client(endpoint, user.replace(RUN, "other"))))
        hostile_put(own, key, "payload")
        assert observed.event(key).wait(TIMEOUT_S), f"{key} never arrived from its own run"
        assert theirs.event(key).wait(TIMEOUT_S), f"run other's learner never got {key}"
        assert observed.got(key) == theirs.got(key) == ["payload"]


# A key each subscription of the read test matches and its case's allowed one does not.
PROBES = {
    "marl/other/**": "marl/other/probe",
    "marl/**": "marl/elsewhere/probe",
    "marl/*/weights": "marl/other/weights",
    "marl/other/weights": "marl/other/weights",
    f"{P}/transitions/*": f"{P}/transitions/probe",
    f"{P}/**": f"{P}/metrics/probe",
    "@/**": "@/probe",
    f"{P}/weights": f"{P}/weights",
}


@pytest.mark.process
@pytest.mark.parametrize(
    ("user", "refused", "allowed"),
    [
        (f"learner@{RUN}", ["marl/other/**", "marl/**", "marl/*/weights"], f"{P}/**"),
        (WORKER, ["marl/other/weights", f"{P}/transitions/*", f"{P}/**"], f"{P}/weights"),
        (f"monitor@{RUN}", ["marl/other/**", "marl/**", "@/**"], f"{P}/**"),
    ],
    ids=["learner", "worker", "monitor"],
)
def test_acl_no_credential_reads_another_runs_keys(two_runs, user, refused, allowed) -> None:
    """Nothing reaches a subscription outside the user's rules: another run's keys, or all runs
    at once, are refused (and a worker may not read the transitions of its own run). The router
    puts a key that only each refused subscription matches, then one the allowed subscription
    matches, until the latter arrives: by then none of the former may have."""
    endpoint, router = two_runs
    got = Recorder()
    with session(auth_client(endpoint, user)) as client:
        for key in [*refused, allowed]:
            client.declare_subscriber(key, got)  # undeclared at close
        probes = [PROBES[key] for key in refused]
        probe_until(router, PROBES[allowed], got, before=probes)
        assert [key for key in probes if got.got(key)] == []


class Tokens:
    """A liveliness subscriber's samples, in order, with a wait for the n-th."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.seen: list[tuple[str, str]] = []

    def __call__(self, sample) -> None:
        kind = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
        with self.cond:
            self.seen.append((kind, str(sample.key_expr)))
            self.cond.notify_all()

    def wait(self, n: int) -> list[tuple[str, str]]:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.seen) >= n, TIMEOUT_S), self.seen
            return list(self.seen)


@pytest.mark.process
def test_acl_per_worker_credentials(tmp_path: Path) -> None:
    """With --workers, worker-w1 writes transitions/w1 and its token, never w2's."""
    args = ["--run", RUN, "--workers", f"{RUN}=w1,w2"]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = auth_router_config(tmp_path, make_router_auth(*args), users_of(*args), endpoint)
    recorder = Recorder()
    tokens = Tokens()
    with ExitStack() as stack:
        stack.enter_context(session(config))
        learner = stack.enter_context(session(auth_client(endpoint, f"learner@{RUN}")))
        w1 = stack.enter_context(
            session(auth_client(endpoint, f"worker-w1@{RUN}", "client-worker.json5"))
        )
        stack.enter_context(learner.declare_subscriber(f"{P}/**", recorder))
        mark = f"{P}/metrics/worker/w1"
        assert publish_then_mark(w1, f"{P}/transitions/w2", mark, recorder) == []
        assert publish_then_mark(w1, f"{P}/metrics/worker/w2", mark, recorder) == []
        assert publish_then_mark(w1, f"{P}/transitions/w1", mark, recorder) == ["payload"]

        # Tokens, in order on one link: w1 (taken: the learner's subscription is in place, with
        # history in case the token came first), w1 withdrawn, w2 (refused), w1 again. Had w2's
        # been taken, it would come before the last w1.
        alive = learner.liveliness().declare_subscriber(f"{P}/alive/worker/*", tokens, history=True)
        stack.enter_context(alive)
        first = w1.liveliness().declare_token(f"{P}/alive/worker/w1")
        tokens.wait(1)
        first.undeclare()
        tokens.wait(2)
        stack.enter_context(w1.liveliness().declare_token(f"{P}/alive/worker/w2"))
        stack.enter_context(w1.liveliness().declare_token(f"{P}/alive/worker/w1"))
        w1_key = f"{P}/alive/worker/w1"
        assert tokens.wait(3) == [("put", w1_key), ("delete", w1_key), ("put", w1_key)]


@pytest.mark.process
def test_acl_worker_cannot_pose_as_learner_or_other_workers(auth_router: str) -> None:
    """Under the shipped config a worker slot's login declares only its own token: a learner
    token (it would keep the real learner from starting), an evaluator's, another slot's, or
    any number of made-up worker ids are refused. Tokens from one link arrive in order, so
    its own token's withdrawal, declared after them, comes after any that had been taken."""
    tokens = Tokens()
    with ExitStack() as stack:
        learner = stack.enter_context(session(auth_client(auth_router, f"learner@{RUN}")))
        worker = stack.enter_context(session(auth_client(auth_router, WORKER)))
        alive = learner.liveliness().declare_subscriber(f"{P}/alive/**", tokens, history=True)
        stack.enter_context(alive)
        own = worker.liveliness().declare_token(f"{P}/alive/worker/w1")
        tokens.wait(1)
        forged = [f"{P}/alive/learner/fake", f"{P}/alive/evaluator/fake", f"{P}/alive/worker/w0"]
        forged += [f"{P}/alive/worker/ghost{i}" for i in range(100)]
        for key in forged:
            stack.enter_context(worker.liveliness().declare_token(key))
        own.undeclare()
        w1 = f"{P}/alive/worker/w1"
        assert tokens.wait(2) == [("put", w1), ("delete", w1)]


@pytest.mark.process
def test_acl_worker_receives_learner_weights_and_reaches_its_status(auth_router: str) -> None:
    with ExitStack() as stack:
        learner = stack.enter_context(session(auth_client(auth_router, f"learner@{RUN}")))
        worker = stack.enter_context(session(auth_client(auth_router, WORKER)))
        stack.enter_context(
            learner.declare_queryable(
                f"{P}/learner/status", lambda query: query.reply(query.key_expr, '{"ok": true}')
            )
        )
        # What a worker subscribes to, each key on its own (a rule must include the key).
        for key in (f"{P}/weights", f"{P}/ctl/credit", f"{P}/ctl/stop"):
            recorder = Recorder()
            stack.enter_context(worker.declare_subscriber(key, recorder))
            with learner.declare_publisher(key) as publisher:
                assert wait_matching(publisher), f"the learner never saw the worker's {key}"
                publisher.put("payload")
            assert recorder.event(key).wait(TIMEOUT_S), f"the worker never got {key}"
            assert recorder.got(key) == ["payload"]

        querier = stack.enter_context(
            worker.declare_querier(f"{P}/learner/status", timeout=TIMEOUT_S)
        )
        assert wait_matching(querier), "the worker never saw the status queryable"
        replies = [reply.ok.payload.to_string() for reply in querier.get() if reply.ok]
        assert replies == ['{"ok": true}']


@pytest.mark.process
def test_acl_learner_receives_worker_transitions_and_liveliness(auth_router: str) -> None:
    recorder = Recorder()
    alive = threading.Event()

    def on_alive(sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT and str(sample.key_expr).endswith("/w1"):
            alive.set()

    with ExitStack() as stack:
        learner = stack.enter_context(session(auth_client(auth_router, f"learner@{RUN}")))
        worker = stack.enter_context(session(auth_client(auth_router, WORKER)))
        monitor = stack.enter_context(session(auth_client(auth_router, f"monitor@{RUN}")))
        stack.enter_context(learner.declare_subscriber(f"{P}/**", recorder))
        got = publish_then_mark(worker, f"{P}/transitions/w1", MARKERS["worker"], recorder)
        assert got == ["payload"]

        # What the learner does (history=True) and what `marl monitor` does (a get).
        stack.enter_context(worker.liveliness().declare_token(f"{P}/alive/worker/w1"))
        stack.enter_context(
            learner.liveliness().declare_subscriber(f"{P}/alive/worker/*", on_alive, history=True)
        )
        assert alive.wait(TIMEOUT_S), "the learner never saw the worker's liveliness token"
        replies = monitor.liveliness().get(f"{P}/alive/**", timeout=TIMEOUT_S)
        tokens = {str(reply.ok.key_expr) for reply in replies if reply.ok is not None}
        assert tokens == {f"{P}/alive/worker/w1"}


@pytest.mark.process
def test_acl_monitor_reads_metrics_but_not_transitions(auth_router: str) -> None:
    """A stopped monitor must not hold workers back: it never receives their BLOCK puts."""
    recorder = Recorder()
    with ExitStack() as stack:
        monitor = stack.enter_context(session(auth_client(auth_router, f"monitor@{RUN}")))
        worker = stack.enter_context(session(auth_client(auth_router, WORKER)))
        stack.enter_context(monitor.declare_subscriber(f"{P}/**", recorder))
        got = publish_then_mark(worker, f"{P}/transitions/w1", MARKERS["worker"], recorder)
        assert got == []
        assert recorder.got(MARKERS["worker"]) == ["marker"]


@pytest.mark.process
def test_acl_monitor_reads_the_admin_space_and_status(auth_router: str) -> None:
    with ExitStack() as stack:
        learner = stack.enter_context(session(auth_client(auth_router, f"learner@{RUN}")))
        monitor = stack.enter_context(session(auth_client(auth_router, f"monitor@{RUN}")))
        stack.enter_context(
            learner.declare_queryable(
                f"{P}/learner/status", lambda query: query.reply(query.key_expr, "{}")
            )
        )
        querier = stack.enter_context(monitor.declare_querier(f"{P}/learner/status"))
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


@pytest.mark.process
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


@pytest.mark.process
def test_tls_router_refuses_a_client_without_certificate(certs: Path) -> None:
    endpoint = f"tls/localhost:{free_port()}"
    with session(tls_router(certs, endpoint)):
        assert refused(tls_client(certs, endpoint, name=None))
        assert not refused(tls_client(certs, endpoint, name="worker"))


@pytest.mark.process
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
    ],
)
def test_k8s_configmap_holds_current_copies(entry: str, source: Path) -> None:
    assert source.is_file(), f"{source.relative_to(ROOT)}, copied into configmap.yaml, is gone"
    entries = configmap_entries((K8S_DIR / "configmap.yaml").read_text())
    assert entry in entries, f"configmap.yaml has no {entry}"
    assert entries[entry] == source.read_text().rstrip("\n") + "\n", (
        f"deploy/k8s/configmap.yaml holds an old copy of {source.relative_to(ROOT)}; "
        "regenerate it (see the head of configmap.yaml)"
    )


def test_k8s_configmap_holds_no_router_config_or_secret() -> None:
    """The router's config and every login come from the Secret marl-secrets."""
    entries = configmap_entries((K8S_DIR / "configmap.yaml").read_text())
    assert set(entries) == {"simple_speaker_listener.toml"}


# ---------------------------------------------------------------------------------------
# deploy/make-secrets.sh: the bundle the compose and Kubernetes files mount


def make_secrets(out: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["sh", str(MAKE_SECRETS), str(out), *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=check,
    )


def read_dictionary(path: Path) -> dict[str, str]:
    return dict(line.split(":", 1) for line in path.read_text().split())


def test_make_secrets_writes_a_private_random_bundle(tmp_path: Path) -> None:
    bundle = tmp_path / "secrets"
    make_secrets(bundle)
    assert {p.name for p in bundle.iterdir()} == BUNDLE
    for path in bundle.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path.name
    slots = ["--workers", f"{RUN}={','.join(SLOTS)}"]
    assert (bundle / "router-auth.json5").read_text() == make_router_auth("--run", RUN, *slots)
    dictionary = read_dictionary(bundle / "credentials.txt")
    assert list(dictionary) == users_of("--run", RUN, *slots)
    assert f"worker@{RUN}" not in dictionary  # no login shared by the workers
    hex64 = re.compile(r"^[0-9a-f]{64}$")
    assert all(hex64.match(pw) for pw in dictionary.values())
    assert len(set(dictionary.values())) == len(dictionary)
    logins = {f"client-{r}.json5": f"{r}@{RUN}" for r in ROLES if r != "worker"} | {
        f"client-worker-{w}.json5": f"worker-{w}@{RUN}" for w in SLOTS
    }
    for name, user in logins.items():
        config = zenoh.Config.from_file(bundle / name)
        assert get(config, "transport/auth/usrpwd/user") == user
        assert get(config, "transport/auth/usrpwd/password") == dictionary[user]
    assert hex64.match((bundle / "run.secret").read_text().strip())

    again = tmp_path / "again"
    make_secrets(again)
    assert set(read_dictionary(again / "credentials.txt").values()).isdisjoint(dictionary.values())
    assert (again / "run.secret").read_text() != (bundle / "run.secret").read_text()

    before = (bundle / "credentials.txt").read_text()
    refused_run = make_secrets(bundle, check=False)
    assert refused_run.returncode != 0 and "already holds" in refused_run.stderr
    assert (bundle / "credentials.txt").read_text() == before


@pytest.mark.parametrize("run", ["a/b", "*", "a b", "x" * 65])
def test_make_secrets_refuses_run_names_unsafe_in_keys(tmp_path: Path, run: str) -> None:
    out = make_secrets(tmp_path / "secrets", run, check=False)
    assert out.returncode != 0 and not (tmp_path / "secrets").exists()


@pytest.mark.parametrize("workers", ["0", "-1", "two", "07", "257"])
def test_make_secrets_refuses_bad_worker_counts(tmp_path: Path, workers: str) -> None:
    out = make_secrets(tmp_path / "secrets", RUN, workers, check=False)
    assert out.returncode == 2 and "workers" in out.stderr
    assert not (tmp_path / "secrets").exists()


@pytest.mark.process
@pytest.mark.parametrize("run", [RUN, "exp.2"])
def test_make_secrets_bundle_logs_in_and_routes(tmp_path: Path, run: str) -> None:
    """Every client file of a bundle logs in to the bundle's router config (with the bundle's
    dictionary); a worker slot's transitions reach its learner, and not those it sends as
    another slot."""
    bundle = tmp_path / "secrets"
    make_secrets(bundle, run, "2")
    slots = ["--workers", f"{run}=w0,w1"]
    assert (bundle / "router-auth.json5").read_text() == make_router_auth("--run", run, *slots)
    assert not (bundle / "client-worker-w2.json5").exists()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = router_config(str(bundle / "router-auth.json5"), endpoint)
    put(config, "transport/auth/usrpwd/dictionary_file", str(bundle / "credentials.txt"))
    recorder = Recorder()
    with ExitStack() as stack:
        stack.enter_context(session(config))
        names = ["learner", "worker-w0", "worker-w1", "evaluator", "monitor"]
        clients = {
            name: stack.enter_context(
                session(client_config(endpoint, str(bundle / f"client-{name}.json5")))
            )
            for name in names
        }
        p = f"marl/{run}"
        stack.enter_context(clients["learner"].declare_subscriber(f"{p}/**", recorder))
        w1, mark = clients["worker-w1"], f"{p}/metrics/worker/w1"
        assert publish_then_mark(w1, f"{p}/transitions/w1", mark, recorder) == ["payload"]
        assert publish_then_mark(w1, f"{p}/transitions/w0", mark, recorder) == []
        # The shipped placeholder passwords do not open this router.
        assert refused(client_config(endpoint, "client-worker.json5"))


# ---------------------------------------------------------------------------------------
# The compose and Kubernetes files connect with credentials and run the auth config
# (structure only: Docker and Kubernetes are not run by the tests)


def yaml_documents(path: Path) -> list[Any]:
    yaml = pytest.importorskip("yaml", reason="PyYAML reads the compose and Kubernetes files")
    return [doc for doc in yaml.safe_load_all(path.read_text()) if doc is not None]


def compose_defaults(value: str) -> str:
    """Compose's variable syntax with no variable set: ${X:-default} -> default, $$ -> $."""
    value = re.sub(r"\$\{\w+(?::?-([^}]*))?\}", lambda m: m.group(1) or "", value)
    return value.replace("$$", "$")


def marl_argv(command: list[str], entrypoint: list[str] | None) -> list[str]:
    """The arguments `marl` gets: the command list, or the `set -- ...;` of a sh -c script."""
    if entrypoint == ["/bin/sh", "-c"] or command[:2] == ["/bin/sh", "-c"]:
        script = command[-1]
        match = re.search(r"set -- (.*?);", script, re.S)
        assert match, f"no `set -- ...;` in {script!r}"
        return shlex.split(match.group(1))
    return list(command)


def option(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


ROLE_OF = {"learner": "learner", "worker": "worker", "eval": "evaluator", "monitor": "monitor"}
NEEDS_RUN_SECRET = {"learner", "worker", "evaluator"}
DICTIONARY_IN_IMAGE = "/app/" + get(
    zenoh.Config.from_file(ZENOH_DIR / "router-auth.json5"), "transport/auth/usrpwd/dictionary_file"
)


def test_the_image_works_in_app() -> None:
    """The mounts below put the dictionary at /app/<dictionary_file>: /app is the image's
    working directory, against which router-auth.json5's relative path is resolved."""
    assert "\nWORKDIR /app\n" in (DEPLOY_DIR / "docker" / "Dockerfile").read_text()
    assert DICTIONARY_IN_IMAGE == "/app/deploy/zenoh/credentials.txt"


def check_client(
    argv: list[str], files: dict[str, str], env: dict[str, str], where: str
) -> tuple[str, str]:
    """One marl client: logs in with the bundle's client file of its role (a worker: of its
    slot, the one its --id names), for the run the bundle was made for, and holds the run secret
    when its role signs. Returns the role and the login's file."""
    assert argv and argv[0] in ROLE_OF, f"{where}: not a marl client: {argv}"
    role = ROLE_OF[argv[0]]
    zenoh_config = option(argv, "--zenoh-config")
    assert zenoh_config, f"{where}: {argv[0]} connects without credentials (--zenoh-config)"
    assert zenoh_config.endswith(".json5"), f"{where}: zenoh reads a config by its extension"
    login = f"client-{role}.json5"
    if role == "worker":
        slot = option(argv, "--id")
        assert slot in SLOTS, f"{where}: a worker's --id must be a slot of the bundle: {slot}"
        login = f"client-worker-{slot}.json5"
    assert files.get(zenoh_config) == login, (where, zenoh_config, files)
    assert (option(argv, "--run") or RUN) == RUN, f"{where}: another run than the bundle's"
    if role in NEEDS_RUN_SECRET:
        assert files.get(env.get("MARL_RUN_SECRET_FILE", "")) == "run.secret", where
    assert "MARL_RUN_SECRET" not in env, f"{where}: the run secret belongs in a mounted file"
    return role, login


def check_router(argv: list[str], files: dict[str, str], where: str) -> None:
    assert argv[0] == "router", where
    router_file = option(argv, "--config")
    assert router_file and router_file.endswith(".json5"), where
    assert files.get(router_file) == "router-auth.json5", (where, router_file, files)
    assert files.get(DICTIONARY_IN_IMAGE) == "credentials.txt", (where, files)


def test_compose_runs_the_auth_config_and_every_service_logs_in() -> None:
    (compose,) = yaml_documents(COMPOSE_FILE)
    secret_files = {
        name: Path(compose_defaults(spec["file"])) for name, spec in compose["secrets"].items()
    }
    for name, file in secret_files.items():
        assert file.parent == Path("../secrets"), f"secret {name} is not from the bundle"
        assert file.name in BUNDLE, f"secret {name}: make-secrets.sh writes no {file.name}"
    roles = set()
    logins: list[str] = []
    for name, service in compose["services"].items():
        files = {}  # path in the container -> bundle file
        for entry in service.get("secrets", []):
            source = entry if isinstance(entry, str) else entry["source"]
            target = source if isinstance(entry, str) else entry.get("target", source)
            path = target if target.startswith("/") else f"/run/secrets/{target}"
            files[path] = secret_files[source].name
        command = [compose_defaults(str(c)) for c in service["command"]]
        argv = marl_argv(command, service.get("entrypoint"))
        env = {k: compose_defaults(str(v)) for k, v in (service.get("environment") or {}).items()}
        argv = [env.get(a[1:], a) if a.startswith("$") else a for a in argv]  # what sh expands
        if argv[0] == "router":
            check_router(argv, files, f"compose service {name}")
            expected = {"router-auth.json5", "credentials.txt"}
            roles.add("router")
        else:
            role, login = check_client(argv, files, env, f"compose service {name}")
            expected = {login} | ({"run.secret"} if role in NEEDS_RUN_SECRET else set())
            roles.add(role)
            logins.append(login)
        assert set(files.values()) == expected, f"compose service {name} gets {files}"
    assert roles == {"router", "learner", "worker", "monitor"}
    # Every slot of the default bundle once; w0 and w1 start with a plain `up`.
    workers = [f"client-worker-{w}.json5" for w in SLOTS]
    assert sorted(logins) == sorted(["client-learner.json5", "client-monitor.json5", *workers])
    assert [n for n, s in compose["services"].items() if "profiles" not in s] == [
        "router",
        "learner",
        "worker-w0",
        "worker-w1",
    ]


POD_KINDS = {"Deployment", "StatefulSet", "DaemonSet", "Job", "Pod"}


def k8s_pods() -> list[tuple[str, dict[str, Any]]]:
    pods = []
    for path in sorted(K8S_DIR.glob("*.yaml")):
        for doc in yaml_documents(path):
            if doc.get("kind") in POD_KINDS:
                spec = doc["spec"] if doc["kind"] == "Pod" else doc["spec"]["template"]["spec"]
                replicas = doc["spec"].get("replicas", 1) if doc["kind"] != "Pod" else 1
                where = f"{path.name}: {doc['kind']} {doc['metadata']['name']}"
                pods.append((f"{where}, replicas: {replicas}", spec))
    return pods


def mounted_secret_files(pod: dict[str, Any], container: dict[str, Any]) -> dict[str, str]:
    """Path in the container -> key of the Secret marl-secrets mounted there."""
    volumes = {v["name"]: v for v in pod.get("volumes", [])}
    files = {}
    for mount in container.get("volumeMounts", []):
        secret = volumes[mount["name"]].get("secret")
        if secret is None:
            continue
        assert secret["secretName"] == "marl-secrets"
        assert secret.get("defaultMode", 0o644) & 0o040, "the Secret's files must be group-readable"
        for item in secret["items"]:
            assert item["key"] in BUNDLE, f"make-secrets.sh writes no {item['key']}"
            if "subPath" in mount:
                if mount["subPath"] == item["path"]:
                    files[mount["mountPath"]] = item["key"]
            else:
                files[f"{mount['mountPath'].rstrip('/')}/{item['path']}"] = item["key"]
    return files


def test_k8s_workers_yaml_is_the_generators_output() -> None:
    """The shipped file is make-workers.py's for two slots: edit the script."""
    made = subprocess.run(
        [sys.executable, str(K8S_DIR / "make-workers.py"), "2"],
        capture_output=True, text=True, timeout=60, check=True,
    ).stdout  # fmt: skip
    assert (K8S_DIR / "workers.yaml").read_text() == made, (
        "deploy/k8s/workers.yaml differs from its generator's output; regenerate it: "
        "python3 deploy/k8s/make-workers.py 2 > deploy/k8s/workers.yaml"
    )


def test_k8s_router_runs_the_auth_config_and_every_pod_logs_in() -> None:
    roles = set()
    logins = []
    for where, pod in k8s_pods():
        context = pod.get("securityContext", {})
        for container in pod["containers"]:
            files = mounted_secret_files(pod, container)
            if files:  # the Secret is group-readable for the pod's group, the marl user's
                assert context.get("fsGroup") == context.get("runAsUser") == 1000, where
            argv = marl_argv(container.get("command", []) + container.get("args", []), None)
            if argv[:1] == ["marl"]:
                argv = argv[1:]
            env = {e["name"]: e.get("value", "") for e in container.get("env", [])}
            argv = [a.replace("$(MARL_RUN)", env.get("MARL_RUN", "")) for a in argv]
            argv = [a.replace("$MARL_RUN", env.get("MARL_RUN", "")) for a in argv]
            if argv[0] == "router":
                check_router(argv, files, where)
                roles.add("router")
            else:
                assert env.get("MARL_RUN") == RUN, f"{where}: MARL_RUN is not the bundle's run"
                role, login = check_client(argv, files, env, where)
                roles.add(role)
                logins.append(login)
                if role == "worker":  # one pod per login: a second would be a second worker id
                    assert "replicas: 1" in where, where
                    assert set(files.values()) == {login, "run.secret"}, (where, files)
    assert roles == {"router", "learner", "worker"}
    assert [x for x in logins if "worker" in x] == [
        "client-worker-w0.json5",
        "client-worker-w1.json5",
    ]


# ---------------------------------------------------------------------------------------
# A real run (router, learner, worker, evaluator, monitor as processes) under the shipped ACL


def test_a_run_trains_under_the_shipped_access_control(
    procs, small_config: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tests.helpers import status, wait_for

    bundle = tmp_path / "secrets"
    make_secrets(bundle)
    # The bundle's router config, with its dictionary where this test keeps it.
    router_file = tmp_path / "router-auth.json5"
    router_file.write_text(
        make_router_auth(
            "--run",
            RUN,
            "--workers",
            f"{RUN}={','.join(SLOTS)}",
            "--dictionary",
            str(bundle / "credentials.txt"),
        )
    )
    monkeypatch.setenv("MARL_RUN_SECRET_FILE", str(bundle / "run.secret"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--config", str(small_config), "--connect", endpoint, "--zenoh-config"]
    router = procs("router", ["router", "--config", str(router_file), "--listen", endpoint])
    wait_for(lambda: "router ready" in router.output(), 30, "the router to listen")
    learner = procs("learner", ["learner", *common, str(bundle / "client-learner.json5"),
                                "--run-dir", str(tmp_path / "run")])  # fmt: skip
    worker = procs("w0", ["worker", *common, str(bundle / "client-worker-w0.json5"), "--id", "w0"])
    procs("eval", ["eval", *common, str(bundle / "client-evaluator.json5")])

    link = bus.Link((endpoint,), str(bundle / "client-monitor.json5"), wait_s=10)
    watcher = bus.open_client(link)
    evals = Recorder()  # the evaluator publishes a result per weight version it received
    try:
        watcher.declare_subscriber(f"{P}/metrics/eval", evals)  # undeclared at close
        st = wait_for(
            lambda: (s := status(watcher)) and s["updates"] > 0
            and s["workers"].get("w0", {}).get("version", 0) >= 1 and s,
            120,
            "updates, and the worker acting with published weights",
        )  # fmt: skip
        assert st["rejected"] == {}
        alive = wait_for(
            lambda: (
                (a := bus.alive_now(watcher, f"{P}/alive/**"))
                and any("evaluator" in k for k in a)
                and a
            ),
            60,
            "the evaluator's token",
        )
        assert {key.split("/")[3] for key in alive} == {"learner", "worker", "evaluator"}
        assert evals.event(f"{P}/metrics/eval").wait(60), "no evaluation result"
        assert json.loads(evals.got(f"{P}/metrics/eval")[0])["version"] >= 1
    finally:
        watcher.close()
    with pytest.raises(bus.BusError):  # no credentials, no session
        bus.open_client(bus.Link((endpoint,), wait_s=0.5)).close()

    # Ctrl-C: the learner stops the run; the worker takes its signed, allowed ctl/stop.
    learner.signal(2)
    assert learner.wait(60) == 130
    assert worker.wait(30) == 0
