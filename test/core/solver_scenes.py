"""Shared helpers for the solver tests: synthetic cues as tensors, noise, motion errors."""

from __future__ import annotations

import numpy as np
import torch

from drisf_ros.core.geometry import rotation_angle, se3_inverse, se3_log
from drisf_ros.core.solver import FrameSolution, SolverConfig, solve_frame
from drisf_ros.core.stereo_set import to_grey
from drisf_ros.synthetic import SyntheticPair


def cues_from_pair(pair: SyntheticPair, dtype=torch.float64, *, seed: int = 0, flow_sigma: float = 0.0,
                   disparity_sigma: float = 0.0, outlier_fraction: float = 0.0) -> dict:
    """Ground-truth cues of a synthetic pair, optionally with Gaussian noise and gross outliers."""
    rng = np.random.default_rng(seed)
    h, w = pair.instances.shape
    flow = np.nan_to_num(pair.flow.copy())
    flow_valid = np.isfinite(pair.flow).all(-1)
    d0 = pair.disparity0.copy()
    d1 = pair.disparity1.copy()
    flow += rng.normal(0.0, flow_sigma, flow.shape) if flow_sigma else 0.0
    d0 += rng.normal(0.0, disparity_sigma, d0.shape) if disparity_sigma else 0.0
    d1 += rng.normal(0.0, disparity_sigma, d1.shape) if disparity_sigma else 0.0
    if outlier_fraction:
        for arr, lo, hi in ((flow, -40.0, 40.0), (d0, 1.0, 60.0), (d1, 1.0, 60.0)):
            bad = rng.random((h, w)) < outlier_fraction
            arr[bad] = rng.uniform(lo, hi, arr[bad].shape)
    d0 = np.clip(d0, 0.5, None)
    d1 = np.clip(d1, 0.5, None)
    t = lambda a, dt=dtype: torch.as_tensor(np.ascontiguousarray(a), dtype=dt)  # noqa: E731
    ones = torch.ones(h, w, dtype=torch.bool)
    return dict(
        camera=pair.camera,
        instance_map=t(pair.instances, torch.long),
        disparity0=t(d0),
        valid0=ones,
        disparity1=t(d1),
        valid1=ones,
        flow=t(flow),
        flow_valid=t(flow_valid, torch.bool),
        grey0=t(to_grey(pair.frame0.left)),
        grey1=t(to_grey(pair.frame1.left)),
    )


def solve_pair(pair: SyntheticPair, config: SolverConfig, **noise) -> FrameSolution:
    return solve_frame(config=config, **cues_from_pair(pair, **noise))


def motion_errors(solution: FrameSolution, pair: SyntheticPair) -> dict[int, tuple[float, float]]:
    """instance id -> (translation error m, rotation error rad) of each solved motion vs ground truth.

    For objects the translation error is that of the object's centroid, |T_est c0 - T_gt c0|
    (the object's own displacement error); measured at the camera origin instead, a 0.1 degree
    rotation error of a car 20 m away would read as 3.5 cm of translation. For the background
    (the ego motion) it is the camera's displacement error.
    """
    out = {}
    truth = pair.instance_motions
    for inst, motion in zip(solution.instance_ids, solution.motions):
        if inst not in truth:
            continue
        gt = torch.as_tensor(truth[inst], dtype=motion.dtype)
        err = se3_inverse(gt) @ motion
        rot_err = float(rotation_angle(err))
        if inst == 0:
            out[inst] = (float(err[:3, 3].norm()), rot_err)
            continue
        centroid = torch.as_tensor(object_centroid(pair, inst), dtype=motion.dtype)
        moved = motion[:3, :3] @ centroid + motion[:3, 3]
        moved_gt = gt[:3, :3] @ centroid + gt[:3, 3]
        out[inst] = (float((moved - moved_gt).norm()), rot_err)
    return out


def object_centroid(pair: SyntheticPair, inst: int) -> np.ndarray:
    """Centroid (cam0, m) of the ground-truth 3D points of instance ``inst`` at t0."""
    cam = pair.camera
    v, u = np.nonzero(pair.instances == inst)
    z = cam.fxb / pair.disparity0[v, u]
    pts = np.stack([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z], axis=-1)
    return pts.mean(axis=0)


def pixel_counts(pair: SyntheticPair) -> dict[int, int]:
    ids, counts = np.unique(pair.instances, return_counts=True)
    return dict(zip(ids.tolist(), counts.tolist()))


__all__ = ['cues_from_pair', 'solve_pair', 'motion_errors', 'object_centroid', 'pixel_counts', 'se3_log']
