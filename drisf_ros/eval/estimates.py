"""The scored estimates of one frame: ``raw`` (the cues alone) and ``drisf`` (the pipeline's rigid
outputs), as ``SceneFlowEstimate``; ``warp_disparity`` (the raw D2); resampling to the GT grid."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch

from drisf_ros.core import compose
from drisf_ros.core.stereo_set import Cues
from drisf_ros.eval.metrics import SceneFlowEstimate
from drisf_ros.eval.errors import EvalError

# raw: the cues alone (dense flow); raw_masked: the same with the flow's validity mask applied.
METHODS = ('raw', 'raw_masked', 'drisf')
METHOD_LABELS = {'raw': 'raw cues', 'raw_masked': 'raw cues, flow mask applied', 'drisf': 'DRISF'}
PICTURE_METHODS = ('raw', 'drisf')


def warp_disparity(
    disp1: np.ndarray, valid1: np.ndarray, flow: np.ndarray, flow_valid: np.ndarray, *, mode: str = 'bilinear'
) -> tuple[np.ndarray, np.ndarray]:
    """D2 of the raw cues: the t1 disparity (t1 grid) read at p + F(p) for every t0 pixel p.

    disp1 (H, W) px on the t1 left grid, flow (H, W, 2) (du, dv) px t0 -> t1. ``mode``
    'bilinear' (all four neighbours must be valid) or 'nearest'. Returns (D2 (H, W) float32 on
    the t0 grid, NaN where invalid; valid (H, W) bool): invalid where the flow is invalid, the
    target leaves the image, or the t1 disparity there is invalid. No occlusion handling (the
    paper's Table 2 baseline).
    """
    disp1 = np.asarray(disp1, dtype=np.float64)
    h, w = disp1.shape
    ok1 = np.asarray(valid1, dtype=bool) & np.isfinite(disp1)
    flow = np.asarray(flow, dtype=np.float64)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    x = uu + flow[..., 0]
    y = vv + flow[..., 1]
    ok = np.asarray(flow_valid, dtype=bool) & np.isfinite(x) & np.isfinite(y)
    ok &= (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    xs = np.where(ok, x, 0.0)
    ys = np.where(ok, y, 0.0)
    d1 = np.where(ok1, disp1, 0.0)
    if mode == 'nearest':
        xi = np.clip(np.rint(xs).astype(np.int64), 0, w - 1)
        yi = np.clip(np.rint(ys).astype(np.int64), 0, h - 1)
        ok &= ok1[yi, xi]
        out = d1[yi, xi]
    elif mode == 'bilinear':
        # The read the pipeline's raw-cue outputs use (all four t1 neighbours must be valid).
        target = torch.as_tensor(np.where(ok[..., None], flow, np.nan))
        out = compose.warp_disparity(torch.as_tensor(disp1), torch.as_tensor(ok1), target).numpy()
        ok = np.isfinite(out)
    else:
        msg = f"warp mode must be 'bilinear' or 'nearest', got {mode!r}"
        raise EvalError(msg)
    return np.where(ok, out, np.nan).astype(np.float32), ok


def raw_estimate(cues: Cues, *, mode: str = 'bilinear', flow_mask: bool = False) -> SceneFlowEstimate:
    """The cues alone as a scene-flow estimate: D0 (its valid mask applied), the flow, and D2 = the
    t1 disparity warped by that flow.

    ``flow_mask`` False: the flow provider's dense output wherever finite, as a dense flow network's
    output is scored (DIS's forward-backward mask is a confidence, not missing data). True: the
    mask is applied, and the devkit's background interpolation fills the holes.
    """
    flow_ok = np.isfinite(cues.flow).all(-1)
    if flow_mask:
        flow_ok &= np.asarray(cues.flow_valid, bool)
    d2, v2 = warp_disparity(cues.disparity1, cues.valid1, cues.flow, flow_ok, mode=mode)
    v0 = np.asarray(cues.valid0, bool) & np.isfinite(cues.disparity0)
    d0 = np.where(v0, cues.disparity0, np.nan).astype(np.float32)
    fl = np.where(flow_ok[..., None], cues.flow, np.nan).astype(np.float32)
    return SceneFlowEstimate(d0, d2, fl, v0, v2, flow_ok)


def drisf_estimate(result: Any) -> SceneFlowEstimate:
    """A ``SceneFlowResult``'s rigid outputs (D0, D_warp, F_rigid); valid where finite."""
    d0 = np.asarray(result.disparity0, np.float32)
    d1 = np.asarray(result.disparity_warp, np.float32)
    fl = np.asarray(result.flow_rigid, np.float32)
    return SceneFlowEstimate(d0, d1, fl, np.isfinite(d0), np.isfinite(d1), np.isfinite(fl).all(-1))


def _resize_values(values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    # Bilinear on NaN-marked values: a NaN neighbour makes the output NaN (invalid), as wanted.
    return cv2.resize(np.ascontiguousarray(values, dtype=np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def resample_estimate(est: SceneFlowEstimate, shape: tuple[int, int]) -> SceneFlowEstimate:
    """An estimate on a (processed) grid -> the (H, W) ``shape`` grid, disparities and flow rescaled."""
    if est.disp0 is None or est.disp0.shape == tuple(shape):
        return est
    h0, w0 = est.disp0.shape
    sx, sy = shape[1] / w0, shape[0] / h0

    def disp(d: np.ndarray | None, v: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray | None]:
        if d is None:
            return None, None
        d = np.where(v if v is not None else np.isfinite(d), d, np.nan)
        out = _resize_values(d, shape) * np.float32(sx)
        return out, np.isfinite(out)

    d0, v0 = disp(est.disp0, est.disp0_valid)
    d1, v1 = disp(est.disp1, est.disp1_valid)
    fl = fv = None
    if est.flow is not None:
        f = np.where((est.flow_valid if est.flow_valid is not None else np.isfinite(est.flow).all(-1))[..., None], est.flow, np.nan)
        fl = _resize_values(f, shape) * np.array([sx, sy], np.float32)
        fv = np.isfinite(fl).all(-1)
    return SceneFlowEstimate(d0, d1, fl, v0, v1, fv)


def resample_labels(labels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(h, w) integer map -> (H, W) ``shape`` by nearest neighbour."""
    labels = np.asarray(labels)
    if labels.shape == tuple(shape):
        return labels
    return cv2.resize(labels.astype(np.int32), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
