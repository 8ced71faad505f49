"""Time stamps: ``builtin_interfaces/Time`` (sec, nanosec) <-> int nanoseconds <-> float seconds.

Integer nanoseconds are the exact representation (sync keys, Δt); float seconds lose
sub-microsecond precision for epoch times and are for display and the ``StereoFrame.stamp``
field only. ``nanosec`` is always in [0, 1e9), also for negative times (floor division).
"""

from __future__ import annotations

import math
from typing import Any

from msg_adapters.errors import StampError
from msg_adapters.factory import RCLPY_TYPES, MsgTypes, new

__all__ = [
    'NS_PER_S',
    'stamp_to_ns',
    'stamp_to_sec',
    'ns_to_sec',
    'sec_to_ns',
    'ns_to_stamp_fields',
    'header_stamp_ns',
    'make_stamp',
    'make_duration',
    'make_header',
]

NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: Any) -> int:
    """(sec, nanosec) of a Time or Duration message -> int nanoseconds, exact."""
    try:
        sec, nanosec = int(stamp.sec), int(stamp.nanosec)
    except (AttributeError, TypeError, ValueError) as err:
        msg = f'a stamp needs integer fields sec and nanosec; got {stamp!r}'
        raise StampError(msg) from err
    if not 0 <= nanosec < NS_PER_S:
        msg = f'stamp nanosec must be in [0, 1e9); got sec={sec}, nanosec={nanosec}'
        raise StampError(msg)
    return sec * NS_PER_S + nanosec


def stamp_to_sec(stamp: Any) -> float:
    """Time or Duration message -> float seconds."""
    return ns_to_sec(stamp_to_ns(stamp))


def header_stamp_ns(msg: Any) -> int:
    """``msg.header.stamp`` in int nanoseconds."""
    return stamp_to_ns(msg.header.stamp)


def ns_to_sec(ns: int) -> float:
    """int nanoseconds -> float seconds (split so the fraction keeps full precision)."""
    sec, rem = divmod(int(ns), NS_PER_S)
    return sec + rem / NS_PER_S


def sec_to_ns(seconds: float) -> int:
    """float seconds -> int nanoseconds, rounded to the nearest nanosecond."""
    if not math.isfinite(seconds):
        msg = f'time in seconds must be finite; got {seconds}'
        raise StampError(msg)
    sec = math.floor(seconds)
    return int(sec) * NS_PER_S + round((seconds - sec) * NS_PER_S)


def ns_to_stamp_fields(ns: int) -> tuple[int, int]:
    """int nanoseconds -> (sec, nanosec) with nanosec in [0, 1e9)."""
    sec, nanosec = divmod(int(ns), NS_PER_S)
    if not -(2**31) <= sec < 2**31:
        msg = f'time {ns} ns does not fit the int32 sec field of builtin_interfaces/Time'
        raise StampError(msg)
    return sec, nanosec


def make_stamp(ns: int, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """int nanoseconds -> builtin_interfaces/Time of the given type source."""
    sec, nanosec = ns_to_stamp_fields(ns)
    return new(types, 'builtin_interfaces/msg/Time', sec=sec, nanosec=nanosec)


def make_duration(ns: int, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """int nanoseconds -> builtin_interfaces/Duration."""
    sec, nanosec = ns_to_stamp_fields(ns)
    return new(types, 'builtin_interfaces/msg/Duration', sec=sec, nanosec=nanosec)


def make_header(stamp_ns: int, frame_id: str, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """std_msgs/Header with the given stamp (int ns) and frame."""
    return new(types, 'std_msgs/msg/Header', stamp=make_stamp(stamp_ns, types=types), frame_id=str(frame_id))
