"""The evaluation runners behind ``drisf-eval``: pipeline over frames -> metrics, PNGs, pictures, report.

Four datasets share one loop (``evaluate``):

- KITTI Scene Flow 2015 frames (``run_kitti``), scored with the devkit rules of
  ``drisf_ros.eval.metrics`` against whatever ground truth the folder holds; with an obj_map,
  also how well the predicted instances cover its vehicles (``instance_quality``);
- KITTI Stereo/Flow 2012 frames (``run_kitti2012``): static scenes, grey images, D1 and Fl only;
- synthetic sequences (``run_synthetic``) with exact ground truth, which also have exact instance
  maps and motions, so instance-level figures (proposal recall / IoU, per-object rigid-motion
  error) are measured there;
- KITTI odometry sequences (``run_odometry``): the ego motion integrated into a trajectory and
  its drift over 10 m sub-trajectories.

Two methods are scored on every frame: ``drisf`` (the pipeline's rigid outputs D0, D_warp,
F_rigid) and ``raw`` (the cues alone: D1-metric from the stereo D0, flow from the flow provider,
D2-metric by warping the t1 disparity with the flow, ``warp_disparity``). Outputs of a
``processing_scale`` run are resampled to the ground-truth grid before scoring.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from drisf_ros.eval import colour, kitti, odometry
from drisf_ros.progress import progress_bar
from drisf_ros.viz.colour import disparity_to_colour, flow_to_colour, instance_colours, write_png
from drisf_ros.eval.kitti import Valued
from drisf_ros.eval.instances import instance_ious, match_instances
from drisf_ros.eval.metrics import SceneFlowEstimate, SceneFlowScores, frame_scores, rigid_motion_errors
from drisf_ros.core import compose
from drisf_ros.core.stereo_set import Cues, StereoFrame


# raw: the cues alone (dense flow); raw_masked: the same with the flow's validity mask applied.
METHODS = ('raw', 'raw_masked', 'drisf')
METHOD_LABELS = {'raw': 'raw cues', 'raw_masked': 'raw cues, flow mask applied', 'drisf': 'DRISF'}
PICTURE_METHODS = ('raw', 'drisf')
# Minimum IoU for a predicted instance to count as finding a ground-truth car.
MATCH_IOU = 0.5
# Ground-truth cars smaller than this fraction of the image are not counted in the recall
# (a sliver at the border or behind another car); the same order as the proposals' minimum area.
MIN_GT_AREA_FRACTION = 0.002


class EvalError(Exception):
    """An evaluation input is missing or inconsistent."""


# ---------------------------------------------------------------- estimates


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


# ---------------------------------------------------------------- inputs


@dataclass
class EvalItem:
    """One pair to evaluate: inputs, ground truth on the input grid (``KittiFrame.gt`` layout), and
    for synthetic data the exact ``SyntheticPair`` (instances and motions)."""

    frame_id: str
    frame0: StereoFrame
    frame1: StereoFrame
    gt: dict[str, Valued] = field(default_factory=dict)
    obj_map: np.ndarray | None = None
    missing: list[str] = field(default_factory=list)
    pair: Any = None
    # Per-object GT ids for ``instance_quality`` (0 = background); None: ``obj_map``.
    instance_map: np.ndarray | None = None

    @property
    def objects_gt(self) -> np.ndarray | None:
        return self.instance_map if self.instance_map is not None else self.obj_map


def _frame_items(frames: Iterable[kitti.KittiFrame]) -> Iterator[EvalItem]:
    for frame in frames:
        f0, f1 = frame.stereo_frames()
        yield EvalItem(frame.frame_id, f0, f1, dict(frame.gt), frame.obj_map, list(frame.missing))


def kitti_items(root: str | Path, frame_ids: Sequence[str] | None = None) -> Iterator[EvalItem]:
    """KITTI Scene Flow frames of ``root`` (all, or ``frame_ids``) as EvalItems, loaded lazily."""
    ids = list(frame_ids) if frame_ids else kitti.list_frames(root)
    return _frame_items(kitti.load_frame(root, fid) for fid in ids)


def kitti2012_items(root: str | Path, frame_ids: Sequence[str] | None = None) -> Iterator[EvalItem]:
    """KITTI Stereo/Flow 2012 frames of ``root`` (grey images; D1 / Fl GT only) as EvalItems, loaded lazily."""
    ids = list(frame_ids) if frame_ids else kitti.list_frames_2012(root)
    return _frame_items(kitti.load_frame_2012(root, fid) for fid in ids)


def synthetic_ground_truth(pair: Any) -> tuple[dict[str, Valued], np.ndarray]:
    """A ``SyntheticPair`` in the KITTI GT layout: (gt dict, obj_map).

    disp_occ_0 = disparity0, disp_occ_1 = disparity_warp, flow_occ = flow, valid where finite
    (and positive for disparities); the noc twins drop the pixels not visible in left t1
    (``pair.occluded``; the synthetic GT has no right-view occlusion mask, so disp_noc_0 uses the
    same t1 mask). obj_map = instances > 0 (every car, parked or moving, as KITTI's obj_map).
    """
    vis = ~np.asarray(pair.occluded, bool)
    d0 = np.asarray(pair.disparity0, np.float64)
    d1 = np.asarray(pair.disparity_warp, np.float64)
    fl = np.asarray(pair.flow, np.float64)
    v0 = np.isfinite(d0) & (d0 > 0)
    v1 = np.isfinite(d1) & (d1 > 0)
    vf = np.isfinite(fl).all(-1)

    def clean(a: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.where(v[..., None] if a.ndim == 3 else v, a, 0.0).astype(np.float32)

    gt = {
        'disp_occ_0': (clean(d0, v0), v0), 'disp_noc_0': (clean(d0, v0), v0 & vis),
        'disp_occ_1': (clean(d1, v1), v1), 'disp_noc_1': (clean(d1, v1), v1 & vis),
        'flow_occ': (clean(fl, vf), vf), 'flow_noc': (clean(fl, vf), vf & vis),
    }
    return gt, (np.asarray(pair.instances) > 0).astype(np.int32)


def synthetic_items(n_frames: int, *, width: int = 320, height: int = 96, seed: int = 0, **options: Any) -> Iterator[EvalItem]:
    """``n_frames`` consecutive pairs of one synthetic sequence (``make_sequence(n_frames + 1)``)."""
    from drisf_ros import synthetic

    if n_frames < 1:
        msg = f'need at least one synthetic pair, got {n_frames}'
        raise EvalError(msg)
    seq = synthetic.make_sequence(n_frames + 1, width=width, height=height, seed=seed, **options)
    for k in range(n_frames):
        pair = seq.pair(k)
        gt, obj = synthetic_ground_truth(pair)
        yield EvalItem(f'{k:06d}', pair.frame0, pair.frame1, gt, obj, [], pair, np.asarray(pair.instances))


# ---------------------------------------------------------------- instance-level figures


def _centroid_t0(pair: Any, mask: np.ndarray) -> np.ndarray:
    """Mean 3D point (cam0) of the ground-truth disparities under ``mask``."""
    cam = pair.camera
    d = np.asarray(pair.disparity0, np.float64)
    ok = mask & np.isfinite(d) & (d > 0)
    v, u = np.nonzero(ok)
    z = cam.fxb / d[ok]
    pts = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], axis=1)
    return pts.mean(axis=0)


def instance_errors(result: Any, pair: Any, *, min_iou: float = MATCH_IOU) -> dict[str, Any]:
    """Instance-level figures of one synthetic pair.

    Predicted instances (``result.instances``, resampled to the GT grid) are matched to GT cars by
    IoU. Per GT car (area >= MIN_GT_AREA_FRACTION of the image): ``moving`` (not parked), best
    ``iou`` of any proposal, ``matched`` id, and the error of the motion its pixels received —
    the matched object's own motion when it was solved, else the background motion E^-1 (what
    a missed car gets): translation error at the GT centroid c0 (cam0), |T_est c0 - T_gt c0| (m),
    and the rotation angle of T_gt^-1 T_est (deg). Also the ego-motion error and false proposals
    (predicted instances matching no GT car).
    """
    gt_ids = np.asarray(pair.instances)
    shape = gt_ids.shape
    pred = resample_labels(result.instances, shape)
    min_area = MIN_GT_AREA_FRACTION * shape[0] * shape[1]
    ious = instance_ious(pred, gt_ids)
    matches = {g: (p, iou) for p, g, iou in match_instances(pred, gt_ids, min_iou=min_iou)}
    motions = {int(o.instance_id): np.asarray(o.motion, np.float64) for o in result.objects if o.ok}
    ego_ok = bool(result.ego.ok)
    background = np.linalg.inv(np.asarray(result.ego.motion, np.float64))
    cars = []
    for gid, t_gt in sorted(pair.object_motions.items()):
        mask = gt_ids == gid
        area = int(mask.sum())
        if area < min_area:
            continue
        best = max((iou for (p, g), iou in ious.items() if g == gid), default=0.0)
        matched, match_iou = matches.get(gid, (None, 0.0))
        if matched is not None and matched in motions:
            t_est, source = motions[matched], 'object'
        else:
            t_est, source = background, 'background'
        c0 = _centroid_t0(pair, mask)
        t_gt = np.asarray(t_gt, np.float64)
        w = np.asarray(pair.object_world_motions[gid], np.float64)  # the car's own motion, ego removed
        t_err = float(np.linalg.norm((t_est[:3, :3] @ c0 + t_est[:3, 3]) - (t_gt[:3, :3] @ c0 + t_gt[:3, 3])))
        _, r_err = rigid_motion_errors(t_est, t_gt)
        cars.append({
            'gt_id': int(gid), 'moving': gid not in pair.parked_ids, 'pixels': area, 'best_iou': float(best),
            'matched_id': None if matched is None else int(matched), 'match_iou': float(match_iou),
            'motion_source': source, 't_err_m': t_err, 'r_err_deg': float(r_err),
            'gt_displacement_m': float(np.linalg.norm(w[:3, :3] @ c0 + w[:3, 3] - c0)),
        })
    ego_t, ego_r = rigid_motion_errors(np.asarray(result.ego.motion, np.float64), np.asarray(pair.ego_motion, np.float64))
    matched_pred = {m[0] for m in matches.values()}
    pred_ids = [int(i) for i in np.unique(pred) if i > 0]
    return {
        'cars': cars,
        'predicted': len(pred_ids),
        'false_proposals': len([i for i in pred_ids if i not in matched_pred]),
        'ego_ok': ego_ok,
        'ego_t_err_m': float(ego_t),
        'ego_r_err_deg': float(ego_r),
    }


def summarise_instances(per_frame: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Pool ``instance_errors`` over frames: recall / IoU of moving cars, motion errors, ego errors."""
    cars = [c for f in per_frame for c in f['cars']]
    moving = [c for c in cars if c['moving']]
    parked = [c for c in cars if not c['moving']]
    found = [c for c in moving if c['matched_id'] is not None]
    solved = [c for c in cars if c['motion_source'] == 'object']

    def mean(xs: Iterable[float]) -> float:
        xs = list(xs)
        return float(np.mean(xs)) if xs else float('nan')

    def median(xs: Iterable[float]) -> float:
        xs = list(xs)
        return float(np.median(xs)) if xs else float('nan')

    return {
        'moving_cars': float(len(moving)),
        'moving_recall': 100.0 * len(found) / len(moving) if moving else float('nan'),
        'moving_mean_best_iou': mean(c['best_iou'] for c in moving),
        'moving_matched_mean_iou': mean(c['match_iou'] for c in found),
        'parked_cars': float(len(parked)),
        'parked_detected': 100.0 * sum(c['matched_id'] is not None for c in parked) / len(parked) if parked else float('nan'),
        'predicted_instances': float(sum(f['predicted'] for f in per_frame)),
        'false_proposals': float(sum(f['false_proposals'] for f in per_frame)),
        'moving_t_err_m': mean(c['t_err_m'] for c in moving),
        'moving_t_err_median_m': median(c['t_err_m'] for c in moving),
        'moving_r_err_deg': mean(c['r_err_deg'] for c in moving),
        'moving_gt_displacement_m': mean(c['gt_displacement_m'] for c in moving),
        'solved_t_err_m': mean(c['t_err_m'] for c in solved),
        'solved_r_err_deg': mean(c['r_err_deg'] for c in solved),
        'solved_objects': float(len(solved)),
        'parked_t_err_m': mean(c['t_err_m'] for c in parked),
        'ego_t_err_m': mean(f['ego_t_err_m'] for f in per_frame),
        'ego_r_err_deg': mean(f['ego_r_err_deg'] for f in per_frame),
        'ego_failed': float(sum(not f['ego_ok'] for f in per_frame)),
    }


