"""One learner per run: the claim a learner makes before it writes anything."""

from __future__ import annotations

import time
from typing import Any

from marl_zenoh import bus
from marl_zenoh.config import ConfigError
from marl_zenoh.signing import incarnation_time

# A learner that finds a later claim than its own on the run waits this long for that learner
# to give way (it gives up on seeing this one's); then this one gives up too.
CLAIM_WAIT_S = 5.0


def _rank(ident: str) -> tuple[int, str]:
    """The order of two claims on a run: the earlier start first, the id breaking a tie; an id
    without a start time (not a learner's) ranks after every learner's."""
    started = incarnation_time(ident)
    return (1 << 63 if started is None else started, ident)


def claim(session: Any, keys: bus.Keys, me: str) -> Any:
    """Claim the run for the learner `me`, or raise ConfigError: one learner per run. The token
    is declared first, then the tokens are asked for; two learners starting together each see
    the other (whichever asks last sees the other's token), and the later claim gives up. One
    that sees only later claims waits CLAIM_WAIT_S for them to give way, then gives up too:
    two learners on one run would hand out two sets of versions and credit and write one
    run dir, so when in doubt neither goes on. Returns the token, which stays declared."""
    token = bus.declare_token(session, keys.alive("learner", me))
    mine = _rank(me)
    deadline = time.monotonic() + CLAIM_WAIT_S
    while True:
        others = [
            key.rsplit("/", 1)[-1]
            for key in bus.alive_now(session, keys.alive_role("learner"), timeout_s=2.0)
        ]
        others = sorted((o for o in others if o != me), key=_rank)
        if not others:
            return token
        if _rank(others[0]) < mine or time.monotonic() > deadline:
            token.undeclare()
            waited = (
                "" if _rank(others[0]) < mine else f" that did not give way in {CLAIM_WAIT_S:g} s"
            )
            raise ConfigError(
                f"run {keys.run!r} already has a learner ({others[0]}){waited}: stop it first, "
                "or use another --run"
            )
        time.sleep(0.1)
