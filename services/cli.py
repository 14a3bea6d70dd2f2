"""The `marl` command: one subcommand per process."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import secrets
import socket
import sys
from pathlib import Path
from typing import Any

from marl_zenoh import config as config_mod
from marl_zenoh import consent
from marl_zenoh.bus import BusError, Link
from marl_zenoh.config import ConfigError
from marl_zenoh.services.runtime import setup_logging

DEFAULT_RUN = "default"


def _endpoints(text: str) -> list[str]:
    return [e.strip() for e in text.split(",") if e.strip()]


def _add_bus(p: argparse.ArgumentParser, connect_required: bool = True) -> None:
    p.add_argument(
        "--connect",
        type=_endpoints,
        required=connect_required,
        help="router endpoint(s), e.g. tcp/127.0.0.1:7447 (comma-separated)",
    )
    p.add_argument("--run", default=DEFAULT_RUN, help="run name: keys are marl/<run>/...")
    p.add_argument("--zenoh-config", help="a Zenoh client config file (credentials, TLS)")
    p.add_argument(
        "--wait",
        type=float,
        default=30.0,
        help="seconds to keep trying to reach the router (default 30)",
    )


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="run config TOML (see configs/)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a config value, e.g. --set algo.actor_lr=1e-3 (repeatable)",
    )


def _config_args(a: argparse.Namespace) -> list[str]:
    out = ["--config", a.config]
    for s in a.set:
        out += ["--set", s]
    if getattr(a, "allow_code", False):
        out.append("--allow-code")
    return out


def _add_allow_code(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--allow-code",
        action="store_true",
        help=f"let {what} import the code it names (a 'module:kind', a 'module:factory' env, "
        "scripted functions), to any depth of frozen teams' checkpoints",
    )


def _link(a: argparse.Namespace) -> Link:
    return Link(tuple(a.connect), a.zenoh_config, a.wait)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="marl", description=__doc__)
    ap.add_argument("--log-level", default="INFO")
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("router", help="a Zenoh router for the run's processes")
    p.add_argument("--listen", action="append", default=[], help="endpoint, e.g. tcp/0.0.0.0:7447")
    p.add_argument("--config", help="a plain Zenoh config file (e.g. deploy/zenoh/router.json5)")

    p = sub.add_parser("learner", help="replay, critics and updates; publishes actor weights")
    _add_config(p)
    _add_bus(p)
    p.add_argument("--run-dir", help="where metrics and checkpoints go (default runs/<run>)")
    p.add_argument("--resume", action="store_true", help="continue from <run-dir>/checkpoint.pt")
    _add_allow_code(p, "checkpoints (frozen teams', --resume's)")

    p = sub.add_parser("worker", help="steps envs with the latest actors, publishes transitions")
    _add_config(p)
    _add_bus(p)
    p.add_argument("--id", help="worker id (default <host>-<pid>)")
    p.add_argument("--envs", type=int, help="envs stepped in lockstep (default: worker.envs)")
    _add_allow_code(p, "frozen teams' checkpoints")

    p = sub.add_parser("eval", help="evaluate actors without noise on fixed seeds")
    p.add_argument("--checkpoint", help="evaluate this checkpoint once and print the result")
    p.add_argument("--config", help="run config (needed with --connect)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    _add_bus(p, connect_required=False)
    p.add_argument("--out", help="also append each evaluation as a JSON line to this file")
    p.add_argument("--episodes", type=int, help="episodes (default: eval.episodes)")
    p.add_argument("--seed", type=int, help="first seed (default: eval.seed)")
    p.add_argument(
        "--render",
        metavar="OUT.gif",
        help="with --checkpoint: also write the episode on the first seed as an animated GIF",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="with --checkpoint: print one JSON object instead of the table",
    )
    _add_allow_code(p, "the checkpoint (and frozen teams' checkpoints)")

    p = sub.add_parser("monitor", help="live view of a run's topics, workers and learner")
    _add_bus(p)
    p.add_argument("--once", action="store_true", help="print one snapshot and exit")
    p.add_argument("--json", action="store_true", help="JSON instead of the text view")
    p.add_argument("--window", type=float, default=2.0, help="seconds per rate window")

    p = sub.add_parser("up", help="router, learner and N workers on this machine")
    _add_config(p)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--envs", type=int, help="envs per worker (default: worker.envs)")
    p.add_argument("--run", default=DEFAULT_RUN)
    p.add_argument("--run-dir", help="default runs/<run>")
    p.add_argument("--listen", help="router endpoint (default: a free loopback port)")
    p.add_argument("--eval", action="store_true", help="also run an evaluator process")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--every", type=float, default=5.0, help="seconds between progress lines")
    p.add_argument(
        "--restarts",
        type=int,
        default=5,
        help="restarts of a worker that died within 5 minutes before it is given up on "
        "(default 5; 0: never restart)",
    )
    _add_allow_code(p, "checkpoints (frozen teams', --resume's)")

    p = sub.add_parser("play", help="drive one agent with the arrow keys in the mpe2 window")
    _add_config(p)
    p.add_argument("--human", required=True, metavar="AGENT", help="the agent you drive")
    p.add_argument("--checkpoint", help="the others act from this checkpoint's actors")
    p.add_argument("--episodes", type=int, default=5)
    _add_allow_code(p, "the checkpoints")

    p = sub.add_parser("scale", help="ask a running `marl up` for N workers")
    p.add_argument("workers", type=int)
    _add_bus(p)
    p.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        help="seconds to wait for the launcher's answer (default 5)",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    # Before torch loads OpenMP: idle threads sleep instead of spinning, so a multi-threaded
    # learner sharing its cores with workers slows down instead of collapsing (measured: 2
    # updates/s spinning, 16 sleeping, on 2 busy cores).
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    a = parser().parse_args(argv)
    setup_logging(a.cmd, a.log_level)
    try:
        # The one answer to whether code named by a file may be imported (consent.py).
        with consent.scope(getattr(a, "allow_code", False)):
            return _dispatch(a)
    except (ConfigError, BusError) as e:
        print(f"marl {a.cmd}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _dispatch(a: argparse.Namespace) -> int:
    if a.cmd == "router":
        from marl_zenoh.services import router

        if not a.listen and not a.config:
            a.listen = ["tcp/127.0.0.1:7447"]
        return router.run(a.listen, a.config)
    if a.cmd == "learner":
        from marl_zenoh.services import learner

        cfg = config_mod.load(a.config, a.set)
        run_dir = Path(a.run_dir or f"runs/{a.run}")
        return learner.run(cfg, _link(a), a.run, run_dir, a.resume)
    if a.cmd == "worker":
        from marl_zenoh.services import worker

        cfg = config_mod.load(a.config, a.set)
        envs = a.envs if a.envs is not None else cfg.worker.envs
        if envs < 1:
            raise ConfigError(f"--envs must be >= 1, got {envs}")
        ident = a.id or f"{socket.gethostname()}-{os.getpid()}"
        return worker.run(cfg, _link(a), a.run, ident, envs)
    if a.cmd == "eval":
        return _eval(a)
    if a.cmd == "monitor":
        from marl_zenoh.services import monitor

        return monitor.run(_link(a), a.run, a.once, a.json, a.window)
    if a.cmd == "up":
        from marl_zenoh.services import launcher

        if a.workers < 0:
            raise ConfigError(f"--workers must be >= 0, got {a.workers}")
        if a.envs is not None and a.envs < 1:  # else every worker would fail, and restart
            raise ConfigError(f"--envs must be >= 1, got {a.envs}")
        if a.restarts < 0:
            raise ConfigError(f"--restarts must be >= 0, got {a.restarts}")
        from marl_zenoh.rollout import EVALUATE
        from marl_zenoh.services.worker import acting_policy

        cfg = config_mod.load(a.config, a.set)
        policy = acting_policy(cfg, EVALUATE)  # fail here, not in every child
        run_dir = Path(a.run_dir or f"runs/{a.run}")
        if a.resume:  # before anything starts, as the learner would refuse it later
            from marl_zenoh import checkpoint

            path = run_dir / "checkpoint.pt"
            if not path.exists():
                raise ConfigError(
                    f"--resume: no checkpoint at {path} (--run / --run-dir name the run to "
                    "continue)"
                )
            checkpoint.check_fits(path, checkpoint.load(path), policy.spec, policy.teams)
        if not a.resume and (run_dir / "checkpoint.pt").exists():
            raise ConfigError(
                f"{run_dir} already holds a run: pass --resume to continue it, or "
                "choose another --run / --run-dir"
            )
        return launcher.run(
            _config_args(a),
            a.workers,
            a.envs,
            a.run,
            run_dir,
            a.listen,
            a.eval,
            a.resume,
            a.every,
            a.restarts,
        )
    if a.cmd == "play":
        from marl_zenoh.services import play

        return play.run_cli(config_mod.load(a.config, a.set), a.human, a.checkpoint, a.episodes)
    if a.cmd == "scale":
        return _scale(a)
    raise AssertionError(a.cmd)


def scale_answer(data: bytes, request: str) -> dict[str, Any] | None:
    """A launcher's answer on ctl/scale_ack to `request`, its fields checked: {"workers": N,
    "was": M} or {"refused": reason, "detail": ...}; None for an answer to another request."""
    from marl_zenoh import codec, control

    obj = control.decode_json(data, control.MAX_CTL_BYTES)
    if obj.get("request") != request:
        return None
    if "refused" in obj:
        if not (isinstance(obj["refused"], str) and isinstance(obj.get("detail"), str)):
            raise codec.WireError("bad_type", "refused and detail must be strings")
        return {"refused": obj["refused"][:64], "detail": obj["detail"][:200]}
    counts = [obj.get("workers"), obj.get("was")]
    if not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= 1024 for n in counts):
        raise codec.WireError("bad_type", "workers and was must be counts")
    return {"workers": obj["workers"], "was": obj["was"]}


def _scale(a: argparse.Namespace) -> int:
    """`marl scale N`: put the request on ctl/scale, then wait for the launcher's answer on
    ctl/scale_ack; 0 once it scaled, 1 (with one line saying why) when none did."""
    from marl_zenoh import bus, control, receive, signing
    from marl_zenoh.receive import Receiver, Topic
    from marl_zenoh.services.runtime import incarnation, load_secret

    if a.timeout <= 0:
        raise ConfigError(f"--timeout must be > 0, got {a.timeout}")
    signer = signing.Signer(load_secret())
    keys = bus.Keys(a.run)
    request = secrets.token_hex(8)
    answers: queue.Queue[dict[str, Any]] = queue.Queue()
    unverified: list[str] = []  # why an answer heard was not taken: its signature, malformed

    def take(key: str, answer: dict[str, Any] | None) -> str:
        if answer is None:
            return "other_request"
        answers.put(answer)
        return "accepted"

    acks = Receiver(
        Topic("scale answer", control.MAX_CTL_BYTES, lambda data: scale_answer(data, request)),
        signer,
        take,
        on_refused=lambda key, data, e, admitted: unverified.append(f"{e.reason}: {e.detail}"),
    )
    got: dict[str, Any] | None = None
    session = bus.open_client(_link(a))
    try:
        # Subscribed before the request goes out, so no answer can come before it listens.
        sub = receive.subscribe(session, keys.ctl("scale_ack"), acks)
        key = keys.ctl("scale")
        # Its sender and counter under the signature: the launcher takes each request once.
        data = control.encode_scale(control.ScaleRequest(a.workers, request, incarnation(), 1))
        bus.put(bus.request_publisher(session, key), data, signer.tag(key, data))
        with contextlib.suppress(queue.Empty):
            got = answers.get(timeout=a.timeout)
        del sub
    finally:
        session.close()
    if got is not None and "refused" not in got:
        print(f"run {a.run!r} now has {got['workers']} workers (was {got['was']})")
        return 0
    if got is not None:
        why = f"the launcher of run {a.run!r} refused it ({got['refused']}: {got['detail']})"
        if got["refused"] == "bad_signature" and not signer.enabled:
            why += (
                f"; this command has no run secret: set {signing.SECRET_FILE_ENV}="
                f"<run-dir>/run.secret as `marl up` printed (or {signing.SECRET_ENV})"
            )
    elif unverified:
        why = (
            f"an answer came for run {a.run!r} that this command cannot accept "
            f"({unverified[-1]}), "
            f"and no other within {a.timeout:g} s: is this command's run secret the run's, as "
            "`marl up` printed?"
        )
    else:
        # The answer travels DROP like all control: a launcher may have scaled and its answer
        # been lost, and asking again for the same N is harmless (it answers "now has N").
        why = (
            f"no launcher of run {a.run!r} answered within {a.timeout:g} s: is `marl up --run "
            f"{a.run}` running behind {', '.join(a.connect)}? (If it is, run the same command "
            "again: asking twice for N workers is harmless.)"
        )
    print(f"marl scale: error: {why}", file=sys.stderr)
    return 1


def _eval(a: argparse.Namespace) -> int:
    if a.checkpoint:
        return _eval_checkpoint(a)
    if a.render or a.json:
        raise ConfigError("--render and --json go with --checkpoint")
    if not a.connect or not a.config:
        raise ConfigError("eval needs --checkpoint, or --config and --connect for a live run")
    from marl_zenoh.services import worker

    cfg = config_mod.load(a.config, a.set)
    out = Path(a.out) if a.out else None
    return worker.run_evaluator(cfg, _link(a), a.run, out)


def _eval_checkpoint(a: argparse.Namespace) -> int:
    """`marl eval --checkpoint`: evaluate once without noise, print a table (or with --json one
    JSON object), and with --render write the episode on the first seed as a GIF."""
    from marl_zenoh.render import check_gif_path

    if a.episodes is not None and a.episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {a.episodes}")
    gif = check_gif_path(a.render) if a.render else None  # before a long evaluation
    with consent.reading(a.checkpoint):  # what its config names is the checkpoint's code
        return _eval_checkpoint_read(a, gif)


def _eval_checkpoint_read(a: argparse.Namespace, gif: Path | None) -> int:
    from marl_zenoh.evaluation import evaluate
    from marl_zenoh.learner import policy_from_checkpoint
    from marl_zenoh.render import render_env, render_episode
    from marl_zenoh.report import table

    cfg, spec, policy = policy_from_checkpoint(Path(a.checkpoint))
    if gif is not None:
        render_env(cfg.env).close()  # an env that cannot draw frames fails here, not after
    episodes = a.episodes or cfg.eval.episodes
    seed = cfg.eval.seed if a.seed is None else a.seed
    result = evaluate(policy, cfg.env, spec, episodes, seed)
    frames = render_episode(cfg, spec, policy, gif, seed=seed) if gif is not None else 0
    if a.json:
        out = {"checkpoint": a.checkpoint, "env": spec.env, "seed": seed, **result}
        if gif is not None:
            out["render"], out["frames"] = str(gif), frames
        print(json.dumps(out))
        return 0
    print(f"{spec.env}, checkpoint {a.checkpoint} (weights v{policy.version}): {episodes} "
          f"episodes without noise on seeds {seed}-{seed + episodes - 1}")  # fmt: skip
    print(table(result))
    if gif is not None:
        print(f"wrote {gif} ({frames} frames: the episode on seed {seed})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
