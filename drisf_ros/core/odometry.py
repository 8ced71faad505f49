"""Ego odometry: odom -> base_link integrated from successive ego motions, with covariance.

Frames (REP-103/105): E is the pose of cam1 in cam0 (ego motion of one pair), X the pose of the
left camera optical frame in base_link. Covariances are 6x6 over a right tangent [tau, phi].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from drisf_ros.core.compose import UNKNOWN_VARIANCE, EgoMotion
from drisf_ros.core.geometry import adjoint, se3_inverse, se3_log

__all__ = ['OPTICAL_TO_BODY', 'OdometryState', 'OdometryIntegrator', 'adjoint_of', 'rotate_covariance']

# Pose of a REP-103 optical frame (x right, y down, z forward) in a REP-103 body frame
# (x forward, y left, z up): x_body = z_opt, y_body = -x_opt, z_body = -y_opt.
OPTICAL_TO_BODY = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


@dataclass
class OdometryState:
    """odom -> base_link after one update. ``pose``: (4, 4) T_odom_base; ``pose_covariance``
    (6, 6) in odom axes [x y z rx ry rz]; ``twist`` (6,) [v, w] in base_link (m/s, rad/s) and its
    covariance; ``motion``: (4, 4) base motion of this pair (pose of base1 in base0)."""

    stamp_ns: int
    pose: np.ndarray
    pose_covariance: np.ndarray
    twist: np.ndarray
    twist_covariance: np.ndarray
    motion: np.ndarray


def adjoint_of(transform: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of a (4, 4) numpy transform, tangent order [tau, phi] (core.geometry.adjoint)."""
    return adjoint(torch.from_numpy(np.asarray(transform, dtype=np.float64))).numpy()


def rotate_covariance(rot: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """A (6, 6) covariance of [translation, rotation] expressed in axes rotated by ``rot`` (symmetrised)."""
    r6 = np.zeros((6, 6))
    r6[:3, :3] = rot
    r6[3:, 3:] = rot
    out = r6 @ cov @ r6.T
    return (out + out.T) / 2


class OdometryIntegrator:
    """Pose of base_link in odom from successive ego motions (only successful ones).

    With X the pose of the camera in base_link and E the pose of cam1 in cam0, the base moves
    by M = X E X^-1 and the pose becomes P <- P M. Covariances: E's right-tangent covariance
    (cam1) maps to M's as Σ_M = Ad_X Σ_E Ad_X^T; the pose's right-tangent covariance accumulates
    as Σ <- Ad_{M^-1} Σ Ad_{M^-1}^T + Σ_M and is published rotated into odom axes. The twist
    log(M) / dt is the base's constant body velocity over the pair (base_link axes, [v, w]), its
    covariance Σ_M / dt^2.

    :meth:`mark_gap`: a stretch of motion that was never integrated (a pair that could not be
    solved, an input gap) adds UNKNOWN_VARIANCE to every axis of the pose covariance: the pose is
    held, but no longer claims to know where the car is (it never pretends the car stood still).
    """

    def __init__(self, camera_to_base: np.ndarray) -> None:
        self.x = np.asarray(camera_to_base, dtype=np.float64)
        self.x_inv = se3_inverse(torch.from_numpy(self.x)).numpy()
        self.ad_x = adjoint_of(self.x)
        self.reset()

    def reset(self) -> None:
        self.pose = np.eye(4)
        self.covariance = np.zeros((6, 6))  # right tangent, base frame
        self.updates = 0
        self.gaps = 0

    def mark_gap(self) -> None:
        """The motion since the last update is unknown: inflate the pose covariance (class docstring)."""
        self.covariance = self.covariance + UNKNOWN_VARIANCE * np.eye(6)
        self.gaps += 1

    def update(self, ego: EgoMotion, dt: float, stamp_ns: int) -> OdometryState | None:
        """Integrate one ego motion; None (nothing integrated) when ``ego.ok`` is False."""
        if not ego.ok:
            return None
        if not dt > 0:
            msg = f'odometry needs a positive time step; got {dt} s'
            raise ValueError(msg)
        e = np.asarray(ego.motion, dtype=np.float64)
        m = self.x @ e @ self.x_inv
        cov_m = self.ad_x @ np.asarray(ego.covariance, dtype=np.float64) @ self.ad_x.T
        ad_m_inv = adjoint_of(se3_inverse(torch.from_numpy(m)).numpy())
        self.covariance = ad_m_inv @ self.covariance @ ad_m_inv.T + cov_m
        self.covariance = (self.covariance + self.covariance.T) / 2
        self.pose = self.pose @ m
        # Re-orthonormalise the rotation so rounding never builds up over a long run.
        u, _, vt = np.linalg.svd(self.pose[:3, :3])
        self.pose[:3, :3] = u @ vt
        self.updates += 1
        # The constant body twist that carries base0 to base1 in dt (a turning car has no sideslip).
        twist = se3_log(torch.from_numpy(m)).numpy() / dt
        return OdometryState(
            stamp_ns=int(stamp_ns),
            pose=self.pose.copy(),
            pose_covariance=rotate_covariance(self.pose[:3, :3], self.covariance),
            twist=twist,
            twist_covariance=cov_m / dt**2,
            motion=m,
        )
