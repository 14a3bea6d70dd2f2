"""The learner's inbox: fair room per key, nothing lost or duplicated, whatever arrives."""

from __future__ import annotations

from collections import deque

from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from marl_zenoh.services.inbox import Inbox

K = "marl/r/transitions/"


def test_an_empty_message_after_another_on_one_key_is_handed_out() -> None:
    inbox = Inbox()
    assert inbox.offer(K + "x", b"abc", None) and inbox.offer(K + "x", b"", None)
    assert inbox.get(0) == (K + "x", b"abc", None)
    assert inbox.get(0) == (K + "x", b"", None)
    assert inbox.get(0) is None and len(inbox) == 0


def test_a_strangers_flood_takes_the_pool_at_most_and_never_a_booked_workers_room() -> None:
    inbox = Inbox(key_messages=4, key_bytes=100, pool_messages=8, pool_bytes=1000)
    inbox.book("w0")
    flooded = sum(inbox.offer(K + "x", b"." * 10, None) for _ in range(100))
    assert flooded == 2  # a quarter of the pool for one key
    many = sum(inbox.offer(K + f"made-up-{i}", b"." * 10, None) for i in range(100))
    assert many == 6  # the rest of the pool, then nothing
    assert all(inbox.offer(K + "w0", b"." * 25, None) for _ in range(4))  # its own room
    assert not inbox.offer(K + "w0", b".", None)  # 4 messages, 100 bytes: full
    assert inbox.dropped == 100 - 2 + 100 - 6 + 1
    # Booked keys are served first, then the pool's keys in turn.
    assert [inbox.get(0)[0] for _ in range(4)] == [K + "w0"] * 4  # type: ignore[index]
    assert inbox.get(0)[0] == K + "x"  # type: ignore[index]
    assert inbox.get(0)[0] == K + "made-up-0"  # type: ignore[index]


def test_an_empty_booked_key_takes_one_message_of_any_size_and_keys_take_turns() -> None:
    inbox = Inbox(key_messages=4, key_bytes=10)
    for w in ("w0", "w1"):
        inbox.book(w)
        assert inbox.offer(K + w, b"." * 50, None)  # larger than its room: one fits
        assert not inbox.offer(K + w, b".", None)
        assert inbox.offer(K + w + "x", b".", None)  # another key, the pool
    inbox.get(0)
    assert inbox.offer(K + "w0", b"." * 6, None) and inbox.offer(K + "w0", b"." * 4, None)
    order = [inbox.get(0)[0].rsplit("/", 1)[-1] for _ in range(5)]  # type: ignore[index]
    assert order == ["w1", "w0", "w0", "w0x", "w1x"]


def test_unbooking_a_worker_moves_its_key_back_to_the_pool() -> None:
    inbox = Inbox(key_messages=2, pool_messages=4)
    inbox.book("w0")
    assert inbox.offer(K + "w0", b"a", None) and inbox.offer(K + "w0", b"b", None)
    inbox.unbook("w0")
    assert inbox.offer(K + "w0", b"c", None)  # the pool's quarter: 1 message per key
    assert not inbox.offer(K + "w0", b"d", None)
    assert [inbox.get(0)[1] for _ in range(3)] == [b"a", b"b", b"c"]  # type: ignore[index]
    assert inbox.get(0) is None


KEYS = [K + w for w in ("w0", "w1", "w2", "x")]


class InboxMachine(RuleBasedStateMachine):
    """Random offers, takes, books and unbooks: each key's accepted messages come out once, in
    the order they went in; no room is ever exceeded; the counters match what is queued."""

    def __init__(self) -> None:
        super().__init__()
        self.inbox = Inbox(key_messages=3, key_bytes=64, pool_messages=8, pool_bytes=96)
        self.expected: dict[str, deque[bytes]] = {k: deque() for k in KEYS}
        self.serial = 0

    @rule(key=st.sampled_from(KEYS), size=st.integers(0, 80))
    def offer(self, key: str, size: int) -> None:
        self.serial += 1
        data = self.serial.to_bytes(4, "big") * (size // 4 + 1)
        data = data[:size] if size >= 4 else self.serial.to_bytes(4, "big")
        dropped = self.inbox.dropped
        if self.inbox.offer(key, data, None):
            self.expected[key].append(data)
        else:
            assert self.inbox.dropped == dropped + 1

    @rule(worker=st.sampled_from(["w0", "w1", "w2"]))
    def book(self, worker: str) -> None:
        self.inbox.book(worker)

    @rule(worker=st.sampled_from(["w0", "w1", "w2"]))
    def unbook(self, worker: str) -> None:
        self.inbox.unbook(worker)

    @precondition(lambda self: any(self.expected.values()))
    @rule()
    def take(self) -> None:
        item = self.inbox.get(0)
        assert item is not None
        key, data, _ = item
        assert self.expected[key].popleft() == data

    @precondition(lambda self: not any(self.expected.values()))
    @rule()
    def take_from_empty(self) -> None:
        assert self.inbox.get(0) is None

    @invariant()
    def rooms_hold(self) -> None:
        inbox = self.inbox
        assert len(inbox) == sum(len(q) for q in self.expected.values())
        pool = [(k, d) for k, q in inbox.queues.items() for d, _, booked in q if not booked]
        assert inbox.pool_n == len(pool) <= inbox.pool_messages
        assert inbox.pool_used == sum(len(d) for _, d in pool) <= inbox.pool_bytes
        for key, (n, nbytes) in inbox.held.items():
            room = [d for d, _, booked in inbox.queues[key] if booked]
            assert n == len(room) <= inbox.key_messages
            assert nbytes == sum(map(len, room))
            assert nbytes <= inbox.key_bytes or n == 1


InboxMachine.TestCase.settings = settings(max_examples=150, stateful_step_count=60, deadline=None)
test_the_inbox_under_random_traffic = InboxMachine.TestCase
