"""Rigid transforms (4 x 4) <-> geometry_msgs Transform / Pose, in numpy alone.

For the adapters that must not import torch or ``drisf_ros`` (:mod:`msg_adapters.tf`,
:mod:`msg_adapters.objects`): a caller with only numpy and rclpy (or rosbags) can use them.
Quaternions are [qx, qy, qz, qw] (geometry_msgs order), qw >= 0 on output, normalised on input.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from msg_adapters.errors import MotionError
from msg_adapters import rotation
from msg_adapters.factory import MsgTypes, new
from msg_adapters.rotation import matrix_to_quaternion

__all__ = [
    'check_rigid',
    'check_covariance',
    'matrix_to_quaternion',
    'quaternion_to_matrix',
    'transform_fields',
    'pose_fields',
    'matrix_of_transform',
    'matrix_of_pose',
    'vector3',
]

# Tolerance on |R^T R - I| and on the bottom row of an input transform (as msg_adapters.motion).
RIGID_TOL = 1e-3
# Relative asymmetry tolerated in an input covariance (it is symmetrised on output).
SYMMETRY_RTOL = 1e-6


def check_rigid(matrix: Any, what: str) -> np.ndarray:
    """-> a (4, 4) float64 rigid transform, or MotionError saying what is wrong."""
    t = np.asarray(matrix, dtype=np.float64)
    if t.shape != (4, 4):
        msg = f'{what} must be a (4, 4) transform; got shape {t.shape}'
        raise MotionError(msg)
    if not np.isfinite(t).all():
        msg = f'{what} holds NaN or inf'
        raise MotionError(msg)
    rot = t[:3, :3]
    err_rot = float(np.abs(rot.T @ rot - np.eye(3)).max())
    err_row = float(np.abs(t[3] - np.array([0.0, 0.0, 0.0, 1.0])).max())
    if err_rot > RIGID_TOL or err_row > RIGID_TOL or np.linalg.det(rot) <= 0:
        msg = f'{what} is not rigid: |R^T R - I| = {err_rot:.3g}, |bottom row - [0 0 0 1]| = {err_row:.3g}, det(R) = {np.linalg.det(rot):.3g}'
        raise MotionError(msg)
    return t


def check_covariance(cov: Any, what: str, nan_hint: str = 'pass None (no estimate) instead') -> np.ndarray:
    """(6, 6) or (36,) -> (6, 6) float64, symmetrised; MotionError unless finite, symmetric, diagonal >= 0."""
    c = np.asarray(cov, dtype=np.float64)
    if c.shape == (36,):
        c = c.reshape(6, 6)
    if c.shape != (6, 6):
        msg = f'{what} must be (6, 6) in the order x y z rotx roty rotz; got shape {c.shape}'
        raise MotionError(msg)
    if not np.isfinite(c).all():
        msg = f'{what} holds NaN or inf; {nan_hint}'
        raise MotionError(msg)
    scale = max(float(np.abs(c).max()), 1e-300)
    asym = float(np.abs(c - c.T).max())
    if asym > SYMMETRY_RTOL * scale or (np.diag(c) < 0).any():
        msg = f'{what} must be symmetric with a non-negative diagonal; got asymmetry {asym:.3g}, diagonal {np.diag(c).tolist()}'
        raise MotionError(msg)
    return (c + c.T) / 2


def quaternion_to_matrix(quaternion: Any, what: str = 'quaternion') -> np.ndarray:
    """(4,) [qx, qy, qz, qw] (normalised here) -> (3, 3) rotation; MotionError for a zero or non-finite one."""
    q = np.asarray(quaternion, dtype=np.float64)
    norm = float(np.linalg.norm(q)) if np.isfinite(q).all() else 0.0
    if q.shape != (4,) or norm < 1e-12:
        msg = f'{what} must be 4 finite values, not all zero; got {q.tolist()}'
        raise MotionError(msg)
    return rotation.quaternion_to_matrix(q)


def vector3(types: MsgTypes, name: str, xyz: Any) -> Any:
    """A Vector3 / Point message ``name`` from three numbers."""
    return new(types, name, x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def _quaternion_msg(types: MsgTypes, matrix: np.ndarray) -> Any:
    q = matrix_to_quaternion(matrix[:3, :3])
    return new(types, 'geometry_msgs/msg/Quaternion', x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def transform_fields(types: MsgTypes, matrix: Any, what: str = 'transform') -> Any:
    """(4, 4) rigid -> geometry_msgs/Transform."""
    t = check_rigid(matrix, what)
    return new(types, 'geometry_msgs/msg/Transform', translation=vector3(types, 'geometry_msgs/msg/Vector3', t[:3, 3]),
               rotation=_quaternion_msg(types, t))


def pose_fields(types: MsgTypes, matrix: Any, what: str = 'pose') -> Any:
    """(4, 4) rigid -> geometry_msgs/Pose."""
    t = check_rigid(matrix, what)
    return new(types, 'geometry_msgs/msg/Pose', position=vector3(types, 'geometry_msgs/msg/Point', t[:3, 3]),
               orientation=_quaternion_msg(types, t))


def _matrix(translation: Any, rotation: Any, what: str) -> np.ndarray:
    t = np.array([translation.x, translation.y, translation.z], dtype=np.float64)
    if not np.isfinite(t).all():
        msg = f'{what} translation holds NaN or inf: {t.tolist()}'
        raise MotionError(msg)
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix([rotation.x, rotation.y, rotation.z, rotation.w], f'{what} rotation')
    out[:3, 3] = t
    return out


def matrix_of_transform(msg: Any, what: str = 'Transform') -> np.ndarray:
    """geometry_msgs/Transform -> (4, 4) float64 (the quaternion is normalised)."""
    return _matrix(msg.translation, msg.rotation, what)


def matrix_of_pose(msg: Any, what: str = 'Pose') -> np.ndarray:
    """geometry_msgs/Pose -> (4, 4) float64 (the quaternion is normalised)."""
    return _matrix(msg.position, msg.orientation, what)