def instance_quality(objects: np.ndarray, instances: np.ndarray, raw_kept: np.ndarray | None = None) -> dict[str, Any]:
    """How the predicted instances cover the ground-truth objects of one frame (KITTI obj_map).

    ``objects`` (H, W) GT ids (0 = background, k = k-th vehicle); ``instances`` (H, W) predicted
    ids (0 = background instance) and ``raw_kept`` (H, W) bool (pixels whose outputs are the raw
    cues), both already on the ``objects`` grid. Per object k: its pixel count (objects == k), the
    best IoU of any predicted instance with it and that instance's id (None, IoU 0 when none
    overlaps), and the one-to-one match at IoU >= MATCH_IOU (``match_instances``). For the
    foreground (objects > 0): its pixel count, and how many of them (and %) ended in the
    background instance and kept the raw cues (None when ``raw_kept`` is None).
    """
    objects = np.asarray(objects, np.int64)
    pred = np.asarray(instances, np.int64)
    ious = instance_ious(pred, objects)
    matched = {g: p for p, g, _ in match_instances(pred, objects, min_iou=MATCH_IOU)}
    ids, areas = np.unique(objects[objects > 0], return_counts=True)
    rows = []
    for gid, area in zip(ids.tolist(), areas.tolist(), strict=True):
        best = max(((iou, p) for (p, g), iou in ious.items() if g == gid), default=(0.0, None))
        rows.append({'gt_id': gid, 'pixels': area, 'best_iou': float(best[0]), 'best_id': best[1],
                     'matched_id': matched.get(gid)})
    fg = objects > 0
    n_fg = int(fg.sum())
    in_bg = int(np.count_nonzero(fg & (pred == 0)))
    kept = None if raw_kept is None else int(np.count_nonzero(fg & np.asarray(raw_kept, bool)))

    def share(n: int | None) -> float | None:
        return None if n is None else (100.0 * n / n_fg if n_fg else float('nan'))

    return {'objects': rows, 'fg_pixels': n_fg, 'fg_in_background': in_bg, 'fg_raw_kept': kept,
            'fg_background_share': share(in_bg), 'fg_raw_kept_share': share(kept)}


