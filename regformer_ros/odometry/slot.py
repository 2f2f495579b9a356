"""The node's drop policy: a bounded, thread-safe "latest wins" queue between the thread that
receives scans and the tracking lane's thread. Putting into a full slot drops the oldest
pending scan (counted), so the tracking lane always takes the newest and the queue never
grows; ``Inbox`` adds the network lane's answers, which are never dropped.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Callable, Deque, Generic, Optional, TypeVar


T_item = TypeVar("T_item")


class LatestSlot(Generic[T_item]):
    """Bounded thread-safe "latest wins" queue (capacity >= 1, default 1).

    ``put`` never blocks: when the slot is full the OLDEST pending item is dropped (counted in
    ``dropped``). ``get`` blocks until an item is there, the timeout passes, or ``close()``.
    Items come out oldest first, so with capacity 1 the consumer always gets the newest.
    """

    def __init__(self, capacity: int = 1):
        if isinstance(capacity, bool) or int(capacity) != capacity or capacity < 1:
            raise ValueError(f"capacity must be an integer >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self._items: Deque[T_item] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self.put_count = 0
        self.dropped = 0

    def put(self, item: T_item) -> Optional[T_item]:
        """Queue ``item``; returns the item dropped to make room (None if nothing was dropped)."""
        with self._cond:
            if self._closed:
                raise RuntimeError("LatestSlot is closed")
            dropped = None
            if len(self._items) >= self.capacity:
                dropped = self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.put_count += 1
            self._cond.notify()
            return dropped

    def _wait(self, ready: Callable[[], bool], timeout: Optional[float]) -> bool:
        """With the lock held: wait until ``ready()`` -> True, or False after ``timeout``
        seconds or once closed (and not ready)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not ready():
            if self._closed:
                return False
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return False
            self._cond.wait(remaining)
        return True

    def get(self, timeout: Optional[float] = None) -> Optional[T_item]:
        """Oldest pending item, or None after ``timeout`` seconds or once closed and empty."""
        with self._cond:
            if not self._wait(lambda: bool(self._items), timeout):
                return None
            return self._items.popleft()

    def clear(self) -> int:
        """Discard pending items (not counted as dropped); returns how many."""
        with self._cond:
            n = len(self._items)
            self._items.clear()
            return n

    def close(self) -> None:
        """Wake every waiting ``get``; later ``put`` calls raise."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


class Inbox(LatestSlot[T_item]):
    """The node's tracking thread takes two kinds of work: scans (a :class:`LatestSlot`:
    latest wins, bounded) and the network lane's answers (first in, first out: every answer
    is applied, in order). :meth:`get_any` returns an answer before a scan, so a pair's answer
    is applied before the scan after it is tracked."""

    def __init__(self, capacity: int = 1):
        super().__init__(capacity)
        self._answers: Deque[object] = deque()

    def put_answer(self, item: object) -> None:
        """Queue a network-lane answer (never dropped)."""
        with self._cond:
            if self._closed:
                return
            self._answers.append(item)
            self._cond.notify()

    def get_any(self, timeout: Optional[float] = None):
        """-> ("answer", item), ("scan", item), or None after ``timeout`` / once closed."""
        with self._cond:
            if not self._wait(lambda: bool(self._answers or self._items), timeout):
                return None
            if self._answers:
                return "answer", self._answers.popleft()
            return "scan", self._items.popleft()

    def clear(self) -> int:
        """Discard pending scans and answers; returns how many scans."""
        with self._cond:
            self._answers.clear()
        return super().clear()
