#!/usr/bin/env python3
"""Write a Zenoh router config with user/password login and per-run, per-role access control.

deploy/zenoh/router-auth.json5 is this script's output for the run `default`:

    python3 deploy/zenoh/make-router-auth.py --run default -o deploy/zenoh/router-auth.json5

Every user belongs to one run and one role and may touch only its run's keys, marl/<run>/...:

    learner@RUN      the run's learner (and its operator: `marl scale` puts ctl/scale)
    worker-ID@RUN    one rollout worker slot of the run: writes only worker ID's keys
    evaluator@RUN    the live evaluator, `marl eval --connect ...`
    monitor@RUN      read-only tools: `marl monitor`, zenoh-cli

--run may be given several times: one router then serves several runs, each with its own users.
Each run gets one login per worker slot, w0 .. w(N-1) for --slots N (4 by default, as
deploy/make-secrets.sh makes), or the ids --workers RUN=ID,ID,... names; start each worker with
`marl worker --id ID`. A slot's login may write only its own id's transitions, metrics and
liveliness token, so one stolen worker credential cannot register other worker ids. Zenoh's
access control has no variables in key expressions (a rule's keys are literal, and `$` is
refused outside `$*`), so "a worker writes only its own id" takes one user and one rule per id.
--shared-workers writes instead one login, worker@RUN, shared by every worker of a run without
--workers: it may write under any worker id of its run (for a quick setup by hand only).

Only the Python standard library is used, so this runs wherever python3 does.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass

# Run names and worker ids: the rule of marl_zenoh.wire.valid_name (safe in key expressions).
NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
DICTIONARY = "deploy/zenoh/credentials.txt"
SLOTS = 4  # worker slots per run by default: deploy/make-secrets.sh's default


@dataclass(frozen=True)
class Rule:
    id: str
    flows: tuple[str, ...]
    messages: tuple[str, ...]
    key_exprs: tuple[str, ...]
    note: str = ""


@dataclass(frozen=True)
class Policy:
    subject: str
    rules: tuple[Rule, ...]


def username(role: str, run: str, worker: str | None = None) -> str:
    return f"{role}-{worker}@{run}" if worker else f"{role}@{run}"


def users(runs: Sequence[str], workers: dict[str, list[str]]) -> list[str]:
    """Every username the config names, in order: what the dictionary file must hold."""
    out = []
    for run in runs:
        ids = workers.get(run, [])
        out.append(username("learner", run))
        out += [username("worker", run, w) for w in ids] or [username("worker", run)]
        out += [username("evaluator", run), username("monitor", run)]
    return out


def run_access(run: str, ids: Sequence[str]) -> tuple[dict[str, list[str]], list[Policy]]:
    """One run's subjects (subject id -> usernames) and policies."""
    p = f"marl/{run}"
    i, e = ("ingress",), ("egress",)

    def rule(name: str, flows, messages, keys, note: str = "") -> Rule:
        return Rule(f"{run}/{name}", tuple(flows), tuple(messages), tuple(keys), note)

    learner, evaluator, monitor = (username(r, run) for r in ("learner", "evaluator", "monitor"))
    workers = [username("worker", run, w) for w in ids] or [username("worker", run)]
    subjects = {
        f"{run}/all": [learner, *workers, evaluator, monitor],
        f"{run}/learner": [learner],
        f"{run}/follower": [*workers, evaluator],
        f"{run}/worker": workers,
        f"{run}/evaluator": [evaluator],
        f"{run}/monitor": [monitor],
    }
    learner_keys = [f"{p}/weights", f"{p}/learner/status"]
    follow = [f"{p}/weights", f"{p}/ctl/stop"]
    watch = ["declare_liveliness_subscriber", "liveliness_query"]
    policies = [
        Policy(
            f"{run}/all",
            (
                rule(
                    "discovery",
                    e,
                    ["declare_subscriber", "declare_queryable"],
                    [f"{p}/**"],
                    "Every user of the run learns of the run's subscribers and queryables. "
                    "Declarations are filtered like data: without this rule no session would "
                    "know where to send anything.",
                ),
            ),
        ),
        Policy(
            f"{run}/learner",
            (
                rule(
                    "learner-publish",
                    i,
                    ["put", "delete"],
                    [f"{p}/weights", f"{p}/ctl/*", f"{p}/metrics/learner"],
                    "Only the learner writes weights, ctl/* (credit, stop; `marl scale` puts "
                    "ctl/scale as this user) and metrics/learner.",
                ),
                rule(
                    "learner-alive",
                    i,
                    ["liveliness_token"],
                    [f"{p}/alive/learner/*"],
                    "Only the learner declares a learner token.",
                ),
                rule(
                    "learner-queryables",
                    i,
                    ["declare_queryable"],
                    learner_keys,
                    "Only the learner serves weights and status: queries come to it, its "
                    "replies go back.",
                ),
                rule("learner-serve", ("egress", "ingress"), ["query", "reply"], learner_keys),
                rule(
                    "learner-read",
                    i,
                    ["declare_subscriber", "query", *watch],
                    [f"{p}/**"],
                    "The learner reads everything of its run.",
                ),
                rule(
                    "learner-receive",
                    e,
                    ["put", "delete", "reply", "liveliness_token"],
                    [f"{p}/**"],
                ),
            ),
        ),
        Policy(
            f"{run}/follower",
            (
                rule(
                    "follower-subscribe",
                    i,
                    ["declare_subscriber"],
                    follow,
                    "Workers and the evaluator read their run's weights and ctl/stop, get the "
                    "latest weights and the status, and watch the learner's token.",
                ),
                rule("follower-receive", e, ["put"], follow),
                rule("follower-ask", i, ["query"], learner_keys),
                rule("follower-answers", e, ["reply"], learner_keys),
                rule("follower-watch", i, watch, [f"{p}/alive/learner/*"]),
                rule("follower-see", e, ["liveliness_token"], [f"{p}/alive/learner/*"]),
            ),
        ),
    ]
    worker_rules = [
        rule(
            "worker-credit",
            i,
            ["declare_subscriber"],
            [f"{p}/ctl/credit"],
            "Workers read ctl/credit too.",
        ),
        rule("worker-credit-receive", e, ["put"], [f"{p}/ctl/credit"]),
    ]
    if not ids:
        worker_rules += [
            rule(
                "worker-publish",
                i,
                ["put"],
                [f"{p}/transitions/*", f"{p}/metrics/worker/*"],
                "Every worker of the run shares this user: it may write transitions, "
                "metrics/worker and alive/worker under any id of this run, nothing else.",
            ),
            rule("worker-alive", i, ["liveliness_token"], [f"{p}/alive/worker/*"]),
        ]
    policies.append(Policy(f"{run}/worker", tuple(worker_rules)))
    for w in ids:
        subjects[f"{run}/worker/{w}"] = [username("worker", run, w)]
        own = (
            rule(
                f"worker-{w}-publish",
                i,
                ["put"],
                [f"{p}/transitions/{w}", f"{p}/metrics/worker/{w}"],
                f"worker-{w}@{run} writes only worker {w}'s keys.",
            ),
            rule(f"worker-{w}-alive", i, ["liveliness_token"], [f"{p}/alive/worker/{w}"]),
        )
        policies.append(Policy(f"{run}/worker/{w}", own))
    policies += [
        Policy(
            f"{run}/evaluator",
            (
                rule(
                    "evaluator-publish",
                    i,
                    ["put"],
                    [f"{p}/metrics/eval"],
                    "The evaluator writes metrics/eval and its own token, nothing else.",
                ),
                rule("evaluator-alive", i, ["liveliness_token"], [f"{p}/alive/evaluator/*"]),
            ),
        ),
        Policy(
            f"{run}/monitor",
            (
                rule(
                    "monitor-subscribe",
                    i,
                    ["declare_subscriber"],
                    [f"{p}/**"],
                    "The monitor may subscribe to anything of its run but receives no "
                    "transitions: workers publish them with BLOCK, and a stopped reader would "
                    "hold the workers back. It writes nothing.",
                ),
                rule(
                    "monitor-receive",
                    e,
                    ["put", "delete"],
                    [f"{p}/weights", f"{p}/ctl/**", f"{p}/metrics/**"],
                ),
                rule(
                    "monitor-ask",
                    i,
                    ["query"],
                    [*learner_keys, "@/**"],
                    "Status, weights, and the router's admin space (@/**: the sessions, links "
                    "and declared key expressions of every run, not their data).",
                ),
                rule("monitor-answers", e, ["reply"], [*learner_keys, "@/**"]),
                rule("monitor-watch", i, watch, [f"{p}/alive/**"]),
                rule("monitor-see", e, ["liveliness_token"], [f"{p}/alive/**"]),
            ),
        ),
    ]
    return subjects, policies