def summarise_instance_quality(per_frame: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Pool ``instance_quality`` over frames: mean best IoU over objects, matched share, and the
    pixel-weighted foreground shares (%) in the background instance and keeping the raw cues."""
    objects = [o for f in per_frame for o in f['objects']]
    n_fg = sum(f['fg_pixels'] for f in per_frame)
    kept = [f['fg_raw_kept'] for f in per_frame]
    kept_known = all(k is not None for k in kept)
    return {
        'frames': len(per_frame),
        'objects': len(objects),
        'object_pixels': int(sum(o['pixels'] for o in objects)),
        'mean_best_iou': float(np.mean([o['best_iou'] for o in objects])) if objects else float('nan'),
        'matched': 100.0 * sum(o['matched_id'] is not None for o in objects) / len(objects) if objects else float('nan'),
        'fg_pixels': int(n_fg),
        'fg_background_share': 100.0 * sum(f['fg_in_background'] for f in per_frame) / n_fg if n_fg else float('nan'),
        'fg_raw_kept_share': (100.0 * sum(kept) / n_fg if n_fg else float('nan')) if kept_known else None,
    }


# ---------------------------------------------------------------- pictures

_PANEL_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = np.ascontiguousarray(img.copy())
    cv2.rectangle(out, (0, 0), (min(out.shape[1] - 1, 10 + 9 * len(text)), 20), (0, 0, 0), -1)
    cv2.putText(out, text, (4, 15), _PANEL_FONT, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _grid(rows: Sequence[Sequence[tuple[np.ndarray, str] | None]], scale: float) -> np.ndarray:
    """Rows of (image, label) cells (None: blank) -> one picture; cells resized by ``scale``, then labelled."""
    first = next(c for r in rows for c in r if c is not None)[0]
    h, w = (int(round(first.shape[0] * scale)), int(round(first.shape[1] * scale)))
    blank = np.full((h, w, 3), 255, np.uint8)
    n = max(len(r) for r in rows)
    out_rows = []
    for r in rows:
        cells = []
        for c in r:
            if c is None:
                cells.append(blank)
                continue
            img = c[0] if scale == 1 else cv2.resize(c[0], (w, h), interpolation=cv2.INTER_AREA)
            cells.append(_label(img, c[1]))
        out_rows.append(np.concatenate(cells + [blank] * (n - len(cells)), axis=1))
    return np.concatenate(out_rows, axis=0)


def frame_pictures(
    out_dir: Path, item: EvalItem, estimates: Mapping[str, SceneFlowEstimate], instances: np.ndarray | None
) -> dict[str, str]:
    """Per-frame PNGs under ``out_dir``: error maps (KITTI log scale) of D1, D2, Fl, SF for each
    method, disparity / flow colourings of each method and of the GT, the instance map, and an
    overview grid (rows: left image, D0, D1/D2/Fl/SF errors, flow; columns: raw cues | DRISF).
    Returns {name: file name}. Maps whose GT is absent are skipped."""
    gt = item.gt
    fid = item.frame_id
    written: dict[str, str] = {}

    def save(name: str, img: np.ndarray) -> np.ndarray:
        path = out_dir / f'{fid}_{name}.png'
        write_png(path, img)
        written[name] = path.name
        return img

    left = np.asarray(item.frame0.left)
    left_rgb = left if left.ndim == 3 else np.repeat(left[..., None], 3, axis=-1)
    left_rgb = left_rgb.astype(np.uint8) if left_rgb.dtype == np.uint8 else np.clip(left_rgb * 255, 0, 255).astype(np.uint8)
    max_disp = float(np.max(gt['disp_occ_0'][0][gt['disp_occ_0'][1]])) if 'disp_occ_0' in gt and gt['disp_occ_0'][1].any() else None
    if max_disp is None:
        d = estimates['drisf'].disp0
        max_disp = float(np.nanmax(d)) if d is not None and np.isfinite(d).any() else None
    if 'flow_occ' in gt and gt['flow_occ'][1].any():
        max_flow = float(np.max(np.linalg.norm(gt['flow_occ'][0][gt['flow_occ'][1]], axis=-1)))
    else:
        f = estimates['raw'].flow
        max_flow = float(np.nanmax(np.linalg.norm(f, axis=-1))) if f is not None and np.isfinite(f).any() else None

    panels: dict[str, dict[str, tuple[np.ndarray, str]]] = {m: {} for m in estimates}
    for method, est in estimates.items():
        prefix = '' if method == 'drisf' else 'raw_'
        label = METHOD_LABELS[method]
        panels[method]['disp0'] = (save(f'{prefix}disp0', disparity_to_colour(est.disp0, est.disp0_valid, max_disp)), f'{label}: D0')
        save(f'{prefix}disp1', disparity_to_colour(est.disp1, est.disp1_valid, max_disp))
        panels[method]['flow'] = (save(f'{prefix}flow', flow_to_colour(est.flow, est.flow_valid, max_flow)), f'{label}: flow')
        for metric, key, fn, e, v in (('D1', 'disp_occ_0', colour.disparity_error_image, est.disp0, est.disp0_valid),
                                      ('D2', 'disp_occ_1', colour.disparity_error_image, est.disp1, est.disp1_valid),
                                      ('Fl', 'flow_occ', colour.flow_error_image, est.flow, est.flow_valid)):
            if key in gt:
                noc = gt.get(key.replace('occ', 'noc'))
                img = fn(e, gt[key], noc, est_valid=v)
                panels[method][metric] = (save(f'{prefix}{metric}_error', img), f'{label}: {metric} error')
        if all(k in gt for k in ('disp_occ_0', 'disp_occ_1', 'flow_occ')):
            img = colour.scene_flow_error_image(est.disp0, est.disp1, est.flow, gt, disp0_valid=est.disp0_valid,
                                                disp1_valid=est.disp1_valid, flow_valid=est.flow_valid)
            panels[method]['SF'] = (save(f'{prefix}SF_error', img), f'{label}: SF error')
    if 'disp_occ_0' in gt:
        save('gt_disp0', disparity_to_colour(gt['disp_occ_0'][0], gt['disp_occ_0'][1], max_disp))
    if 'flow_occ' in gt:
        save('gt_flow', flow_to_colour(gt['flow_occ'][0], gt['flow_occ'][1], max_flow))
    inst_panel = None
    if instances is not None:
        inst_panel = (save('instances', instance_colours(instances)), 'DRISF instances')
    rows: list[list[tuple[np.ndarray, str] | None]] = [[(left_rgb, f'{fid} left t0'), inst_panel]]
    for key in ('disp0', 'D1', 'D2', 'Fl', 'SF', 'flow'):
        if key in panels['raw'] and key in panels['drisf']:
            rows.append([panels['raw'][key], panels['drisf'][key]])
    scale = 0.5 if left_rgb.shape[1] > 800 else 1.0
    save('overview', _grid(rows, scale))
    return written


# ---------------------------------------------------------------- the loop


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if is_dataclass(obj):
        return asdict(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    return str(obj)


def _finite(obj: Any) -> Any:
    """NaN / inf -> None so the JSON is strict (json.dump would write NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def write_json(path: Path, data: Any) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_finite(json.loads(json.dumps(data, default=_json_default))), indent=2) + '\n')
    return path


