"""The control loop's inbox: requests from other threads, for the next tick.

The API's threads put goals and stream messages here; each tick takes what
arrived at once.  A stop is not queued behind anything: it raises the stop
epoch, a counter the next tick reads, and every request carries the epoch it
arrived in, so one that arrived before a stop is canceled however late it is
applied.  The inbox is bounded: beyond :attr:`Inbox.capacity` requests, goals
are refused and stream messages dropped (and counted).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class Inbox(Generic[T]):
    """A bounded, thread-safe queue of requests stamped with the stop epoch.

    Args:
        capacity: most requests waiting for a tick.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._lock = threading.Lock()
        self._items: deque[tuple[int, T]] = deque()
        self._stop_epoch = 0
        self.dropped = 0  # stream messages dropped or replaced before a tick took them

    @property
    def stop_epoch(self) -> int:
        """How many stops were requested so far."""
        return self._stop_epoch

    def __len__(self) -> int:
        return len(self._items)

    def request_stop(self) -> int:
        """Raise the stop epoch; returns the new one."""
        with self._lock:
            self._stop_epoch += 1
            return self._stop_epoch

    def add(self, item: T, epoch: int | None = None) -> bool:
        """Queue ``item`` (arrived in ``epoch``, default now); False when the inbox is full."""
        with self._lock:
            if len(self._items) >= self.capacity:
                return False
            self._items.append((self._stop_epoch if epoch is None else epoch, item))
            return True

    def add_latest(self, item: T, epoch: int | None, compare: Callable[[T], str]) -> None:
        """Queue a stream message, where only the newest of a stream matters.

        ``compare(last)`` judges ``item`` against the last request waiting:
        ``"replace"`` it (a newer message of the same stream: the older is never
        planned), ``"drop"`` ``item`` (an older or repeated one), or ``"add"``.
        What is replaced, dropped or does not fit is counted in :attr:`dropped`.
        """
        with self._lock:
            epoch = self._stop_epoch if epoch is None else epoch
            verdict = "add"
            if self._items:
                last_epoch, last = self._items[-1]
                verdict = compare(last) if epoch >= last_epoch else "add"
            if verdict == "replace":
                self._items[-1] = (epoch, item)
            elif verdict == "add" and len(self._items) < self.capacity:
                self._items.append((epoch, item))
                return
            self.dropped += 1

    def take(self) -> tuple[list[tuple[int, T]], int]:
        """Everything waiting, and the stop epoch now."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            return items, self._stop_epoch
