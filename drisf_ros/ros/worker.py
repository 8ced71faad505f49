"""The node worker's plumbing (no rclpy): the newest-first queue between the input callbacks and
the worker, the job it carries, and the per-key log throttle."""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from drisf_ros.core.stereo_set import StereoFrame

__all__ = ['Job', 'LatestQueue', 'Throttle']


class LatestQueue:
    """A bounded queue that keeps the newest items: a put beyond ``capacity`` drops the oldest
    (counted in ``dropped``). Thread-safe; ``get`` waits up to ``timeout`` seconds."""

    def __init__(self, capacity: int = 1) -> None:
        if capacity < 1:
            msg = f'queue capacity must be >= 1; got {capacity}'
            raise ValueError(msg)
        self._items: deque = deque()
        self.capacity = capacity
        self.dropped = 0
        self.put_count = 0
        self.max_length = 0
        self._cond = threading.Condition()

    def put(self, item: Any) -> None:
        with self._cond:
            self._items.append(item)
            self.put_count += 1
            while len(self._items) > self.capacity:
                self._items.popleft()
                self.dropped += 1
            self.max_length = max(self.max_length, len(self._items))
            self._cond.notify()

    def get(self, timeout: float) -> Any | None:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def clear(self) -> int:
        with self._cond:
            n = len(self._items)
            self._items.clear()
            self.dropped += n
            return n

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


@dataclass
class Job:
    frame: StereoFrame
    stamp_ns: int
    received: float  # time.monotonic() when the message completing the set arrived
    segment: int = 0  # its place in the input stream (ros.assembler): gaps are judged on it
    sequence: int = 0


class Throttle:
    """At most one log line per key every ``period`` seconds; counts what it held back."""

    def __init__(self, period: float) -> None:
        self.period = period
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, key: str) -> int | None:
        """None to stay quiet, else the number of lines held back since the last one."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period:
                self._held[key] = self._held.get(key, 0) + 1
                return None
            self._last[key] = now
            return self._held.pop(key, 0)
