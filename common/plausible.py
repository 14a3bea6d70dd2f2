"""What plausible env data looks like, checked in one place: the worker drops the rows its env
got wrong before sending them, and the learner refuses a message holding any (a finite but
absurd number poisons the statistics it enters)."""

from __future__ import annotations

from typing import Any

import numpy as np

from marl_zenoh.codec import WireError
from marl_zenoh.replay import Transitions

MAX_ABS_REWARD = 1e6
MAX_ABS_RETURN = 1e9
MAX_ABS_OBS = 1e6  # the default of env.obs_bound
# An acting policy's log-probability of its action: far inside this for any real policy.
MAX_ABS_LOGP = 1e3


def row_defects(
    t: Transitions, obs_bound: float = MAX_ABS_OBS
) -> tuple[np.ndarray, dict[str, int]]:
    """Which rows a learner takes (a mask), and the rest counted by reason: a non-finite
    number, an observation beyond obs_bound, a reward beyond MAX_ABS_REWARD, an action outside
    the stored form's [0, 1], a log-probability beyond MAX_ABS_LOGP. Workers drop the bad rows
    before sending; the learner refuses a message holding any."""
    good = np.ones(len(t), np.bool_)
    counts: dict[str, int] = {}

    def flag(reason: str, bad: Any) -> None:
        new = np.asarray(bad, np.bool_) & good
        if new.any():
            counts[reason] = counts.get(reason, 0) + int(new.sum())
            good[new] = False

    for per_agent in (t.obs, t.next_obs, t.act):
        for x in per_agent:
            flag("non_finite", ~np.isfinite(x).all(axis=1))
    for r in (*t.rew, *t.logp):
        flag("non_finite", ~np.isfinite(r))
    for per_agent in (t.obs, t.next_obs):
        for x in per_agent:
            flag("obs_bound", (np.abs(x) > obs_bound).any(axis=1))
    for r in t.rew:
        flag("rew_bound", np.abs(r) > MAX_ABS_REWARD)
    for a in t.act:
        flag("act_range", ((a < 0.0) | (a > 1.0)).any(axis=1))
    for lp in t.logp:
        flag("logp_bound", np.abs(lp) > MAX_ABS_LOGP)
    return good, counts


def refuse_defects(t: Transitions, obs_bound: float = MAX_ABS_OBS) -> None:
    """WireError naming the first defect (by row_defects' reasons) of rows that must all be
    good, and how many rows have one."""
    good, counts = row_defects(t, obs_bound)
    if counts:
        reason = next(iter(counts))
        text = {
            "non_finite": "a non-finite number",
            "obs_bound": f"observations beyond {obs_bound:g}",
            "rew_bound": f"a reward beyond {MAX_ABS_REWARD:g}",
            "act_range": "an action outside [0, 1]",
            "logp_bound": f"a log-probability beyond {MAX_ABS_LOGP:g}",
        }[reason]
        first = int(np.flatnonzero(~good)[0])
        n_bad = sum(counts.values())
        raise WireError(reason, f"{text} in row {first} ({n_bad} of {len(t)} rows are bad)")
