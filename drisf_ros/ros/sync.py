"""Time synchronisation of several input streams, without ROS (message_filters' Python policies).

Items are fed one at a time as ``add(index, stamp_ns, item)``: ``index`` is the input
(0..n_inputs-1), ``stamp_ns`` the header stamp in integer nanoseconds (exact keys), ``item`` any
object (a message, a decoded array). ``add`` returns the sets that fired, each a tuple of items
ordered by input index. Everything is deterministic: the result depends only on the sequence
of calls (and, for headerless items, on the injected clock).

Semantics follow the Python ``message_filters`` (ROS 2):

- each input keeps a queue ``{stamp_ns: item}``; an item with a stamp already queued on the
  same input replaces it (counted in ``dropped_duplicate``); beyond ``queue_size`` items the
  oldest stamp is evicted (counted in ``dropped_overflow``);
- :class:`ExactTimeSynchronizer`: a set fires when every input holds the same stamp;
- :class:`ApproximateTimeSynchronizer`: when an item arrives, every other input's candidates
  are its items within ``slop`` of the new stamp, closest first; the first combination (in
  that order) whose ``max - min`` stamp is strictly below ``slop`` fires and its items are
  removed. Older unmatched items are not discarded by a firing; they age out by overflow.

With ``monotonic=True`` (not in message_filters) a firing also discards, on each input, the
items older than the stamp it used there (``dropped_stale``), and a later item at or before
that stamp is dropped on arrival (also ``dropped_stale``), so fired sets never go back in time.
An optional input (one that may be missing from a set) is the caller's business: e.g. run a
second synchroniser without it.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from typing import Any

__all__ = ['SyncError', 'ExactTimeSynchronizer', 'ApproximateTimeSynchronizer']


class SyncError(ValueError):
    """Invalid synchroniser configuration or input index/stamp."""


class _Synchronizer:
    """Queues and counters shared by both policies."""

    def __init__(self, n_inputs: int, queue_size: int, *, monotonic: bool = False) -> None:
        if int(n_inputs) < 1:
            msg = f'n_inputs must be >= 1; got {n_inputs}'
            raise SyncError(msg)
        if int(queue_size) < 1:
            msg = f'queue_size must be >= 1; got {queue_size}'
            raise SyncError(msg)
        self.n_inputs = int(n_inputs)
        self.queue_size = int(queue_size)
        self.monotonic = bool(monotonic)
        self.queues: list[dict[int, Any]] = [{} for _ in range(self.n_inputs)]
        self.fired = 0
        self.dropped_overflow = [0] * self.n_inputs
        self.dropped_duplicate = [0] * self.n_inputs
        self.dropped_stale = [0] * self.n_inputs
        self.dropped_headerless = [0] * self.n_inputs
        self.dropped_cleared = [0] * self.n_inputs
        # Per input, the stamp of the item used by the last fired set (monotonic mode).
        self._last_fired: list[int | None] = [None] * self.n_inputs

    @property
    def dropped(self) -> int:
        """All items that never reached a fired set, over all inputs and reasons."""
        return sum(
            sum(c)
            for c in (self.dropped_overflow, self.dropped_duplicate, self.dropped_stale, self.dropped_headerless, self.dropped_cleared)
        )

    def pending(self, index: int | None = None) -> int:
        """Items waiting in one input's queue, or in all queues."""
        if index is None:
            return sum(len(q) for q in self.queues)
        return len(self.queues[self._check_index(index)])

    def clear(self) -> None:
        """Forget every queued item (counted in ``dropped_cleared``) and the monotonic history."""
        for i, q in enumerate(self.queues):
            self.dropped_cleared[i] += len(q)
            q.clear()
        self._last_fired = [None] * self.n_inputs

    def _check_index(self, index: int) -> int:
        if not 0 <= int(index) < self.n_inputs:
            msg = f'input index must be in 0..{self.n_inputs - 1}; got {index}'
            raise SyncError(msg)
        return int(index)

    def _insert(self, index: int, stamp_ns: int, item: Any) -> bool:
        """Queue an item; False when it was dropped as stale."""
        last = self._last_fired[index]
        if self.monotonic and last is not None and stamp_ns <= last:
            self.dropped_stale[index] += 1
            return False
        queue = self.queues[index]
        if stamp_ns in queue:
            self.dropped_duplicate[index] += 1
        queue[stamp_ns] = item
        while len(queue) > self.queue_size:
            del queue[min(queue)]
            self.dropped_overflow[index] += 1
        return True

    def _fire(self, stamps: list[int]) -> tuple[Any, ...]:
        items = tuple(q.pop(s) for q, s in zip(self.queues, stamps))
        self.fired += 1
        if self.monotonic:
            for i, (q, s) in enumerate(zip(self.queues, stamps)):
                self._last_fired[i] = s
                for old in [t for t in q if t <= s]:
                    del q[old]
                    self.dropped_stale[i] += 1
        return items