def _with_density(scores: dict[str, float]) -> dict[str, float]:
    """Add ``density``: the share of valid-GT pixels with an estimate (SF's, else D1's), %."""
    out = dict(scores)
    for key in ('density/SF', 'density/D1', 'density/Fl'):
        if key in out:
            out['density'] = out[key]
            break
    return out


# Datasets whose frames some cue checkpoints were trained on: dataset -> the provider attribute saying so.
TRAINED_ON_ATTR = {'kitti-training': 'trained_on_kitti2015'}


def cue_training(pipeline: Any) -> dict[str, dict[str, Any]]:
    """{'stereo' | 'flow': {'provider': name, 'trained_on_kitti2015': bool}} of the cues that ran.

    The providers say so themselves (``trained_on_kitti2015``); a stereo provider that does not is
    taken as trained on KITTI 2015 when it is PSM-Net (its KITTI 2015 checkpoint was fine-tuned
    on the training images), a flow provider as not trained on it.
    """
    out = {}
    for role in ('stereo', 'flow'):
        obj = getattr(pipeline, role, None)
        name = str(getattr(obj, 'name', None) or pipeline.providers.get(role))
        default = role == 'stereo' and name == 'psmnet'
        out[role] = {'provider': name, 'trained_on_kitti2015': bool(getattr(obj, 'trained_on_kitti2015', default))}
    return out