# ---------------------------------------------------------------------------------------------
# JSON5 text

HEAD = """\
// Zenoh router config: user/password login and per-run, per-role access control.
//
// GENERATED by deploy/zenoh/make-router-auth.py{args}
// Edit the script (or run it with other --run/--workers), not this file.
//
// Used by:   marl router --config THIS_FILE [--listen tcp/0.0.0.0:7447]
//
// Users (one `user:password` per line in the dictionary file, see credentials.txt.example),
// each bound to one run and allowed only that run's keys, marl/<run>/...:
{users}
// A client with no credentials, or wrong ones, is refused at session open.
//
// dictionary_file is resolved against the router process's working directory, not against
// this file: run the router from the repository root (the container images' /app is a copy of
// it, and the compose and Kubernetes files mount the dictionary there).
//
// Flows are seen from the router: `ingress` = from the client into the router, `egress` = from
// the router out to the client. Subscribing is a declare_subscriber (ingress), then a put
// (egress) per sample; a get is a query (ingress) and replies (egress); a queryable receives
// queries (egress) and sends replies (ingress). A rule matches a message when one of its
// key_exprs includes the message's key expression (a rule for marl/<run>/** does not allow a
// subscription to marl/**). Everything no rule allows is denied, silently for the sender.
{{
  mode: "router",

  listen: {{
    endpoints: ["tcp/0.0.0.0:7447"],
  }},

  scouting: {{
    multicast: {{ enabled: false }},
    gossip: {{ enabled: true }},
  }},

  adminspace: {{
    enabled: true,
    permissions: {{ read: true, write: false }},
  }},

  transport: {{
    // Same-host shared memory off: zenoh drops a message on that path silently when a process
    // is descheduled ~100 ms at the wrong moment or cannot map a segment (eclipse-zenoh/zenoh
    // issues 2628, 2788); here a lost transition batch would show up as a gap. TCP loopback
    // carries the ~10 messages/s of ~50 KB a run needs many times over.
    shared_memory: {{ enabled: false }},
    auth: {{
      usrpwd: {{
        // Relative to the router's working directory. Lines are `user:password`.
        dictionary_file: {dictionary},
      }},
    }},
    link: {{
      tx: {{
        queue: {{
          congestion_control: {{
            // Microseconds (60 s; Zenoh's default is 5 s). See router.json5.
            block: {{ wait_before_close: 60000000 }},
          }},
        }},
      }},
    }},
  }},

  access_control: {{
    enabled: true,
    default_permission: "deny",
"""


