"""A bounded mailbox per graph edge; backpressure is the edge's policy, not a stage's.

- ``latest``: a full mailbox drops its *oldest* item to admit the new one and counts the
  drop. A live camera never waits for a slow consumer; the consumer sees the newest frame.
- ``block``: a full mailbox makes the producer wait. Lossless and order-keeping; replay.

Both wake up regularly to look at a stop event, so no thread can hang on a mailbox
after the graph was told to stop.
"""
from __future__ import annotations

import collections
import threading
from typing import Any

POLICIES = ("latest", "block")

# Marks the end of the stream on an edge; passes through every stage and sink thread.
EOS = object()


class MailboxClosed(Exception):
    pass


class Mailbox:
    def __init__(self, name: str, capacity: int = 4, policy: str = "block") -> None:
        if policy not in POLICIES:
            raise ValueError(f"mailbox {name}: policy must be one of {POLICIES}, got {policy!r}")
        if capacity < 1:
            raise ValueError(f"mailbox {name}: capacity must be >= 1, got {capacity}")
        self.name = name
        self.capacity = capacity
        self.policy = policy
        self.drops = 0
        self.puts = 0
        self.max_depth = 0
        self._items: collections.deque[Any] = collections.deque()
        self._lock = threading.Lock()
        self._not_empty = threading.Condition(self._lock)
        self._not_full = threading.Condition(self._lock)
        self._closed = False

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def put(self, item: Any, stop: threading.Event | None = None, poll_s: float = 0.05) -> bool:
        """Enqueue ``item``. Returns False if the graph stopped before it could be queued.

        The end-of-stream marker is always queued, without evicting or waiting.
        """
        with self._lock:
            if self._closed:
                raise MailboxClosed(self.name)
            if item is EOS:
                # The end marker rides beyond capacity: it must neither evict the last
                # frame nor wait behind it.
                self._items.append(item)
                self._not_empty.notify()
                return True
            if len(self._items) >= self.capacity and self.policy == "latest":
                self._items.popleft()
                self.drops += 1
            while len(self._items) >= self.capacity:
                if stop is not None and stop.is_set():
                    return False
                if self._closed:
                    raise MailboxClosed(self.name)
                self._not_full.wait(poll_s)
            self._items.append(item)
            self.puts += 1
            self.max_depth = max(self.max_depth, len(self._items))
            self._not_empty.notify()
            return True

    def get(self, stop: threading.Event | None = None, poll_s: float = 0.05, timeout: float | None = None) -> Any:
        """Dequeue the oldest item. Returns EOS if the graph stopped (or on timeout)."""
        waited = 0.0
        with self._lock:
            while not self._items:
                if stop is not None and stop.is_set():
                    return EOS
                if timeout is not None and waited >= timeout:
                    return EOS
                self._not_empty.wait(poll_s)
                waited += poll_s
            item = self._items.popleft()
            self._not_full.notify()
            return item

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._not_full.notify_all()
            self._not_empty.notify_all()