def trained_on_eval_frames(training: Mapping[str, Mapping[str, Any]], dataset: str) -> list[str]:
    """'role=provider' of every cue (``cue_training``) trained on the frames of ``dataset``."""
    attr = TRAINED_ON_ATTR.get(dataset)
    return [f"{role}={c['provider']}" for role, c in training.items() if attr and c.get(attr)]


def config_record(config: Any, pipeline: Any, dataset: str = '') -> dict[str, Any]:
    """The configuration and the providers that actually ran, for summary.json; ``trained_on_eval_frames``
    lists the cues whose checkpoints were trained on ``dataset``'s frames (their figures are optimistic)."""
    training = cue_training(pipeline)
    rec = {
        'providers': dict(pipeline.providers),
        'stereo': pipeline.providers.get('stereo'),
        'flow': pipeline.providers.get('flow'),
        'matches': pipeline.providers.get('matches'),
        'instances': pipeline.providers.get('instances'),
        'device': pipeline.providers.get('device'),
        'requested_stereo': config.stereo,
        'prefer_accuracy': config.prefer_accuracy,
        'processing_scale': config.processing_scale,
        'dtype': config.dtype,
        'solver': _json_default(config.solver),
        'cue_training': training,
        'trained_on_eval_frames': trained_on_eval_frames(training, dataset),
    }
    return rec


