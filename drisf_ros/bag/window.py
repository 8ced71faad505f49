"""A part of an input bag for the replay (``ReplayOptions.window``): drisf-fleet's chunks.

A chunk reads the messages whose log time is in ``[read_from_ns, read_until_ns)``; its first
set (the overlap set, also the previous chunk's last) only becomes t0 and writes nothing: every
output logged before ``write_from_ns`` is dropped, and every one from ``write_until_ns`` on (the
next chunk's), so the chunks' outputs partition the output's log times. ``None`` leaves a bound
open, so the default window is the whole bag, written whole (the plain replay).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ['ReplayWindow', 'WindowedWriter']


@dataclass(frozen=True)
class ReplayWindow:
    read_from_ns: int | None = None
    read_until_ns: int | None = None
    write_from_ns: int | None = None
    write_until_ns: int | None = None  # the next chunk's write_from_ns: what it writes, this one does not

    def before(self, log_time: int) -> bool:
        """The message is before the window (skip it)."""
        return self.read_from_ns is not None and log_time < self.read_from_ns

    def after(self, log_time: int) -> bool:
        """The message is past the window (stop reading: the bag is read in log-time order)."""
        return self.read_until_ns is not None and log_time >= self.read_until_ns

    def writes(self, log_time: int) -> bool:
        return (self.write_from_ns is None or log_time >= self.write_from_ns) and \
            (self.write_until_ns is None or log_time < self.write_until_ns)


class WindowedWriter:
    """A BagWriter that drops what the window does not write (``write``); the rest passes through."""

    def __init__(self, writer: Any, window: ReplayWindow) -> None:
        self._writer = writer
        self._window = window
        self.dropped = 0

    def write(self, topic: str, msg: Any, timestamp: int, **kwargs: Any) -> int:
        if not self._window.writes(int(timestamp)):
            self.dropped += 1
            return 0
        return int(self._writer.write(topic, msg, timestamp, **kwargs))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._writer, name)
