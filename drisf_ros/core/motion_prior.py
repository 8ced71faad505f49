"""A predicted ego motion for a pair that spans skipped sets, and the flow it predicts.

When the node is slower than its input, t0 -> t1 spans several camera frames and the flow
search (DIS starts from zero at its coarsest scale) misses the large displacements: on the
shared odometry sequence, pairs five frames apart solved with a 0.2-0.9 m error of their 6 m
and ten apart often not at all. A constant-velocity prediction from an earlier pair's ego
motion, turned into the static world's flow through the t0 (and t1) disparities, gives the
search a start near the answer; the solve itself is unchanged (the flow it gets is still
measured). numpy + torch, no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from drisf_ros.core import fused
from drisf_ros.core.assign import fill_from
from drisf_ros.core.geometry import MAX_DEPTH, StereoCamera, se3_exp, se3_log

# Normalised box averages of these sizes fill the disparity holes (assign.fill_from; the
# prediction needs a depth at every pixel, and a hole's neighbours are the best guess there is,
# however coarse).
_FILL_SIZES = (15, 61, 241)


@dataclass(frozen=True)
class SolvedEgo:
    """One solved pair's ego motion E (pose of cam1 in cam0, (4, 4)) between two stamps (s)."""

    stamp0: float
    stamp1: float
    motion: np.ndarray | None  # None: the pair's ego solve failed


def extrapolate(ego: SolvedEgo, dt: float) -> np.ndarray:
    """E over ``dt`` seconds at the constant twist of ``ego`` (exp(dt / dt_ego * log E))."""
    if ego.motion is None:
        msg = 'cannot extrapolate a failed ego solve'
        raise ValueError(msg)
    span = ego.stamp1 - ego.stamp0
    if not span > 0 or not dt > 0:
        msg = f'need positive durations, got {span} s and {dt} s'
        raise ValueError(msg)
    xi = se3_log(torch.as_tensor(ego.motion, dtype=torch.float64))
    return se3_exp(xi * (dt / span)).numpy()


def _filled(disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``disparity`` with its holes (and values <= 0) filled from the valid pixels nearby:
    float32 (fill_from's values; the median below is one too), or the float64 input itself
    where it has no hole."""
    good = valid & np.isfinite(disparity) & (disparity > 0)
    if good.all():
        return disparity.astype(np.float32 if disparity.dtype == np.float32 else np.float64)
    whole = (slice(None), slice(None))
    out, filled = fill_from(disparity, good, ~good, whole, _FILL_SIZES)
    # No valid pixel anywhere near: far away (a small disparity moves least with the camera).
    # (The median of ~400 000 disparities is ~9 ms: only where such pixels exist.)
    left = ~good & ~filled
    if left.any():
        out[left] = float(np.median(disparity[good])) if good.any() else 1.0
    return out


def static_flow(camera: StereoCamera, disparity: np.ndarray, valid: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """(H, W, 2) float32 flow of the static world on ``disparity``'s grid under the point motion
    ``motion`` (X' = T X, (4, 4)); depth holes take their neighbours' depth."""
    h, w = disparity.shape
    # max(d, fxb / MAX_DEPTH) taken in float64 and rounded to float32, as it always was: the
    # comparison with a float64 scalar is float64's, and only the floor itself is rounded.
    floor = camera.fxb / MAX_DEPTH
    filled = _filled(disparity, valid)
    d = np.where(filled > np.float64(floor), filled, np.float32(floor)).astype(np.float32, copy=False)
    # X = z * ray with ray = ((u - cx) / fx, (v - cy) / fy, 1): each moved coordinate is
    # z * (R ray)_i + t_i, and R ray is a row term plus a column term plus a constant (float32:
    # the prediction only starts a search, 1e-4 px does not matter; ~4x faster than (H, W, 3) float64).
    ray_u = ((np.arange(w, dtype=np.float32) - camera.cx) / camera.fx)[None, :]
    ray_v = ((np.arange(h, dtype=np.float32) - camera.cy) / camera.fy)[:, None]
    compiled = fused.static_flow(camera, d, ray_u, ray_v, motion)  # the same flow, in one pass
    if compiled is not None:
        return compiled
    z = np.float32(camera.fxb) / d
    rot, t = motion[:3, :3].astype(np.float32), motion[:3, 3].astype(np.float32)
    mx, my, mz = (z * (rot[i, 0] * ray_u + rot[i, 1] * ray_v + rot[i, 2]) + t[i] for i in range(3))
    # A point the motion takes behind the camera: no prediction there (zero start, as without one).
    front = mz > 0.1
    inv_z = np.where(front, 1.0 / np.where(front, mz, 1.0), 0.0).astype(np.float32)
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    flow = np.empty((h, w, 2), np.float32)
    flow[..., 0] = np.where(front, camera.fx * mx * inv_z + (camera.cx - u), 0.0)
    flow[..., 1] = np.where(front, camera.fy * my * inv_z + (camera.cy - v), 0.0)
    return flow


def predicted_flows(camera: StereoCamera, ego: np.ndarray, disparity0: np.ndarray, valid0: np.ndarray,
                    disparity1: np.ndarray, valid1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The static world's forward (t0 -> t1, on D0) and backward (t1 -> t0, on D1) flows for the
    ego motion ``ego`` (E: pose of cam1 in cam0; points move by E^-1)."""
    forward = static_flow(camera, disparity0, valid0, np.linalg.inv(ego))
    backward = static_flow(camera, disparity1, valid1, ego)
    return forward, backward
