"""Per-object records <-> drisf_msgs/ObjectMotion and drisf_msgs/ObjectMotionArray.

numpy only (no torch, no ``drisf_ros``). The message definitions are in
``interfaces/drisf_msgs/msg`` (their comments are the contract); this module builds and reads
them from plain :class:`ObjectRecord` values, for rclpy (``types`` default; ``drisf_msgs`` is
built into the venv by ``make setup``) and for rosbags (a typestore after
:func:`msg_adapters.interfaces.register_drisf_types`).

Layouts: 4 x 4 rigid transforms; twist (6,) [vx vy vz wx wy wz]; covariances (6, 6) in ROS order
(x, y, z, rot x, rot y, rot z), written row-major into the 36-element fields. A covariance of
None means no estimate and is written as the ROS convention for it, -1 in the first element
(zeros elsewhere); reading gives None back for it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from msg_adapters.errors import MotionError
from msg_adapters.factory import RCLPY_TYPES, MsgTypes, new
from msg_adapters.rigid import check_covariance, check_rigid, matrix_of_pose, matrix_of_transform, pose_fields, transform_fields, vector3
from msg_adapters.stamps import stamp_to_ns

__all__ = [
    'STATUS_OK',
    'STATUS_STATIC',
    'STATUS_NOT_RIGID',
    'STATUS_TOO_FEW_POINTS',
    'STATUS_FAILED',
    'STATUS_NAMES',
    'status_for_reason',
    'ObjectRecord',
    'ObjectMotionArrayFields',
    'object_motion',
    'object_motion_array',
    'read_object_motion',
    'read_object_motion_array',
]

# The status constants of drisf_msgs/msg/ObjectMotion (a test checks they equal the message's).
STATUS_OK = 0
STATUS_STATIC = 1
STATUS_NOT_RIGID = 2
STATUS_TOO_FEW_POINTS = 3
STATUS_FAILED = 4
STATUS_NAMES = {STATUS_OK: 'ok', STATUS_STATIC: 'static', STATUS_NOT_RIGID: 'not_rigid', STATUS_TOO_FEW_POINTS: 'too_few_points',
                STATUS_FAILED: 'failed'}

# The solver's reason words (drisf_ros.core.gauss_newton / scene) -> status. Any other word is FAILED.
_STATUS_OF_REASON = {
    'ok': STATUS_OK,
    'static': STATUS_STATIC,
    'not_rigid': STATUS_NOT_RIGID,
    'too_few_points': STATUS_TOO_FEW_POINTS,
    'occluded': STATUS_TOO_FEW_POINTS,
}

_OBJECT = 'drisf_msgs/msg/ObjectMotion'
_ARRAY = 'drisf_msgs/msg/ObjectMotionArray'
_UINT32_MAX = 2**32 - 1
_INT32 = (-(2**31), 2**31 - 1)


def status_for_reason(reason: str) -> int:
    """The ObjectMotion status for a solver reason word ('ok', 'static', 'not_rigid',
    'too_few_points', 'occluded' -> too few points; 'ransac_failed', 'degenerate',
    'cholesky_failed', 'nonfinite', 'ego_inconsistent' and any other -> STATUS_FAILED)."""
    return _STATUS_OF_REASON.get(str(reason), STATUS_FAILED)


@dataclass(frozen=True)
class ObjectRecord:
    """One object, as the builders take it and the readers give it back.

    ``pose``: (4, 4) pose at t1, or a (3,) centroid (identity orientation); read back always (4, 4).
    ``world_motion``: (4, 4) with X_world(t1) = world_motion · X_world(t0).
    Covariances: (6, 6) or None (no estimate). ``score``: NaN when no detector gave one.
    """

    id: int
    status: int
    reason: str
    moving: bool
    pose: Any
    world_motion: Any = field(default_factory=lambda: np.eye(4))
    world_motion_covariance: Any = None
    twist: Any = field(default_factory=lambda: np.zeros(6))
    twist_covariance: Any = None
    points: int = 0
    class_name: str = ''
    score: float = math.nan


class ObjectMotionArrayFields(NamedTuple):
    """An ObjectMotionArray read back."""

    frame_id: str
    stamp_ns: int
    objects: list[ObjectRecord]


def _covariance_field(cov: Any, what: str) -> np.ndarray:
    if cov is None:
        out = np.zeros(36)
        out[0] = -1.0
        return out
    return check_covariance(cov, what).reshape(-1)


def _covariance_of_field(values: Any, what: str) -> np.ndarray | None:
    c = np.asarray(values, dtype=np.float64).reshape(-1)
    if c.size != 36:
        msg = f'{what} has {c.size} values; expected 36'
        raise MotionError(msg)
    return None if c[0] == -1.0 else c.reshape(6, 6).copy()


def _pose_matrix(pose: Any, what: str) -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64)
    if p.shape == (3,):
        if not np.isfinite(p).all():
            msg = f'{what} centroid holds NaN or inf: {p.tolist()}'
            raise MotionError(msg)
        out = np.eye(4)
        out[:3, 3] = p
        return out
    return check_rigid(p, what)


def _twist_fields(types: MsgTypes, twist: Any, what: str) -> Any:
    v = np.asarray(twist, dtype=np.float64)
    if v.shape != (6,) or not np.isfinite(v).all():
        msg = f'{what} must be 6 finite values [vx vy vz wx wy wz]; got {v.tolist()}'
        raise MotionError(msg)
    return new(types, 'geometry_msgs/msg/Twist', linear=vector3(types, 'geometry_msgs/msg/Vector3', v[:3]),
               angular=vector3(types, 'geometry_msgs/msg/Vector3', v[3:]))


def object_motion(record: ObjectRecord, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """:class:`ObjectRecord` -> drisf_msgs/ObjectMotion (MotionError on a bad field, naming it)."""
    what = f'object {record.id}'
    if not _INT32[0] <= int(record.id) <= _INT32[1]:
        msg = f'{what}: id must fit int32'
        raise MotionError(msg)
    if int(record.status) not in STATUS_NAMES:
        msg = f'{what}: status {record.status} is none of {STATUS_NAMES}'
        raise MotionError(msg)
    if not 0 <= int(record.points) <= _UINT32_MAX:
        msg = f'{what}: points must be a count in [0, 2^32); got {record.points}'
        raise MotionError(msg)
    return new(
        types,
        _OBJECT,
        id=int(record.id),
        status=int(record.status),
        reason=str(record.reason),
        moving=bool(record.moving),
        pose=pose_fields(types, _pose_matrix(record.pose, f'{what} pose'), f'{what} pose'),
        world_motion=transform_fields(types, record.world_motion, f'{what} world motion'),
        world_motion_covariance=_covariance_field(record.world_motion_covariance, f'{what} world motion covariance'),
        twist=_twist_fields(types, record.twist, f'{what} twist'),
        twist_covariance=_covariance_field(record.twist_covariance, f'{what} twist covariance'),
        points=int(record.points),
        class_name=str(record.class_name),
        score=float(record.score),
    )


def object_motion_array(header: Any, records: Iterable[ObjectRecord], *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """``header`` (stamp t1, the world frame) and records -> drisf_msgs/ObjectMotionArray; ids must be unique."""
    items = list(records)
    ids = [int(r.id) for r in items]
    if len(set(ids)) != len(ids):
        msg = f'ObjectMotionArray: object ids must be unique; got {ids}'
        raise MotionError(msg)
    return new(types, _ARRAY, header=header, objects=[object_motion(r, types=types) for r in items])


def read_object_motion(msg: Any) -> ObjectRecord:
    """drisf_msgs/ObjectMotion -> :class:`ObjectRecord` (pose (4, 4); covariance None where -1 marks no estimate)."""
    what = f'object {msg.id}'
    return ObjectRecord(
        id=int(msg.id),
        status=int(msg.status),
        reason=str(msg.reason),
        moving=bool(msg.moving),
        pose=matrix_of_pose(msg.pose, f'{what} pose'),
        world_motion=matrix_of_transform(msg.world_motion, f'{what} world motion'),
        world_motion_covariance=_covariance_of_field(msg.world_motion_covariance, f'{what} world motion covariance'),
        twist=np.array([msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z,
                        msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z], dtype=np.float64),
        twist_covariance=_covariance_of_field(msg.twist_covariance, f'{what} twist covariance'),
        points=int(msg.points),
        class_name=str(msg.class_name),
        score=float(msg.score),
    )


def read_object_motion_array(msg: Any) -> ObjectMotionArrayFields:
    """drisf_msgs/ObjectMotionArray -> :class:`ObjectMotionArrayFields` (frame, stamp in ns, records in order)."""
    return ObjectMotionArrayFields(str(msg.header.frame_id), stamp_to_ns(msg.header.stamp), [read_object_motion(o) for o in msg.objects])
