"""Unit quaternion [qx, qy, qz, qw] (geometry_msgs order) <-> rotation matrix, numpy only.

The one quaternion -> matrix conversion in the repository, and the matrix -> quaternion of
every message and parameter (the motion adapter; the node's ``extrinsic.rotation``). It lives
here, not in ``drisf_ros.core``, because this package imports nothing from ``drisf_ros`` and
the core imports nothing from it. The core keeps one torch matrix -> quaternion, as the first
step of its batched, differentiable log map (``drisf_ros.core.geometry.so3_log``), and no
quaternion -> matrix: nothing in the algorithm reads a quaternion.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ['matrix_to_quaternion', 'quaternion_to_matrix']


def matrix_to_quaternion(rot: Any) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 4) unit quaternion [qx, qy, qz, qw] with qw >= 0 (Shepperd's method)."""
    m = np.asarray(rot, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate formulas; each is well conditioned where its denominator is the largest.
    cands = np.stack(
        [
            np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace], -1),
            np.stack([1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1),
            np.stack([m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], -1),
            np.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22, m[..., 1, 0] - m[..., 0, 1]], -1),
        ],
        axis=-2,
    )
    best = np.stack([trace, m00, m11, m22], -1).argmax(-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-300)
    return np.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_matrix(q: Any) -> np.ndarray:
    """(..., 4) quaternion [qx, qy, qz, qw] (normalised here; must be non-zero) -> (..., 3, 3) rotation."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    ).reshape(*q.shape[:-1], 3, 3)
