"""The learner's inbox: what the subscriber's thread hands the loop, with fair room.

One queue per key, taken round-robin, booked keys before the others. A booked key (that of a
worker the learner keeps books for, `.../transitions/<id>`: a valid signed message came from
it) has room of its own, up to
KEY_MESSAGES messages and KEY_BYTES bytes, and an empty one always takes one message, whatever
its size (the subscriber bounds sizes before anything is offered). Every other key shares one
small pool, in which no key holds more than a quarter. So no key, known or not, can take
another's room: a stranger's flood fills the pool at most, and a booked worker's batches
always fit as long as it keeps to its own room (credit bounds what an honest one sends).
"""

from __future__ import annotations

import threading
from collections import deque

KEY_MESSAGES = 64
KEY_BYTES = 16 << 20
POOL_MESSAGES = 256
POOL_BYTES = 64 << 20


class Inbox:
    """offer() never blocks: a message that does not fit is refused (False) and counted in
    `dropped`. get() hands out the next message, booked keys first, each key in turn."""

    def __init__(
        self,
        key_messages: int = KEY_MESSAGES,
        key_bytes: int = KEY_BYTES,
        pool_messages: int = POOL_MESSAGES,
        pool_bytes: int = POOL_BYTES,
    ):
        self.key_messages, self.key_bytes = key_messages, key_bytes
        self.pool_messages, self.pool_bytes = pool_messages, pool_bytes
        self.pool_key_messages = max(1, pool_messages // 4)
        self.cond = threading.Condition()
        # key -> its messages (payload, tag, whether it was offered as booked)
        self.queues: dict[str, deque[tuple[bytes, bytes | None, bool]]] = {}
        self.booked: set[str] = set()
        self.ready: dict[bool, deque[str]] = {True: deque(), False: deque()}
        self.held: dict[str, list[int]] = {}  # booked key -> [messages, bytes] in its room
        self.pool_held: dict[str, int] = {}  # key -> its messages in the pool
        self.pool_n = 0
        self.pool_used = 0  # bytes
        self.dropped = 0  # offered and not taken in: no room

    def __len__(self) -> int:
        with self.cond:
            return sum(len(q) for q in self.queues.values())

    def book(self, worker: str) -> None:
        """The key of `worker` (its last part) has room of its own from now on (its queued
        messages keep what they took)."""
        with self.cond:
            if worker in self.booked:
                return
            self.booked.add(worker)
            self._move(worker, False, True)

    def unbook(self, worker: str) -> None:
        """The key of `worker` shares the pool again (its books were dropped)."""
        with self.cond:
            if worker not in self.booked:
                return
            self.booked.discard(worker)
            self._move(worker, True, False)

    def _move(self, worker: str, was: bool, now: bool) -> None:
        for key in [k for k in self.ready[was] if k.rsplit("/", 1)[-1] == worker]:
            self.ready[was].remove(key)
            self.ready[now].append(key)

    def offer(self, key: str, data: bytes, tag: bytes | None) -> bool:
        n = len(data)
        worker = key.rsplit("/", 1)[-1]
        with self.cond:
            booked = worker in self.booked
            if booked:
                held = self.held.setdefault(key, [0, 0])
                if held[0] and (held[0] >= self.key_messages or held[1] + n > self.key_bytes):
                    self.dropped += 1
                    return False
                held[0] += 1
                held[1] += n
            else:
                mine = self.pool_held.get(key, 0)
                if (
                    mine >= self.pool_key_messages
                    or self.pool_n >= self.pool_messages
                    or self.pool_used + n > self.pool_bytes
                ):
                    self.dropped += 1
                    return False
                self.pool_held[key] = mine + 1
                self.pool_n += 1
                self.pool_used += n
            queue = self.queues.get(key)
            if queue is None:
                queue = self.queues[key] = deque()
                self.ready[booked].append(key)
            queue.append((data, tag, booked))
            self.cond.notify()
        return True

    def get(self, timeout: float) -> tuple[str, bytes, bytes | None] | None:
        """The next message (booked keys first, each key in turn); with a timeout > 0 waits
        that long for one; None if none."""
        with self.cond:
            if not self.queues and timeout > 0:
                self.cond.wait(timeout)
            ready = self.ready[True] or self.ready[False]
            if not ready:
                return None
            key = ready.popleft()
            queue = self.queues[key]
            data, tag, booked = queue.popleft()
            if queue:
                ready.append(key)
            else:
                del self.queues[key]
            if booked:
                held = self.held[key]
                held[0] -= 1
                held[1] -= len(data)
                if not held[0]:
                    del self.held[key]
            else:
                left = self.pool_held[key] - 1
                if left:
                    self.pool_held[key] = left
                else:
                    del self.pool_held[key]
                self.pool_n -= 1
                self.pool_used -= len(data)
            return key, data, tag
