"""The learner holds every worker to the credit it granted (issue 9): a worker, or anyone holding
the run secret, cannot push more than its share into the replay. Messages go through the wire
codec into the services' learner, as from a worker; grants come back through its own encoder."""

from __future__ import annotations

from pathlib import Path

from marl_zenoh import bus, config, control, wire
from marl_zenoh.services.learner import Learner
from tests.helpers import ROOT, random_transitions

SLACK = 100


class Books:
    """A learner without a bus: its credit grants are kept, its inbox is fed by hand."""

    def __init__(self, tmp_path: Path):
        cfg = config.load(ROOT / "configs/simple_speaker_listener.toml", [
            "algo.hidden=16", "learner.learning_starts=200", f"learner.insert_slack={SLACK}",
        ])  # fmt: skip
        self.learner = Learner(cfg, bus.Keys("default"), tmp_path, session=None)
        self.grants: list[bytes] = []
        self.learner.credit_pub = None
        self.learner.put = self.keep  # type: ignore[method-assign]
        self.seq: dict[str, int] = {}
        self.hellos = 0

    def keep(self, _pub: object, _key: str, data: bytes) -> None:
        """The learner's publish, here: the grant kept instead of sent."""
        self.grants.append(data)

    def join(self, worker: str) -> None:
        """Its token, and its hello: the learner credits only ids it heard a valid message from."""
        self.learner.on_alive(f"marl/default/alive/worker/{worker}", True)
        self.hellos += 1
        hello = wire.HelloMsg(worker, "inc", self.learner.incarnation, self.hellos, 1)
        self.learner.handle(f"marl/default/transitions/{worker}", wire.encode_hello(hello))

    def leave(self, worker: str) -> None:
        self.learner.on_alive(f"marl/default/alive/worker/{worker}", False)

    def grant(self, worker: str) -> tuple[tuple[str, int], int]:
        """Credit now, as the learner's loop grants it: (the label, the limit) for `worker`."""
        self.learner.grant_credit(force=True)
        learner, mine = control.decode_credit(self.grants[-1], worker)
        assert learner == self.learner.incarnation and mine is not None
        return (learner, mine[0]), mine[1]

    def send(self, worker: str, n: int, credit: tuple[str, int]) -> bool:
        """n transitions under `credit`; whether the replay took them."""
        seq = self.seq.get(worker, 0)
        self.seq[worker] = seq + 1
        t = random_transitions(n, self.learner.spec, seed=seq)
        msg = wire.TransitionMsg(worker, "inc", seq, 0, t, [], 1, credit)
        before = self.learner.core.inserted
        self.learner.handle(f"marl/default/transitions/{worker}", wire.encode_transitions(msg))
        return self.learner.core.inserted == before + n

    def refused(self) -> dict[str, int]:
        return self.learner.rejected.snapshot()


def test_a_worker_gets_no_more_than_its_credit(tmp_path: Path) -> None:
    books = Books(tmp_path)
    books.join("w1")
    label, limit = books.grant("w1")
    assert limit == 200 + SLACK  # learning_starts plus the slack, all to the one worker
    assert books.send("w1", limit - 10, label)
    assert not books.send("w1", 11, label)  # one beyond what is left
    assert books.send("w1", 10, label)  # exactly what is left
    assert not books.send("w1", 1, label)
    assert not books.send("w1", 1, (label[0], label[1] + 1))  # an epoch never granted
    assert books.refused() == {"over_credit": 3}
    # Refused data is not a gap: the next message is judged from the refused one's seq.
    assert books.learner.workers["w1"].gaps == 0


def test_a_batch_in_flight_across_a_rejoin_spends_the_old_epochs_credit(tmp_path: Path) -> None:
    books = Books(tmp_path)
    books.join("w1")
    old, limit = books.grant("w1")
    assert books.send("w1", 100, old)
    books.leave("w1")  # its token went (a link cut); it comes back before its last batch lands
    books.join("w1")
    new, _ = books.grant("w1")
    assert new[1] == old[1] + 1
    unused = limit - 100
    assert books.send("w1", unused - 5, old)  # sent under the old epoch: its unused credit
    assert not books.send("w1", 6, old)  # but no more than that
    assert books.send("w1", 5, old)
    assert books.refused() == {"over_credit": 1}
    # The new epoch's credit is whole: what the worker counts from zero in it.
    assert books.learner.workers["w1"].credited == 0


def test_a_batch_landing_after_its_worker_was_marked_gone_spends_its_retired_credit(
    tmp_path: Path,
) -> None:
    """The router restarts: the learner sees the worker's token go before the worker's last
    batch, labelled with the epoch just retired, lands."""
    books = Books(tmp_path)
    books.join("w1")
    label, limit = books.grant("w1")
    assert books.send("w1", limit - 50, label)
    books.leave("w1")
    assert books.send("w1", 30, label)
    assert not books.send("w1", 21, label)
    assert books.send("w1", 20, label)
    assert books.refused() == {"over_credit": 1}


def test_a_predecessor_learners_credit_buys_the_slack_once(tmp_path: Path) -> None:
    """A resumed learner cannot know what its predecessor granted: batches labelled with another
    learner (or with none) get insert_slack per worker id, once."""
    books = Books(tmp_path)
    assert books.send("w2", SLACK - 1, ("learner-before", 4))
    assert not books.send("w2", 2, ("learner-before", 4))
    assert books.send("w2", 1, ("", 0))  # a sender that does not say: the same allowance
    assert not books.send("w2", 1, ("", 0))
    assert books.refused() == {"over_credit": 2}


def test_a_refused_signed_batch_is_booked_against_the_grant_and_is_no_gap(tmp_path: Path) -> None:
    """A worker whose batch the learner refuses for what it holds (here an observation beyond
    env.obs_bound) spent that credit as the worker counts it: the learner books it, so the
    worker's room on both sides agrees and nothing starves; the next batch is no gap."""
    books = Books(tmp_path)
    books.join("w1")
    label, limit = books.grant("w1")
    t = random_transitions(50, books.learner.spec, seed=9)
    t.obs[0][3, 0] = 2e6
    bad = wire.TransitionMsg("w1", "inc", 0, 0, t, [], 1, label)
    books.seq["w1"] = 1
    books.learner.handle("marl/default/transitions/w1", wire.encode_transitions(bad))
    assert books.refused() == {"obs_bound": 1}
    w1 = books.learner.workers["w1"]
    assert (w1.credited, w1.refused, w1.last_seq) == (50, 50, 0)
    assert books.send("w1", limit - 50, label)  # exactly the room the worker counts
    assert not books.send("w1", 1, label)
    assert w1.gaps == 0
