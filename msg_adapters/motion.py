"""Rigid motions <-> geometry_msgs, nav_msgs/Odometry, PoseArray, MultiDOFJointTrajectory, markers.

Layouts (as ``drisf_ros.core.geometry``; the quaternion conversions are ``msg_adapters.rotation``):
- transform: (4, 4) homogeneous matrix, or (N, 4, 4) for a batch; the frames are the caller's
  (a Pose in frame A of a child frame B is ``T_A_B``: X_A = T · X_B);
- quaternion [qx, qy, qz, qw] (geometry_msgs order), qw >= 0 on output;
- twist (6,) [vx, vy, vz, wx, wy, wz] (m/s, rad/s); covariance (6, 6) in the ROS order
  x, y, z, rot x, rot y, rot z (the package's tangent order [tau, phi]), written row-major
  into the 36-element field. Mapping a covariance into the published frame is the caller's job.

The ``~/objects`` output (DESIGN.md): a PoseArray of object poses and a
MultiDOFJointTrajectory whose ``joint_names`` are the object ids as strings, with one point:
``transforms[i]`` = T_i^world, ``velocities[i]`` = twist of object i; index-aligned with the
PoseArray. Markers: a DELETEALL first, then per object a text marker with its id and a
velocity arrow. Inputs may be numpy arrays or CPU torch tensors.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from msg_adapters.errors import MotionError
from msg_adapters.factory import RCLPY_TYPES, MsgTypes, new, resolve
from msg_adapters.rigid import RIGID_TOL, check_covariance
from msg_adapters.rotation import matrix_to_quaternion, quaternion_to_matrix
from msg_adapters.stamps import make_duration, stamp_to_ns

__all__ = [
    'pose_msg',
    'transform_msg',
    'twist_msg',
    'pose_with_covariance_msg',
    'twist_with_covariance_msg',
    'odometry_msg',
    'pose_array_msg',
    'multi_dof_trajectory_msg',
    'marker_array_msg',
    'matrix_from_pose',
    'matrix_from_transform',
    'twist_from_msg',
    'covariance_from_msg',
    'OdometryFields',
    'read_odometry',
    'read_pose_array',
    'ObjectMotions',
    'read_multi_dof_trajectory',
]


def _np(x: Any) -> np.ndarray:
    if hasattr(x, 'detach'):  # a torch tensor, read without importing torch
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _check_transforms(transforms: Any, what: str) -> np.ndarray:
    """-> (N, 4, 4) float64 rigid transforms, validated."""
    t = _np(transforms)
    batch = t if t.ndim == 3 else t[None]
    if batch.ndim != 3 or batch.shape[1:] != (4, 4):
        msg = f'{what} must be (4, 4) or (N, 4, 4); got shape {t.shape}'
        raise MotionError(msg)
    if not np.isfinite(batch).all():
        msg = f'{what} holds NaN or inf'
        raise MotionError(msg)
    rot = batch[:, :3, :3]
    err_rot = np.abs(rot.transpose(0, 2, 1) @ rot - np.eye(3)).max(initial=0.0)
    err_row = np.abs(batch[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0)
    det_ok = (np.linalg.det(rot) > 0).all() if len(batch) else True
    if err_rot > RIGID_TOL or err_row > RIGID_TOL or not det_ok:
        msg = f'{what} is not rigid: max |R^T R - I| = {err_rot:.3g}, max |bottom row - [0 0 0 1]| = {err_row:.3g}, det(R) > 0: {det_ok}'
        raise MotionError(msg)
    return batch


def _check_twists(twists: Any, n: int | None, what: str) -> np.ndarray:
    """-> (N, 6) float64 twists, validated."""
    t = _np(twists)
    batch = t if t.ndim == 2 else t[None]
    if batch.ndim != 2 or batch.shape[1] != 6 or (n is not None and batch.shape[0] != n):
        want = f'({n}, 6)' if n is not None else '(6,) or (N, 6)'
        msg = f'{what} must be {want} [vx vy vz wx wy wz]; got shape {t.shape}'
        raise MotionError(msg)
    if not np.isfinite(batch).all():
        msg = f'{what} holds NaN or inf'
        raise MotionError(msg)
    return batch


def _check_covariance(cov: Any, what: str) -> np.ndarray:
    """(6, 6) or (36,) -> (36,) float64 row-major, symmetrised; None -> zeros (unknown)."""
    if cov is None:
        return np.zeros(36)
    return check_covariance(_np(cov), what, 'inflate it or withhold the output instead').reshape(-1)


def _pose7(transforms: np.ndarray) -> np.ndarray:
    """(N, 4, 4) -> (N, 7) [t, q] with q in [x, y, z, w]."""
    return np.concatenate([transforms[:, :3, 3], matrix_to_quaternion(transforms[:, :3, :3])], axis=-1)


def _point(types: MsgTypes, name: str, xyz: Sequence[float]) -> Any:
    return new(types, name, x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def _quaternion(types: MsgTypes, q: Sequence[float]) -> Any:
    return new(types, 'geometry_msgs/msg/Quaternion', x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _pose_from7(types: MsgTypes, p: np.ndarray) -> Any:
    return new(types, 'geometry_msgs/msg/Pose', position=_point(types, 'geometry_msgs/msg/Point', p[:3]), orientation=_quaternion(types, p[3:]))


def _twist_from6(types: MsgTypes, v: np.ndarray) -> Any:
    return new(
        types,
        'geometry_msgs/msg/Twist',
        linear=_point(types, 'geometry_msgs/msg/Vector3', v[:3]),
        angular=_point(types, 'geometry_msgs/msg/Vector3', v[3:]),
    )


# --- builders ----------------------------------------------------------------------------


def pose_msg(transform: Any, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """(4, 4) -> geometry_msgs/Pose."""
    return _pose_from7(types, _pose7(_check_transforms(transform, 'pose transform'))[0])


def transform_msg(transform: Any, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """(4, 4) -> geometry_msgs/Transform."""
    p = _pose7(_check_transforms(transform, 'transform'))[0]
    return new(
        types,
        'geometry_msgs/msg/Transform',
        translation=_point(types, 'geometry_msgs/msg/Vector3', p[:3]),
        rotation=_quaternion(types, p[3:]),
    )


def twist_msg(twist: Any, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """(6,) [vx vy vz wx wy wz] -> geometry_msgs/Twist."""
    return _twist_from6(types, _check_twists(twist, 1, 'twist')[0])


def pose_with_covariance_msg(transform: Any, covariance: Any = None, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """(4, 4) and (6, 6) covariance (None: zeros = unknown) -> geometry_msgs/PoseWithCovariance."""
    cov = _check_covariance(covariance, 'pose covariance')
    return new(types, 'geometry_msgs/msg/PoseWithCovariance', pose=pose_msg(transform, types=types), covariance=cov)


def twist_with_covariance_msg(twist: Any, covariance: Any = None, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """(6,) twist and (6, 6) covariance (None: zeros) -> geometry_msgs/TwistWithCovariance."""
    cov = _check_covariance(covariance, 'twist covariance')
    return new(types, 'geometry_msgs/msg/TwistWithCovariance', twist=twist_msg(twist, types=types), covariance=cov)


def odometry_msg(
    header: Any,
    pose: Any,
    twist: Any,
    *,
    pose_covariance: Any = None,
    twist_covariance: Any = None,
    child_frame_id: str = 'base_link',
    types: MsgTypes = RCLPY_TYPES,
) -> Any:
    """nav_msgs/Odometry: ``pose`` = T_odom_base (4, 4) in ``header.frame_id`` (e.g. 'odom'),
    ``twist`` (6,) in ``child_frame_id``; covariances (6, 6) in ROS order."""
    return new(
        types,
        'nav_msgs/msg/Odometry',
        header=header,
        child_frame_id=str(child_frame_id),
        pose=pose_with_covariance_msg(pose, pose_covariance, types=types),
        twist=twist_with_covariance_msg(twist, twist_covariance, types=types),
    )


def pose_array_msg(header: Any, transforms: Any, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """(N, 4, 4) -> geometry_msgs/PoseArray (N may be 0)."""
    t = _check_transforms(np.zeros((0, 4, 4)) if len(transforms) == 0 else transforms, 'PoseArray transforms')
    poses = [_pose_from7(types, p) for p in _pose7(t)] if len(t) else []
    return new(types, 'geometry_msgs/msg/PoseArray', header=header, poses=poses)


def _ids(ids: Sequence[int], n: int, what: str) -> list[int]:
    out = [int(i) for i in ids]
    if len(out) != n:
        msg = f'{what}: {len(out)} ids for {n} objects; expected one id per object'
        raise MotionError(msg)
    if len(set(out)) != len(out):
        msg = f'{what}: object ids must be unique; got {out}'
        raise MotionError(msg)
    return out


def multi_dof_trajectory_msg(
    header: Any,
    ids: Sequence[int],
    transforms: Any,
    twists: Any,
    *,
    time_from_start_ns: int = 0,
    types: MsgTypes = RCLPY_TYPES,
) -> Any:
    """Objects -> trajectory_msgs/MultiDOFJointTrajectory: joint_names = str(ids), one point with
    transforms = (N, 4, 4) T_i^world and velocities = (N, 6) twists."""
    n = len(ids)
    t = _check_transforms(transforms if n else np.zeros((0, 4, 4)), 'object transforms')
    if len(t) != n:
        msg = f'object transforms: {len(t)} transforms for {n} ids'
        raise MotionError(msg)
    v = _check_twists(twists if n else np.zeros((0, 6)), n, 'object twists')
    id_list = _ids(ids, n, 'MultiDOFJointTrajectory')
    tfs = [transform_msg(m, types=types) for m in t]
    vels = [_twist_from6(types, row) for row in v]
    point = new(
        types,
        'trajectory_msgs/msg/MultiDOFJointTrajectoryPoint',
        transforms=tfs,
        velocities=vels,
        accelerations=[],
        time_from_start=make_duration(time_from_start_ns, types=types),
    )
    return new(
        types, 'trajectory_msgs/msg/MultiDOFJointTrajectory', header=header, joint_names=[str(i) for i in id_list], points=[point]
    )


def marker_array_msg(
    header: Any,
    ids: Sequence[int],
    positions: Any,
    velocities: Any,
    *,
    colours: Any = None,
    ns: str = 'objects',
    arrow_seconds: float = 1.0,
    text_height: float = 0.8,
    lifetime_ns: int = 0,
    types: MsgTypes = RCLPY_TYPES,
) -> Any:
    """visualization_msgs/MarkerArray: DELETEALL, then per object a text marker (ns ``<ns>/ids``)
    and an arrow from its position (N, 3) along its velocity (N, 3) times ``arrow_seconds``
    (ns ``<ns>/velocity``); marker id = object id. ``colours``: (N, 3) RGB in [0, 1] per object
    (default white)."""
    n = len(ids)
    rgb = np.ones((n, 3)) if colours is None else _np(colours).reshape(-1, 3)
    if rgb.shape != (n, 3):
        msg = f'markers need colours of shape ({n}, 3); got {np.shape(colours)}'
        raise MotionError(msg)
    pos = _np(positions).reshape(-1, 3) if n else np.zeros((0, 3))
    vel = _np(velocities).reshape(-1, 3) if n else np.zeros((0, 3))
    if pos.shape != (n, 3) or vel.shape != (n, 3):
        msg = f'markers need positions and velocities of shape ({n}, 3); got {np.shape(positions)}, {np.shape(velocities)}'
        raise MotionError(msg)
    if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
        msg = 'marker positions or velocities hold NaN or inf'
        raise MotionError(msg)
    id_list = _ids(ids, n, 'MarkerArray')
    marker_cls = resolve(types, 'visualization_msgs/msg/Marker')  # for the enum constants
    identity = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    lifetime = make_duration(lifetime_ns, types=types)

    def marker(**fields: Any) -> Any:
        return new(types, 'visualization_msgs/msg/Marker', header=header, lifetime=lifetime, **fields)

    markers = [marker(ns='', id=0, action=int(marker_cls.DELETEALL), pose=_pose_from7(types, identity))]
    for object_id, p, v, c in zip(id_list, pos, vel, rgb):
        colour = new(types, 'std_msgs/msg/ColorRGBA', r=float(c[0]), g=float(c[1]), b=float(c[2]), a=1.0)
        # Text slightly above the centroid (optical frames: y points down).
        text_pose = identity.copy()
        text_pose[:3] = p + np.array([0.0, -text_height, 0.0])
        markers.append(
            marker(
                ns=f'{ns}/ids',
                id=object_id,
                type=int(marker_cls.TEXT_VIEW_FACING),
                action=int(marker_cls.ADD),
                pose=_pose_from7(types, text_pose),
                scale=_point(types, 'geometry_msgs/msg/Vector3', (0.0, 0.0, text_height)),
                color=colour,
                text=str(object_id),
            )
        )
        markers.append(
            marker(
                ns=f'{ns}/velocity',
                id=object_id,
                type=int(marker_cls.ARROW),
                action=int(marker_cls.ADD),
                pose=_pose_from7(types, identity),
                # With two points: shaft diameter, head diameter, head length (m).
                scale=_point(types, 'geometry_msgs/msg/Vector3', (0.1, 0.2, 0.2)),
                color=colour,
                points=[
                    _point(types, 'geometry_msgs/msg/Point', p),
                    _point(types, 'geometry_msgs/msg/Point', p + v * float(arrow_seconds)),
                ],
            )
        )
    return new(types, 'visualization_msgs/msg/MarkerArray', markers=markers)


# --- readers -----------------------------------------------------------------------------


def matrix_from_pose(pose: Any) -> np.ndarray:
    """geometry_msgs/Pose -> (4, 4) float64 (the quaternion is normalised)."""
    p, q = pose.position, pose.orientation
    return _matrix(p, q, 'Pose')


def matrix_from_transform(transform: Any) -> np.ndarray:
    """geometry_msgs/Transform -> (4, 4) float64."""
    return _matrix(transform.translation, transform.rotation, 'Transform')


def _matrix(t: Any, q: Any, what: str) -> np.ndarray:
    vec = np.array([t.x, t.y, t.z, q.x, q.y, q.z, q.w], dtype=np.float64)
    if not np.isfinite(vec).all() or np.linalg.norm(vec[3:]) < 1e-12:
        msg = f'{what} must have finite values and a non-zero quaternion; got {vec.tolist()}'
        raise MotionError(msg)
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(vec[3:])
    out[:3, 3] = vec[:3]
    return out


def twist_from_msg(twist: Any) -> np.ndarray:
    """geometry_msgs/Twist -> (6,) [vx vy vz wx wy wz]."""
    lin, ang = twist.linear, twist.angular
    return np.array([lin.x, lin.y, lin.z, ang.x, ang.y, ang.z], dtype=np.float64)


def covariance_from_msg(covariance: Any) -> np.ndarray:
    """36-element covariance field -> (6, 6) in ROS order."""
    c = np.asarray(covariance, dtype=np.float64).reshape(-1)
    if c.size != 36:
        msg = f'covariance has {c.size} values; expected 36'
        raise MotionError(msg)
    return c.reshape(6, 6).copy()


class OdometryFields(NamedTuple):
    """nav_msgs/Odometry read back."""

    frame_id: str
    child_frame_id: str
    stamp_ns: int
    pose: np.ndarray  # (4, 4) T_frame_child
    pose_covariance: np.ndarray  # (6, 6)
    twist: np.ndarray  # (6,) in child_frame_id
    twist_covariance: np.ndarray  # (6, 6)


def read_odometry(msg: Any) -> OdometryFields:
    """nav_msgs/Odometry -> :class:`OdometryFields`."""
    return OdometryFields(
        frame_id=str(msg.header.frame_id),
        child_frame_id=str(msg.child_frame_id),
        stamp_ns=stamp_to_ns(msg.header.stamp),
        pose=matrix_from_pose(msg.pose.pose),
        pose_covariance=covariance_from_msg(msg.pose.covariance),
        twist=twist_from_msg(msg.twist.twist),
        twist_covariance=covariance_from_msg(msg.twist.covariance),
    )


def read_pose_array(msg: Any) -> np.ndarray:
    """geometry_msgs/PoseArray -> (N, 4, 4)."""
    poses = [matrix_from_pose(p) for p in msg.poses]
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


class ObjectMotions(NamedTuple):
    """A MultiDOFJointTrajectory of objects read back."""

    ids: list[int]
    transforms: np.ndarray  # (N, 4, 4) T_i^world
    twists: np.ndarray  # (N, 6)


def read_multi_dof_trajectory(msg: Any) -> ObjectMotions:
    """trajectory_msgs/MultiDOFJointTrajectory (as written by :func:`multi_dof_trajectory_msg`) -> ObjectMotions."""
    try:
        ids = [int(name) for name in msg.joint_names]
    except ValueError as err:
        msg_ = f'joint_names must be integer object ids; got {list(msg.joint_names)}'
        raise MotionError(msg_) from err
    if len(msg.points) != 1:
        msg_ = f'expected exactly one trajectory point; got {len(msg.points)}'
        raise MotionError(msg_)
    point = msg.points[0]
    if len(point.transforms) != len(ids) or len(point.velocities) != len(ids):
        msg_ = f'{len(ids)} joint names but {len(point.transforms)} transforms and {len(point.velocities)} velocities'
        raise MotionError(msg_)
    transforms = np.stack([matrix_from_transform(t) for t in point.transforms]) if ids else np.zeros((0, 4, 4))
    twists = np.stack([twist_from_msg(v) for v in point.velocities]) if ids else np.zeros((0, 6))
    return ObjectMotions(ids, transforms, twists)
