"""Transforms <-> geometry_msgs/TransformStamped and tf2_msgs/TFMessage (``/tf``, ``/tf_static``).

numpy only (no torch, no ``drisf_ros``). ``matrix`` is T_parent_child, tf's convention: a point in
the child frame maps into the parent frame as X_parent = T · X_child (so ``odom -> base_link`` is
the vehicle's pose in odom). Frames must be non-empty and differ, as tf2 rejects others. Stamps
are int nanoseconds. Every builder takes ``types`` (:mod:`msg_adapters.factory`): rclpy's
classes by default (``tf2_msgs`` is built into the venv by ``make setup``), or a rosbags Jazzy
typestore's ``types``, which has TFMessage already.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, NamedTuple

import numpy as np

from msg_adapters.errors import MotionError
from msg_adapters.factory import RCLPY_TYPES, MsgTypes, new
from msg_adapters.rigid import matrix_of_transform, transform_fields
from msg_adapters.stamps import make_header, stamp_to_ns

__all__ = ['StampedTransform', 'transform_stamped', 'tf_message', 'read_transform_stamped', 'read_tf_message']


class StampedTransform(NamedTuple):
    """One geometry_msgs/TransformStamped read back."""

    parent: str  # header.frame_id
    child: str  # child_frame_id
    stamp_ns: int
    matrix: np.ndarray  # (4, 4) T_parent_child


def _frames(parent: str, child: str) -> tuple[str, str]:
    parent, child = str(parent), str(child)
    if not parent or not child or parent == child:
        msg = f'a transform needs two different, non-empty frames; got parent {parent!r}, child {child!r}'
        raise MotionError(msg)
    return parent, child


def transform_stamped(matrix: Any, parent: str, child: str, stamp_ns: int, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """(4, 4) T_parent_child -> geometry_msgs/TransformStamped (header.frame_id = parent)."""
    parent, child = _frames(parent, child)
    return new(
        types,
        'geometry_msgs/msg/TransformStamped',
        header=make_header(int(stamp_ns), parent, types=types),
        child_frame_id=child,
        transform=transform_fields(types, matrix, f'transform {parent} -> {child}'),
    )


def tf_message(transforms: Iterable[Any], *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """TransformStamped messages -> tf2_msgs/TFMessage (a child frame may appear once only)."""
    items = list(transforms)
    children = [str(t.child_frame_id) for t in items]
    if len(set(children)) != len(children):
        msg = f'a TFMessage gives each child frame one parent; got child frames {children}'
        raise MotionError(msg)
    return new(types, 'tf2_msgs/msg/TFMessage', transforms=items)


def read_transform_stamped(msg: Any) -> StampedTransform:
    """geometry_msgs/TransformStamped -> :class:`StampedTransform`."""
    parent, child = str(msg.header.frame_id), str(msg.child_frame_id)
    return StampedTransform(parent, child, stamp_to_ns(msg.header.stamp), matrix_of_transform(msg.transform, f'transform {parent} -> {child}'))


def read_tf_message(msg: Any) -> list[StampedTransform]:
    """tf2_msgs/TFMessage -> one :class:`StampedTransform` per transform, in order."""
    return [read_transform_stamped(t) for t in msg.transforms]