def q(value: object) -> str:
    return json.dumps(value)


def comment(text: str, indent: str, width: int = 100) -> list[str]:
    lines, line = [], ""
    for word in text.split():
        if line and len(indent) + 3 + len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    return [f"{indent}// {line}" for line in [*lines, line] if line]


def render(runs: Sequence[str], workers: dict[str, list[str]], dictionary: str, args: str) -> str:
    roles = {
        "learner": "the run's learner; also `marl scale` (puts ctl/scale)",
        "worker": "every rollout worker of the run (shared: writes under any worker id)",
        "evaluator": "the live evaluator (`marl eval --connect ...`)",
        "monitor": "read-only tools (`marl monitor`, zenoh-cli)",
    }
    described = []
    for run in runs:
        for role, what in roles.items():
            if role == "worker" and workers.get(run):
                for w in workers[run]:
                    name = username("worker", run, w)
                    described.append(f"//   {name:<20} worker {w} of run {run} (--id {w})")
            else:
                described.append(f"//   {username(role, run):<20} {what}")
    out = [HEAD.format(args=args, users="\n".join(described), dictionary=q(dictionary))]
    subjects: dict[str, list[str]] = {}
    policies: list[Policy] = []
    for run in runs:
        s, pol = run_access(run, workers.get(run, []))
        subjects.update(s)
        policies += pol

    out.append("\n    rules: [\n")
    for policy in policies:
        for r in policy.rules:
            out.append("\n".join(comment(r.note, " " * 6)) + "\n" if r.note else "")
            out.append(
                "      {\n"
                f"        id: {q(r.id)},\n"
                '        permission: "allow",\n'
                f"        flows: {q(list(r.flows))},\n"
                f"        messages: {q(list(r.messages))},\n"
                f"        key_exprs: {q(list(r.key_exprs))},\n"
                "      },\n"
            )
    out.append("    ],\n\n    subjects: [\n")
    for sid, names in subjects.items():
        out.append(f"      {{ id: {q(sid)}, usernames: {q(names)} }},\n")
    out.append("    ],\n\n    policies: [\n")
    for policy in policies:
        rules = ", ".join(q(r.id) for r in policy.rules)
        out.append(
            f"      {{\n        id: {q(policy.subject)},\n        rules: [{rules}],\n"
            f"        subjects: [{q(policy.subject)}],\n      }},\n"
        )
    out.append("    ],\n  },\n}\n")
    return "".join(out)


