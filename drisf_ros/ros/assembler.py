"""From single input messages to decoded stereo sets: the one input path of node and replay (no rclpy).

    assembler = InputAssembler(AssemblerConfig(sync='exact', use_instances=True))
    events = assembler.add(LEFT, left_msg, now)        # also RIGHT, LEFT_INFO, RIGHT_INFO
    events += assembler.add_instances(mask_msg, now)
    events += assembler.expire(now)                    # a timer (node) / every message (replay)
    events += assembler.flush()                        # end of input (replay)

``now`` is the caller's clock in seconds: ``time.monotonic()`` in the node, the bag's log time in
the replay, so a mask logged after its set is waited for in both the same way. Each event is an
:class:`Assembled` set (decoded :class:`~drisf_ros.core.stereo_set.StereoFrame`, ready for
:class:`~drisf_ros.ros.stream.StreamProcessor`) or a :class:`Dropped` record whose ``kind``
names why (the counter key):

- ``stamp_repeated`` / ``stamp_backwards``: a message at or before the last synchronised stamp
  of its input (and less than ``max_gap`` before it);
- ``time_jump``: a stamp more than ``max_gap`` before the last set (bag loop, simulator
  restart): the synchroniser restarts and the message is used (informational, nothing lost);
- ``input_gap``: a synchronised set more than ``max_gap`` of stamp time after the previous one
  (camera dropout, paused client): informational, the set is used.

Input segments: every synchronised set gets a ``sequence`` number (counting every set the
input delivered, used or not) and a ``segment`` number that changes at each ``input_gap``,
``time_jump`` or :meth:`restart`. A pair whose two sets lie in one segment spans no gap in the
input, however long the node took to get from one to the other (the sets it skipped in between
were received, not missing); ``sequence`` differences count the sets skipped.
- ``unmatched``: messages that never joined a complete set (``count`` of them);
- ``instances_missing``: no mask arrived within ``instances_timeout``; the set goes on without;
- ``out_of_order``: a set at or before the last assembled one; ``rate_capped``: within
  1 / ``rate_cap`` s of stamp time of the last assembled one;
- ``bad_input/<case>``: the messages do not make a usable set (an ``InputError`` case, or
  ``header`` for a message without a usable stamp).

Sets come out in stamp order; the assembler is not thread-safe (the node holds a lock).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import Any

from drisf_ros.core.stereo_set import StereoFrame
from drisf_ros.ros.config import MAX_INPUT_PIXELS
from drisf_ros.ros.errors import InputError
from drisf_ros.ros.inputs import frame_from_messages
from drisf_ros.ros.sync import ApproximateTimeSynchronizer, ExactTimeSynchronizer
from msg_adapters.errors import AdapterError
from msg_adapters.stamps import header_stamp_ns, ns_to_sec, sec_to_ns

__all__ = [
    'LEFT',
    'RIGHT',
    'LEFT_INFO',
    'RIGHT_INFO',
    'INPUT_NAMES',
    'SYNC_MODES',
    'AssemblerConfig',
    'Assembled',
    'Dropped',
    'InputAssembler',
]

# Inputs of the synchroniser, in order.
LEFT, RIGHT, LEFT_INFO, RIGHT_INFO = range(4)
INPUT_NAMES = ('left image', 'right image', 'left camera_info', 'right camera_info')
SYNC_MODES = ('exact', 'approximate')
# Masks kept while waiting for their set.
_MAX_MASKS = 16


@dataclass(frozen=True)
class AssemblerConfig:
    """How sets are formed. ``sync``: 'exact' (ExactTime) or 'approximate' (``slop`` s);
    ``queue_size``: synchroniser queue per input; ``max_gap``: a stamp more than this (s)
    before the last set is a time jump; ``use_instances``: pair each set with a mask, waiting up
    to ``instances_timeout`` s of the caller's clock; ``rate_cap``: at most this many sets per
    second of stamp time (0 = all); ``max_pixels``: largest image accepted."""

    sync: str = 'exact'
    queue_size: int = 10
    slop: float = 0.01
    max_gap: float = 1.0
    use_instances: bool = False
    instances_timeout: float = 0.2
    rate_cap: float = 0.0
    max_pixels: int = MAX_INPUT_PIXELS

    def __post_init__(self) -> None:
        if self.sync not in SYNC_MODES:
            msg = f"sync must be one of {', '.join(SYNC_MODES)}; got {self.sync!r}"
            raise ValueError(msg)
        if not (self.max_gap > 0 and self.instances_timeout >= 0 and self.rate_cap >= 0):
            msg = (f'max_gap must be > 0, instances_timeout and rate_cap >= 0; got {self.max_gap}, '
                   f'{self.instances_timeout}, {self.rate_cap}')
            raise ValueError(msg)


@dataclass(frozen=True)
class Assembled:
    """A decoded set. ``received``: caller's clock when its last message arrived; ``masked``:
    whether an instances mask came with it (None when masks are not used)."""

    frame: StereoFrame
    stamp_ns: int
    received: float
    masked: bool | None = None
    input_stamps: tuple[int, ...] = ()  # per input (LEFT..RIGHT_INFO), as synchronised
    segment: int = 0  # input segment (module docstring)
    sequence: int = 0  # synchronised sets before this one, over the assembler's life


@dataclass(frozen=True)
class Dropped:
    """Something that did not become a set (see the module docstring for the kinds)."""

    kind: str
    detail: str
    stamp_ns: int | None = None
    count: int = 1
    input_stamps: tuple[int, ...] = ()  # of a synchronised set that was dropped whole


class InputAssembler:
    """Stamp order, jump-back restart, synchronisation, mask pairing, rate cap and decoding."""

    def __init__(self, config: AssemblerConfig | None = None) -> None:
        self.config = config or AssemblerConfig()
        c = self.config
        if c.sync == 'exact':
            self.sync: Any = ExactTimeSynchronizer(4, c.queue_size, monotonic=True)
        else:
            self.sync = ApproximateTimeSynchronizer(4, c.queue_size, c.slop, monotonic=True)
        self._last_fired_ns: list[int | None] = [None] * 4
        self._last_ns: int | None = None  # the last assembled set
        self._last_synced_ns: int | None = None  # the last synchronised set, used or not
        self.segment = 0
        self.sequence = 0
        self._masks: OrderedDict[int, Any] = OrderedDict()
        # Sets waiting for a mask: stamp -> (messages, received, segment, sequence).
        self._pending: OrderedDict[int, tuple[tuple[Any, ...], float, int, int]] = OrderedDict()

    @property
    def pending(self) -> int:
        """Sets waiting for their mask."""
        return len(self._pending)

    def restart(self) -> None:
        """Forget every queued input, waiting set and the stamp history (``~/reset``, time jumps);
        later sets start a new input segment."""
        self.sync.clear()
        self._pending.clear()
        self._masks.clear()
        self._last_fired_ns = [None] * 4
        self._last_ns = None
        self._last_synced_ns = None
        self.segment += 1

    # --- inputs ----------------------------------------------------------------------------

    def add(self, index: int, msg: Any, now: float) -> list[Assembled | Dropped]:
        """One stereo input message (index LEFT..RIGHT_INFO)."""
        try:
            stamp = header_stamp_ns(msg)
        except (AdapterError, AttributeError) as err:
            return [Dropped('bad_input/header', f'dropped a {INPUT_NAMES[index]}: {err}')]
        events: list[Assembled | Dropped] = []
        last = self._last_fired_ns[index]
        if last is not None and stamp <= last:
            if last - stamp <= sec_to_ns(self.config.max_gap):
                kind = 'stamp_repeated' if stamp == last else 'stamp_backwards'
                return [Dropped(kind, f'dropped a {INPUT_NAMES[index]} stamped {ns_to_sec(stamp):.6f} s: not after '
                                      f'the last synchronised one ({ns_to_sec(last):.6f} s)', stamp)]
            events.append(Dropped('time_jump', f'{INPUT_NAMES[index]} stamp {ns_to_sec(stamp):.6f} s is '
                                               f'{ns_to_sec(last - stamp):.3f} s before the last set; time jumped back, '
                                               'restarting the synchroniser', stamp))
            events += self._without_masks(list(self._pending))
            self.restart()
        before = self.sync.dropped
        fired = self.sync.add(index, stamp, msg)
        unmatched = self.sync.dropped - before
        if unmatched:
            events.append(Dropped('unmatched', f'{unmatched} input message(s) never joined a complete set (e.g. a right '
                                               'image with no left, or a missing camera_info) and were dropped',
                                  count=unmatched))
        for msgs in fired:
            self._last_fired_ns = [header_stamp_ns(m) for m in msgs]
            events += self._on_set(msgs, now)
        return events

    def add_instances(self, msg: Any, now: float) -> list[Assembled | Dropped]:
        """One instances mask (ignored unless ``use_instances``)."""
        if not self.config.use_instances:
            return []
        try:
            stamp = header_stamp_ns(msg)
        except (AdapterError, AttributeError) as err:
            return [Dropped('bad_input/header', f'dropped an instances image: {err}')]
        if stamp not in self._pending:
            if self._last_ns is None or stamp > self._last_ns:
                self._masks[stamp] = msg
                while len(self._masks) > _MAX_MASKS:
                    self._masks.popitem(last=False)
            return self.expire(now)
        older = [s for s in self._pending if s < stamp]
        events = self._without_masks(older)
        msgs, received, segment, sequence = self._pending.pop(stamp)
        events += self._assemble(msgs, received, msg, segment, sequence)
        return events + self.expire(now)

    def expire(self, now: float) -> list[Assembled | Dropped]:
        """Sets that waited ``instances_timeout`` for their mask go on without (oldest first)."""
        timeout = self.config.instances_timeout
        due = []
        for s, (_, received, _, _) in self._pending.items():
            if now - received < timeout:
                break
            due.append(s)
        return self._without_masks(due)

    def flush(self) -> list[Assembled | Dropped]:
        """End of input: every set still waiting for a mask goes on without."""
        return self._without_masks(list(self._pending))

    # --- internals -------------------------------------------------------------------------

    def _on_set(self, msgs: tuple[Any, ...], now: float) -> list[Assembled | Dropped]:
        stamp = header_stamp_ns(msgs[LEFT])
        events: list[Assembled | Dropped] = []
        last = self._last_synced_ns
        if last is not None and stamp - last > sec_to_ns(self.config.max_gap):
            self.segment += 1
            events.append(Dropped('input_gap', f'the input paused: {ns_to_sec(stamp - last):.3f} s of stamp time between '
                                               f'two stereo sets exceeds max_gap {self.config.max_gap:.3f} s', stamp))
        self._last_synced_ns = stamp
        segment, sequence = self.segment, self.sequence
        self.sequence += 1
        if not self.config.use_instances:
            return events + self._assemble(msgs, now, None, segment, sequence)
        mask = self._masks.pop(stamp, None)
        for s in [s for s in self._masks if s < stamp]:
            del self._masks[s]
        if mask is None:
            self._pending[stamp] = (msgs, now, segment, sequence)
            return events + self.expire(now)
        # Sets go out in stamp order: older ones still waiting go first, without a mask.
        events += self._without_masks([s for s in self._pending if s < stamp])
        return events + self._assemble(msgs, now, mask, segment, sequence) + self.expire(now)

    def _without_masks(self, stamps: list[int]) -> list[Assembled | Dropped]:
        events: list[Assembled | Dropped] = []
        for s in stamps:
            msgs, received, segment, sequence = self._pending.pop(s)
            events.append(Dropped('instances_missing', 'no instances mask arrived for a stereo set in time; '
                                                       'processing it without one', s))
            events += self._assemble(msgs, received, None, segment, sequence)
        return events

    def _assemble(self, msgs: tuple[Any, ...], received: float, mask: Any, segment: int,
                  sequence: int) -> list[Assembled | Dropped]:
        stamps = tuple(header_stamp_ns(m) for m in msgs)
        stamp = stamps[LEFT]
        last, cap = self._last_ns, self.config.rate_cap
        if last is not None and stamp <= last:
            return [Dropped('out_of_order', f'a set at {ns_to_sec(stamp):.6f} s is not after the last one', stamp,
                            input_stamps=stamps)]
        if cap > 0 and last is not None and stamp - last < sec_to_ns(1.0 / cap):
            return [Dropped('rate_capped', f'the set at {ns_to_sec(stamp):.6f} s is within 1/rate_cap of the last', stamp,
                            input_stamps=stamps)]
        try:
            frame = frame_from_messages(*msgs, mask, max_pixels=self.config.max_pixels,
                                        require_equal_stamps=self.config.sync == 'exact')
        except InputError as err:
            return [Dropped(f'bad_input/{err.kind}', f'dropped a stereo set: {err}', stamp, input_stamps=stamps)]
        self._last_ns = stamp
        masked = None if not self.config.use_instances else mask is not None
        return [Assembled(replace(frame, sequence=sequence), stamp, received, masked, stamps, segment, sequence)]