class ExactTimeSynchronizer(_Synchronizer):
    """Fires when every input holds an item with the same stamp (message_filters TimeSynchronizer)."""

    def add(self, index: int, stamp_ns: int | None, item: Any) -> list[tuple[Any, ...]]:
        """Queue ``item`` on input ``index``; return the sets that fired (stamp order)."""
        index = self._check_index(index)
        if stamp_ns is None:
            self.dropped_headerless[index] += 1
            return []
        if not self._insert(index, int(stamp_ns), item):
            return []
        common = set(self.queues[0]).intersection(*self.queues[1:])
        return [self._fire([t] * self.n_inputs) for t in sorted(common) if all(t in q for q in self.queues)]


class ApproximateTimeSynchronizer(_Synchronizer):
    """Fires the first candidate set within ``slop_s`` (message_filters ApproximateTimeSynchronizer).

    ``allow_headerless``: items with ``stamp_ns=None`` get ``clock()`` (int ns, default
    ``time.time_ns``) as stamp; otherwise they are dropped (``dropped_headerless``).
    A ``slop_s`` of 0 never fires (the set condition is ``max - min < slop``).
    """

    def __init__(
        self,
        n_inputs: int,
        queue_size: int,
        slop_s: float,
        allow_headerless: bool = False,
        *,
        monotonic: bool = False,
        clock: Callable[[], int] | None = None,
    ) -> None:
        super().__init__(n_inputs, queue_size, monotonic=monotonic)
        if not slop_s >= 0:
            msg = f'slop must be >= 0 s; got {slop_s}'
            raise SyncError(msg)
        self.slop_ns = round(float(slop_s) * 1e9)
        self.allow_headerless = bool(allow_headerless)
        self._clock = clock or time.time_ns

    def add(self, index: int, stamp_ns: int | None, item: Any) -> list[tuple[Any, ...]]:
        """Queue ``item`` on input ``index``; return the set that fired, if any (at most one)."""
        index = self._check_index(index)
        if stamp_ns is None:
            if not self.allow_headerless:
                self.dropped_headerless[index] += 1
                return []
            stamp_ns = int(self._clock())
        stamp = int(stamp_ns)
        if not self._insert(index, stamp, item):
            return []
        # Candidates on every other input: within slop of the new stamp, closest first
        # (a stable sort, so ties keep arrival order as in message_filters).
        candidates: list[list[int]] = []
        for j, queue in enumerate(self.queues):
            if j == index:
                continue
            near = sorted((s for s in queue if abs(s - stamp) <= self.slop_ns), key=lambda s: abs(s - stamp))
            if not near:
                return []
            candidates.append(near)
        for combo in itertools.product(*candidates):
            stamps = list(combo)
            stamps.insert(index, stamp)
            # The new item itself may have been evicted by the overflow above.
            if max(stamps) - min(stamps) < self.slop_ns and all(s in q for q, s in zip(self.queues, stamps)):
                return [self._fire(stamps)]
        return []
