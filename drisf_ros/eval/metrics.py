"""KITTI Scene Flow 2015 metrics, following the official devkit (``evaluate_scene_flow.cpp``).

A pixel is an outlier when its error is > 3 px **and** > 5 % of the true value (flow: end-point
error against the length of the true flow vector).

- D1: disparity at t0 (estimate D0, GT ``disp_*_0``).
- D2: disparity at t1 of the same t0 pixel (estimate D_warp, GT ``disp_*_1``).
- Fl: optical flow t0 -> t1 (GT ``flow_*``).
- SF: outlier in any of D1, D2, Fl, over pixels valid in all three GTs.

Each is counted over the ``occ`` GT (plain keys) and the ``noc`` GT (``noc/`` prefix), for all
pixels and, when an ``obj_map`` is given for every frame, background (obj_map == 0) and
foreground (obj_map > 0). Missing estimates are filled by the devkit's background
interpolation before scoring; the ``est/`` variants count only pixels where the estimate was
valid (for SF: where D0 was valid, as the devkit does). Counts are pooled over frames and
divided once. Arithmetic is float32 like the devkit's C++.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from drisf_ros.eval.kitti import KittiFrame, Valued, decode_disparity, decode_flow, encode_disparity, encode_flow

ABS_THRESH = 3.0   # px
REL_THRESH = 0.05  # fraction of the true value
# What the devkit holds at pixels interpolation cannot reach (disparity -1, flow 0).
DISP_UNFILLED = -1.0
FLOW_UNFILLED = 0.0

METRICS = ('D1', 'D2', 'Fl', 'SF')
REGIONS = ('bg', 'fg', 'all')
GT_KINDS = ('occ', 'noc')


class MetricsError(ValueError):
    """Estimates and ground truth do not fit together."""


@dataclass
class SceneFlowEstimate:
    """One frame's estimates on the t0 left grid; any part may be None (then its metrics are skipped).

    disp0: (H, W) D0 px; disp1: (H, W) disparity at t1 of each t0 pixel px; flow: (H, W, 2) (u, v)
    px. ``*_valid``: (H, W) bool; None means "where finite".
    """

    disp0: np.ndarray | None = None
    disp1: np.ndarray | None = None
    flow: np.ndarray | None = None
    disp0_valid: np.ndarray | None = None
    disp1_valid: np.ndarray | None = None
    flow_valid: np.ndarray | None = None


def interpolate_background(
    values: np.ndarray, valid: np.ndarray, *, invalid_value: float = 0.0
) -> np.ndarray:
    """The devkit's ``interpolateBackground``: fill invalid pixels of (H, W) or (H, W, C) values.

    Per row: each run of invalid pixels with a valid pixel on both sides takes the minimum of
    those two neighbours (per channel, e.g. flow u and v separately); then the row's leading and
    trailing invalid pixels copy the nearest valid one. Per column: pixels above the first valid
    and below the last valid copy it. Pixels still unreached (rows with no valid pixel between
    valid rows, or an image with no valid pixel) get ``invalid_value``. Returns a float copy.
    """
    values = np.asarray(values)
    out = np.array(values, dtype=np.result_type(values.dtype, np.float32))
    valid = np.asarray(valid, dtype=bool)
    if out.shape[:2] != valid.shape or out.ndim not in (2, 3):
        msg = f'values {out.shape} and valid {valid.shape} must be (H, W[, C]) and (H, W)'
        raise MetricsError(msg)
    squeeze = out.ndim == 2
    if squeeze:
        out = out[..., None]
    h, w = valid.shape
    cols = np.broadcast_to(np.arange(w), (h, w))
    # Index of the nearest valid pixel at or left of / at or right of each pixel (-1 / w: none).
    prev = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(valid, cols, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    left = out[rows, np.clip(prev, 0, w - 1)]
    right = out[rows, np.clip(nxt, 0, w - 1)]
    has_prev, has_next = prev >= 0, nxt < w
    hole = ~valid
    inner = hole & has_prev & has_next
    lead = hole & ~has_prev & has_next
    trail = hole & has_prev & ~has_next
    # std::min(a, b) is (b < a) ? b : a.
    out[inner] = np.where(right < left, right, left)[inner]
    out[lead] = right[lead]
    out[trail] = left[trail]
    # After the row pass a row is either entirely filled or entirely invalid.
    row_ok = valid.any(axis=1)
    filled = np.broadcast_to(row_ok[:, None], (h, w)).copy()
    if row_ok.any():
        first = int(np.argmax(row_ok))
        last = h - 1 - int(np.argmax(row_ok[::-1]))
        out[:first] = out[first]
        out[last + 1 :] = out[last]
        filled[:first] = True
        filled[last + 1 :] = True
    out[~filled] = invalid_value
    return out[..., 0] if squeeze else out


def disparity_errors(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) filled estimate and GT -> (|error| float32, outlier bool) per pixel (GT validity not applied)."""
    gt32 = np.asarray(gt, dtype=np.float32)
    err = np.abs(gt32 - np.asarray(est, dtype=np.float32))
    with np.errstate(divide='ignore', invalid='ignore'):
        rel = (err / np.abs(gt32)).astype(np.float64)
    return err, (err > ABS_THRESH) & (rel > REL_THRESH)