def parse_workers(values: Sequence[str], runs: list[str]) -> dict[str, list[str]]:
    workers: dict[str, list[str]] = {}
    for value in values:
        run, sep, ids = value.partition("=")
        if not sep or not ids:
            raise SystemExit(f"--workers {value!r}: write RUN=ID,ID,...")
        if not NAME.match(run):
            raise SystemExit(f"--workers: run {run!r}: use 1-64 of A-Z a-z 0-9 _ . -")
        workers.setdefault(run, [])
        for w in ids.split(","):
            if not NAME.match(w):
                raise SystemExit(f"--workers: worker id {w!r}: use 1-64 of A-Z a-z 0-9 _ . -")
            if w not in workers[run]:
                workers[run].append(w)
        if run not in runs:
            runs.append(run)
    return workers


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", action="append", help="a run this router serves (repeatable)")
    ap.add_argument(
        "--workers",
        action="append",
        default=[],
        metavar="RUN=ID,ID",
        help="the worker ids of RUN, one user each (repeatable; default: --slots ids)",
    )
    ap.add_argument(
        "--slots",
        type=int,
        default=SLOTS,
        help=f"worker slots w0 .. w(N-1) of a run without --workers (default {SLOTS})",
    )
    ap.add_argument(
        "--shared-workers",
        action="store_true",
        help="one worker@RUN login for every worker of a run without --workers, allowed to "
        "write under any worker id of its run (not per slot)",
    )
    ap.add_argument(
        "--dictionary", default=DICTIONARY, help=f"dictionary_file (default {DICTIONARY})"
    )
    ap.add_argument("-o", "--output", help="write here instead of to stdout")
    ap.add_argument("--users", action="store_true", help="print the usernames, one per line")
    a = ap.parse_args(argv)
    runs: list[str] = []
    for run in a.run or ([] if a.workers else ["default"]):
        if not NAME.match(run):
            raise SystemExit(f"--run {run!r}: use 1-64 of A-Z a-z 0-9 _ . -")
        if run not in runs:
            runs.append(run)
    workers = parse_workers(a.workers, runs)
    explicit = {r: list(ids) for r, ids in workers.items()}  # for the header's command line
    if not 1 <= a.slots <= 256:
        raise SystemExit(f"--slots {a.slots}: give 1 to 256 worker slots")
    for run in runs:  # an empty list: the shared worker@RUN
        workers.setdefault(run, [] if a.shared_workers else [f"w{i}" for i in range(a.slots)])
    if a.users:
        print("\n".join(users(runs, workers)))
        return 0
    args = "".join(f" --run {r}" for r in runs)
    args += "".join(f" --workers {r}={','.join(ids)}" for r, ids in explicit.items())
    if a.slots != SLOTS and len(explicit) < len(runs):
        args += f" --slots {a.slots}"
    if a.shared_workers and len(explicit) < len(runs):
        args += " --shared-workers"
    if a.dictionary != DICTIONARY:
        args += f" --dictionary {a.dictionary}"
    text = render(runs, workers, a.dictionary, args)
    if a.output:
        with open(a.output, "w", encoding="utf-8") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