def _csv_rows(frames: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[dict[str, Any]]]:
    metric_keys: list[str] = []
    for f in frames:
        for m in METHODS:
            for k in f.get(m, {}):
                if k not in metric_keys and k != 'frames':
                    metric_keys.append(k)
    rows = []
    for f in frames:
        for m in METHODS:
            row = {'frame_id': f['frame_id'], 'method': m, 'total_ms': f['timings_ms'].get('total')}
            row.update({k: f.get(m, {}).get(k) for k in metric_keys})
            rows.append(row)
    return ['frame_id', 'method', 'total_ms', *metric_keys], rows


def write_frames(out_dir: Path, frames: Sequence[Mapping[str, Any]]) -> None:
    """DIR/frames.json (everything per frame) and DIR/frames.csv (one row per frame and method)."""
    write_json(out_dir / 'frames.json', list(frames))
    header, rows = _csv_rows(frames)
    with (out_dir / 'frames.csv').open('w', newline='') as fh:
        writer = csv.DictWriter(fh, fieldnames=header)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ('' if v is None else (f'{v:.4f}' if isinstance(v, float) else v)) for k, v in row.items()})


def _timing_summary(frames: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    stages: dict[str, list[float]] = {}
    for f in frames:
        for k, v in f['timings_ms'].items():
            stages.setdefault(k, []).append(float(v))
    return {k: float(np.mean(v)) for k, v in stages.items()}


def _timing_median(frames: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    stages: dict[str, list[float]] = {}
    for f in frames:
        for k, v in f['timings_ms'].items():
            stages.setdefault(k, []).append(float(v))
    return {k: float(np.median(v)) for k, v in stages.items()}


def evaluate(
    items: Iterable[EvalItem],
    out_dir: str | Path,
    config: Any,
    *,
    dataset: str,
    total: int | None = None,
    pictures: bool = True,
    progress: bool = True,
    source: str = '',
    on_result: Callable[[EvalItem, Any], dict[str, Any] | None] | None = None,
    pipeline: Any = None,
) -> dict[str, Any]:
    """Run the pipeline on every item, score raw cues and DRISF, write every output file.

    Writes under ``out_dir``: ``disp_0/``, ``disp_1/``, ``flow/`` (DRISF, KITTI submission
    layout, named like the input frames), ``raw/{disp_0,disp_1,flow}/`` (the raw cues the same
    way), ``frames.csv``, ``frames.json``, ``summary.json``, ``report.md``, ``pictures/``.
    ``on_result(item, result)`` may return extra per-frame figures (stored under 'extra').
    Returns the summary (also in summary.json).
    """
    from drisf_ros.eval import report
    from drisf_ros.pipeline import SceneFlowPipeline

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pipe = pipeline if pipeline is not None else SceneFlowPipeline(config)
    cfg = config_record(config, pipe, dataset)
    print(f'drisf-eval {dataset}: providers ' + ', '.join(f'{k}={v}' for k, v in pipe.providers.items()), file=sys.stderr, flush=True)
    items = list(items) if total is None else items
    n = len(items) if total is None else total  # type: ignore[arg-type]
    bar = progress_bar(n, dataset, unit='frame', enabled=progress)
    scores = {m: SceneFlowScores() for m in METHODS}
    frames: list[dict[str, Any]] = []
    missing: dict[str, list[str]] = {}
    frames_without_gt: list[str] = []
    frames_without_obj: list[str] = []
    quality: list[dict[str, Any]] = []
    pic_dir = out / 'pictures'
    pic_files: dict[str, dict[str, str]] = {}
    for item in items:
        result = pipe.step(item.frame0, item.frame1)
        shape = item.frame0.left.shape[:2]
        est = {'raw': resample_estimate(raw_estimate(result.cues), shape),
               'raw_masked': resample_estimate(raw_estimate(result.cues, flow_mask=True), shape),
               'drisf': resample_estimate(drisf_estimate(result), shape)}
        for m, sub in (('drisf', out), ('raw', out / 'raw')):
            e = est[m]
            kitti.write_submission(sub, item.frame_id, e.disp0, e.disp1, e.flow,
                                   disp0_valid=e.disp0_valid, disp1_valid=e.disp1_valid, flow_valid=e.flow_valid)
        rec: dict[str, Any] = {'frame_id': item.frame_id}
        for key in item.missing:
            missing.setdefault(key, []).append(item.frame_id)
        if item.obj_map is None:
            frames_without_obj.append(item.frame_id)
        if item.gt:
            for m in METHODS:
                scores[m].add(est[m], item.gt, item.obj_map)
                rec[m] = _with_density(frame_scores(est[m], item.gt, item.obj_map))
        else:
            frames_without_gt.append(item.frame_id)
        rec['timings_ms'] = {k: float(v) for k, v in result.timings_ms.items()}
        rec['ego_ok'] = bool(result.ego.ok)
        rec['ego_motion'] = np.asarray(result.ego.motion).tolist()
        rec['objects'] = [{'id': int(o.instance_id), 'ok': bool(o.ok), 'pixels': int(o.pixels),
                           'speed_m_s': float(np.linalg.norm(o.linear)) if o.ok else None,
                           'reason': o.status.reason} for o in result.objects]
        rec['instances'] = int(len([i for i in np.unique(result.instances) if i > 0]))
        instances = resample_labels(result.instances, shape)
        if item.objects_gt is not None:
            kept = getattr(result, 'raw_kept', None)
            kept = None if kept is None else resample_labels(np.asarray(kept, np.uint8), shape) > 0
            rec['instance_quality'] = instance_quality(item.objects_gt, instances, kept)
            quality.append(rec['instance_quality'])
        if on_result is not None:
            extra = on_result(item, result)
            if extra is not None:
                rec['extra'] = extra
        if pictures:
            pic_files[item.frame_id] = frame_pictures(pic_dir, item, {m: est[m] for m in PICTURE_METHODS}, instances)
        frames.append(rec)
        info = f"frame {item.frame_id} {rec['timings_ms'].get('total', 0.0) / 1e3:.1f} s"
        if 'drisf' in rec and 'SF-all' in rec['drisf']:
            info += f" SF-all raw {rec['raw']['SF-all']:.2f}% -> DRISF {rec['drisf']['SF-all']:.2f}%"
        elif 'drisf' in rec:
            info += ''.join(f" {k} raw {rec['raw'][k]:.2f}% -> DRISF {rec['drisf'][k]:.2f}%"
                            for k in ('D1-all', 'Fl-all') if k in rec['drisf'] and k in rec['raw'])
        bar.set_postfix_str(info, refresh=False)
        bar.update()
    bar.close()

    summary: dict[str, Any] = {
        'dataset': dataset,
        'source': source,
        'frame_ids': [f['frame_id'] for f in frames],
        **{m: _with_density(scores[m].summary()) if scores[m].frames else {} for m in METHODS},
        'config': cfg,
        'missing': missing,
        'frames_without_gt': frames_without_gt,
        'frames_without_obj_map': frames_without_obj,
        **({'instance_quality': summarise_instance_quality(quality)} if quality else {}),
        'timings_ms': _timing_summary(frames),
        'timings_ms_median': _timing_median(frames),
        'frames': frames,
    }
    summary['notes'] = report.notes_for(summary)
    if pictures and frames:
        groups = report.before_after_groups(summary)
        if groups:
            colour.bar_chart(groups, pic_dir / 'before_after.png', title=f'{report.dataset_label(dataset)}: raw cues vs DRISF (outliers %)')
            summary['pictures'] = {'before_after': 'pictures/before_after.png', 'frames': pic_files}
        else:
            summary['pictures'] = {'frames': pic_files}
    write_frames(out, frames)
    write_json(out / 'summary.json', summary)
    (out / 'report.md').write_text(report.scene_flow_report(summary))
    return summary


def _run_kitti_folder(root: str | Path, out_dir: str | Path, config: Any, frames: Sequence[str] | None, *, year: int,
                      pictures: bool, progress: bool) -> dict[str, Any]:
    list_ids, items, images, prefix = ((kitti.list_frames, kitti_items, 'image_2', 'kitti') if year == 2015 else
                                       (kitti.list_frames_2012, kitti2012_items, 'image_0', 'kitti2012'))
    ids = list(frames) if frames else list_ids(root)
    if not ids:
        msg = f'{root} holds no frames ({images}/*_10.png)'
        raise EvalError(msg)
    split = 'training' if (Path(root) / 'training').is_dir() or Path(root).name == 'training' else 'unknown'
    return evaluate(items(root, ids), out_dir, config, dataset=f'{prefix}-{split}', total=len(ids),
                    pictures=pictures, progress=progress, source=str(root))


def run_kitti(root: str | Path, out_dir: str | Path, config: Any, *, frames: Sequence[str] | None = None,
              pictures: bool = True, progress: bool = True) -> dict[str, Any]:
    """``drisf-eval kitti``: every (or the listed) frame of a KITTI Scene Flow folder."""
    return _run_kitti_folder(root, out_dir, config, frames, year=2015, pictures=pictures, progress=progress)


def run_kitti2012(root: str | Path, out_dir: str | Path, config: Any, *, frames: Sequence[str] | None = None,
                  pictures: bool = True, progress: bool = True) -> dict[str, Any]:
    """``drisf-eval kitti2012``: every (or the listed) frame of a KITTI Stereo/Flow 2012 folder (D1 and Fl;
    dataset 'kitti2012-training')."""
    return _run_kitti_folder(root, out_dir, config, frames, year=2012, pictures=pictures, progress=progress)


def run_synthetic(out_dir: str | Path, config: Any, *, n_frames: int = 2, width: int = 320, height: int = 96,
                  seed: int = 0, pictures: bool = True, progress: bool = True, **options: Any) -> dict[str, Any]:
    """``drisf-eval synthetic``: consecutive pairs of one synthetic sequence, plus instance figures."""
    per_frame: list[dict[str, Any]] = []

    def on_result(item: EvalItem, result: Any) -> dict[str, Any]:
        rec = instance_errors(result, item.pair)
        per_frame.append(rec)
        return rec

    items = synthetic_items(n_frames, width=width, height=height, seed=seed, **options)
    summary = evaluate(items, out_dir, config, dataset='synthetic', total=n_frames, pictures=pictures,
                       progress=progress, source=f'synthetic.make_sequence({n_frames + 1}, width={width}, height={height}, seed={seed})',
                       on_result=on_result)
    summary['instances'] = summarise_instances(per_frame)
    from drisf_ros.eval import report

    out = Path(out_dir)
    write_json(out / 'summary.json', summary)
    (out / 'report.md').write_text(report.scene_flow_report(summary))
    return summary


# ---------------------------------------------------------------- odometry


def integrate_ego(motions: Sequence[np.ndarray | None]) -> tuple[np.ndarray, list[int]]:
    """Chain ego motions E_k (pose of cam_k in cam_{k-1}; None = failed) into (N+1, 4, 4) poses.

    pose_0 = I, pose_k = pose_{k-1} E_k; a failed pair holds the pose (pose_k = pose_{k-1}).
    Returns (poses, indices of the failed pairs).
    """
    poses = [np.eye(4)]
    failed = []
    for k, e in enumerate(motions):
        if e is None:
            failed.append(k)
            poses.append(poses[-1].copy())
        else:
            poses.append(poses[-1] @ np.asarray(e, np.float64))
    return np.stack(poses), failed


def run_odometry(sequence: str | Path, out_dir: str | Path, config: Any, *, n_frames: int | None = None,
                 progress: bool = True, segment_m: float = odometry.DEFAULT_SEGMENT_M) -> dict[str, Any]:
    """``drisf-eval odometry``: ego motion over consecutive pairs -> poses.txt, drift.json, trajectory.png, report.md."""
    from drisf_ros.eval import report
    from drisf_ros.pipeline import SceneFlowPipeline

    seq = odometry.load_sequence(sequence)
    n = len(seq) if n_frames is None else min(int(n_frames), len(seq))
    if n < 2:
        msg = f'{sequence}: need at least 2 frames for one pair, have {n}'
        raise EvalError(msg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pipe = SceneFlowPipeline(config)
    print('drisf-eval odometry: providers ' + ', '.join(f'{k}={v}' for k, v in pipe.providers.items()), file=sys.stderr, flush=True)
    stamps = seq.times[:n] if seq.times is not None else np.arange(n) * kitti.FRAME_INTERVAL_S

    def frame(k: int) -> StereoFrame:
        return StereoFrame(odometry.read_image(seq.left[k]), odometry.read_image(seq.right[k]), seq.camera,
                           stamp=float(stamps[k]), frame_id='camera')

    bar = progress_bar(n - 1, f'odometry {seq.name}', enabled=progress)
    motions: list[np.ndarray | None] = []
    pairs: list[dict[str, Any]] = []
    prev = frame(0)
    for k in range(1, n):
        cur = frame(k)
        result = pipe.step(prev, cur)
        e = np.asarray(result.ego.motion, np.float64)
        motions.append(e if result.ego.ok else None)
        rec = {'pair': k - 1, 'frames': [seq.left[k - 1].name, seq.left[k].name], 'ok': bool(result.ego.ok),
               'reason': result.ego.status.reason, 'motion': e.tolist(), 'timings_ms': dict(result.timings_ms),
               'objects': len(result.objects)}
        if seq.poses is not None:
            gt_rel = np.linalg.inv(seq.poses[k - 1]) @ seq.poses[k]
            t_err, r_err = rigid_motion_errors(e, gt_rel)
            rec['t_err_m'], rec['r_err_deg'] = float(t_err), float(r_err)
        pairs.append(rec)
        bar.set_postfix_str(f"pair {k - 1}->{k} {result.timings_ms.get('total', 0.0) / 1e3:.1f} s" + ('' if result.ego.ok else ' EGO FAILED'),
                            refresh=False)
        bar.update()
        prev = cur
    bar.close()
    poses, failed = integrate_ego(motions)
    odometry.write_poses(out / 'poses.txt', poses)
    gt = seq.poses[:n] if seq.poses is not None else None
    drift: dict[str, Any] = {'sequence': str(seq.path), 'frames': n, 'pairs': n - 1, 'failed_pairs': len(failed),
                             'failed_indices': failed, 'providers': dict(pipe.providers),
                             'processing_scale': config.processing_scale}
    if gt is not None:
        drift.update(odometry.trajectory_drift(poses, gt, segment_m))
        steps = [p for p in pairs if 't_err_m' in p]
        drift['pair_t_err_m'] = float(np.mean([p['t_err_m'] for p in steps]))
        drift['pair_r_err_deg'] = float(np.mean([p['r_err_deg'] for p in steps]))
    drift['timings_ms'] = _timing_summary(pairs)
    odometry.plot_trajectory(poses, gt, out / 'trajectory.png', title=f'{seq.name}: DRISF ego odometry ({n} frames)')
    write_json(out / 'drift.json', drift)
    write_json(out / 'pairs.json', pairs)
    (out / 'report.md').write_text(report.odometry_report(drift))
    return drift