def flow_errors(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 2) filled estimate and GT -> (end-point error float32, outlier bool) per pixel."""
    gt32 = np.asarray(gt, dtype=np.float32)
    d = gt32 - np.asarray(est, dtype=np.float32)
    err = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
    mag = np.sqrt(gt32[..., 0] * gt32[..., 0] + gt32[..., 1] * gt32[..., 1])
    with np.errstate(divide='ignore', invalid='ignore'):
        rel = (err / mag).astype(np.float64)
    return err, (err > ABS_THRESH) & (rel > REL_THRESH)


def _check_shape(name: str, arr: np.ndarray, shape: tuple[int, ...]) -> None:
    if arr.shape != shape:
        msg = f'{name} has shape {arr.shape}, expected {shape} (the ground truth size)'
        raise MetricsError(msg)


def _prepare_disparity(
    disp: np.ndarray, valid: np.ndarray | None, shape: tuple[int, int], name: str, quantize: bool
) -> tuple[np.ndarray, np.ndarray]:
    """-> (filled float32, originally valid bool), as the devkit sees a submitted PNG."""
    disp = np.asarray(disp)
    _check_shape(name, disp, shape)
    if valid is not None:
        _check_shape(f'{name}_valid', np.asarray(valid), shape)
    if quantize:
        values, ok = decode_disparity(encode_disparity(disp, valid))
    else:
        values = disp.astype(np.float32)
        ok = np.isfinite(values) if valid is None else (np.asarray(valid, dtype=bool) & np.isfinite(values))
    return interpolate_background(values, ok, invalid_value=DISP_UNFILLED), ok


def _prepare_flow(
    flow: np.ndarray, valid: np.ndarray | None, shape: tuple[int, int], quantize: bool
) -> tuple[np.ndarray, np.ndarray]:
    flow = np.asarray(flow)
    _check_shape('flow', flow, (*shape, 2))
    if valid is not None:
        _check_shape('flow_valid', np.asarray(valid), shape)
    if quantize:
        values, ok = decode_flow(encode_flow(flow, valid))
    else:
        values = flow.astype(np.float32)
        finite = np.isfinite(values).all(axis=-1)
        ok = finite if valid is None else (np.asarray(valid, dtype=bool) & finite)
    return interpolate_background(values, ok, invalid_value=FLOW_UNFILLED), ok


class SceneFlowScores:
    """Accumulates devkit outlier counts over frames.

    ``quantize=True`` (default) passes every estimate through the devkit PNG encodings first
    (as ``kitti.write_submission`` writes them), so the numbers are those the devkit reports on
    such a submission.
    """

    def __init__(self, *, quantize: bool = True) -> None:
        self.quantize = quantize
        self.frames = 0
        self.frames_with_obj_map = 0
        # (gt kind, metric, region) -> [errors, pixels, errors where est valid, pixels where est valid]
        self._counts: dict[tuple[str, str, str], np.ndarray] = {}
        # (gt kind, metric) -> [error sum, pixels, error sum where est valid, pixels where est valid]
        self._epe: dict[tuple[str, str], np.ndarray] = {}

    def add(self, estimate: SceneFlowEstimate, gt: Mapping[str, Valued], obj_map: np.ndarray | None = None) -> None:
        """Score one frame. ``gt``: ``KittiFrame.gt`` ({'disp_occ_0': (values, valid), ...}); ``obj_map`` (H, W) or None."""
        shapes = {v[1].shape for v in gt.values()}
        if len(shapes) != 1:
            msg = f'ground truth maps have differing or no sizes: {sorted(shapes)}'
            raise MetricsError(msg)
        shape = shapes.pop()
        fg = None
        if obj_map is not None:
            _check_shape('obj_map', np.asarray(obj_map), shape)
            fg = np.asarray(obj_map) > 0
        q = self.quantize
        d0 = None if estimate.disp0 is None else _prepare_disparity(estimate.disp0, estimate.disp0_valid, shape, 'disp0', q)
        d1 = None if estimate.disp1 is None else _prepare_disparity(estimate.disp1, estimate.disp1_valid, shape, 'disp1', q)
        fl = None if estimate.flow is None else _prepare_flow(estimate.flow, estimate.flow_valid, shape, q)

        for kind in GT_KINDS:
            parts: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # metric -> (outlier, gt valid)
            for metric, est, key in (('D1', d0, f'disp_{kind}_0'), ('D2', d1, f'disp_{kind}_1'), ('Fl', fl, f'flow_{kind}')):
                if est is None or key not in gt:
                    continue
                gt_values, gt_valid = gt[key][0], np.asarray(gt[key][1], dtype=bool)
                errors = flow_errors if metric == 'Fl' else disparity_errors
                err, outlier = errors(est[0], gt_values)
                self._accumulate(kind, metric, outlier, gt_valid, est[1], fg, err)
                parts[metric] = (outlier, gt_valid)
            if len(parts) == 3 and d0 is not None:
                outlier = parts['D1'][0] | parts['D2'][0] | parts['Fl'][0]
                valid = parts['D1'][1] & parts['D2'][1] & parts['Fl'][1]
                self._accumulate(kind, 'SF', outlier, valid, d0[1], fg)
        self.frames += 1
        self.frames_with_obj_map += obj_map is not None

    def add_frame(self, estimate: SceneFlowEstimate, frame: KittiFrame) -> None:
        """``add(estimate, frame.gt, frame.obj_map)``."""
        self.add(estimate, frame.gt, frame.obj_map)

    def _accumulate(
        self,
        kind: str,
        metric: str,
        outlier: np.ndarray,
        gt_valid: np.ndarray,
        est_valid: np.ndarray,
        fg: np.ndarray | None,
        err: np.ndarray | None = None,
    ) -> None:
        regions = {'all': gt_valid}
        if fg is not None:
            regions['bg'] = gt_valid & ~fg
            regions['fg'] = gt_valid & fg
        for region in REGIONS:
            # Touch every region so the table shows it even when a frame lacks an obj_map.
            c = self._counts.setdefault((kind, metric, region), np.zeros(4, dtype=np.int64))
            mask = regions.get(region)
            if mask is None:
                continue
            both = mask & est_valid
            c += [np.count_nonzero(outlier & mask), np.count_nonzero(mask), np.count_nonzero(outlier & both), np.count_nonzero(both)]
        if err is not None:
            e = self._epe.setdefault((kind, metric), np.zeros(4, dtype=np.float64))
            both = gt_valid & est_valid
            e += [err[gt_valid].sum(dtype=np.float64), np.count_nonzero(gt_valid), err[both].sum(dtype=np.float64), np.count_nonzero(both)]

    def counts(self) -> dict[tuple[str, str, str], tuple[int, int, int, int]]:
        """(gt kind, metric, region) -> (outliers, pixels, outliers where est valid, pixels where est valid)."""
        return {k: tuple(int(x) for x in v) for k, v in self._counts.items()}  # type: ignore[misc]

    def summary(self) -> dict[str, float]:
        """Pooled scores, in % unless noted.

        Keys, with prefix '' for occ GT and 'noc/' for noc GT, metric M in D1, D2, Fl, SF and
        region R in all (always) and bg, fg (only when every frame had an obj_map):
        ``M-R`` outliers %, ``est/M-R`` outliers % where the estimate was valid, ``density/M``
        valid estimates / valid GT %, and for D1, D2, Fl ``EPE/M`` and ``est/EPE/M`` mean
        absolute / end-point error (px). Also ``frames`` (count).
        """
        split = self.frames > 0 and self.frames_with_obj_map == self.frames
        out: dict[str, float] = {}
        for kind in GT_KINDS:
            p = '' if kind == 'occ' else f'{kind}/'
            for metric in METRICS:
                for region in REGIONS:
                    c = self._counts.get((kind, metric, region))
                    if c is None or (region != 'all' and not split):
                        continue
                    e, n, e_est, n_est = (int(x) for x in c)
                    out[f'{p}{metric}-{region}'] = 100.0 * e / max(n, 1)
                    out[f'{p}est/{metric}-{region}'] = 100.0 * e_est / max(n_est, 1)
                    if region == 'all':
                        out[f'{p}density/{metric}'] = 100.0 * n_est / max(n, 1)
            for metric in METRICS:
                epe = self._epe.get((kind, metric))
                if epe is not None:
                    s, n, s_est, n_est = epe
                    out[f'{p}EPE/{metric}'] = float(s / max(n, 1))
                    out[f'{p}est/EPE/{metric}'] = float(s_est / max(n_est, 1))
        out['frames'] = float(self.frames)
        return out


def frame_scores(
    estimate: SceneFlowEstimate, gt: Mapping[str, Valued], obj_map: np.ndarray | None = None, *, quantize: bool = True
) -> dict[str, float]:
    """The summary of a single frame (for per-frame tables)."""
    scores = SceneFlowScores(quantize=quantize)
    scores.add(estimate, gt, obj_map)
    return scores.summary()


def rotation_angle_deg(rot: np.ndarray) -> np.ndarray | float:
    """(..., 3, 3) rotation -> angle in degrees (atan2 form, accurate near 0 and pi)."""
    rot = np.asarray(rot, dtype=np.float64)
    cos = (np.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0
    axis = np.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0], rot[..., 1, 0] - rot[..., 0, 1]], -1)
    sin = np.linalg.norm(axis, axis=-1) / 2.0
    angle = np.degrees(np.arctan2(sin, cos))
    return float(angle) if np.ndim(angle) == 0 else angle


def rigid_motion_errors(t_est: np.ndarray, t_gt: np.ndarray) -> tuple[float, float] | tuple[np.ndarray, np.ndarray]:
    """Error of (..., 4, 4) rigid transforms: E = T_gt^-1 T_est -> (|t(E)| in m, angle(R(E)) in deg).

    Floats for single 4x4 inputs, arrays for batches.
    """
    t_est = np.asarray(t_est, dtype=np.float64)
    t_gt = np.asarray(t_gt, dtype=np.float64)
    if t_est.shape[-2:] != (4, 4) or t_gt.shape[-2:] != (4, 4):
        msg = f'transforms must be (..., 4, 4), got {t_est.shape} and {t_gt.shape}'
        raise MetricsError(msg)
    r_gt, p_gt = t_gt[..., :3, :3], t_gt[..., :3, 3]
    r_gt_t = np.swapaxes(r_gt, -1, -2)
    # T_gt^-1 T_est = [R_gt^T R_est, R_gt^T (t_est - t_gt)].
    rot = r_gt_t @ t_est[..., :3, :3]
    trans = (r_gt_t @ (t_est[..., :3, 3] - p_gt)[..., None])[..., 0]
    t_err = np.linalg.norm(trans, axis=-1)
    r_err = rotation_angle_deg(rot)
    if np.ndim(t_err) == 0:
        return float(t_err), float(r_err)
    return t_err, r_err  # type: ignore[return-value]


def normalised_error(t_est: np.ndarray, t_gt: np.ndarray, covariance: np.ndarray) -> tuple[float, np.ndarray]:
    """How well a (6, 6) covariance in the right tangent [translation, rotation] of ``t_est``
    describes its error: (NEES, the error squared normalised by the covariance, 6 on average
    where the covariance is right; per axis |error| / standard deviation (6,), whose median is
    0.67 where it is right). The error is log(T_gt^-1 T_est)."""
    import torch

    from drisf_ros.core.geometry import se3_log

    t_est = np.asarray(t_est, dtype=np.float64)
    t_gt = np.asarray(t_gt, dtype=np.float64)
    cov = np.asarray(covariance, dtype=np.float64)
    if t_est.shape != (4, 4) or t_gt.shape != (4, 4) or cov.shape != (6, 6):
        msg = f'need (4, 4) transforms and a (6, 6) covariance, got {t_est.shape}, {t_gt.shape}, {cov.shape}'
        raise MetricsError(msg)
    err = se3_log(torch.as_tensor(np.linalg.inv(t_gt) @ t_est)).numpy()
    return float(err @ np.linalg.solve(cov, err)), np.abs(err) / np.sqrt(np.clip(np.diag(cov), 1e-300, None))
