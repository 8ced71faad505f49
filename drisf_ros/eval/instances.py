"""Instance maps against ground truth: IoU of every overlapping pair, the one-to-one match, and
the instance-level figures built on them (synthetic: per-car recall and motion errors,
``instance_errors``; KITTI obj_map: how the instances cover the vehicles, ``instance_quality``).

The one matching rule of the package (the KITTI/synthetic evaluation and the sample-bag demo):
greedy by IoU, best first; on equal IoU the smaller predicted id wins, then the smaller
ground-truth id. Ties are exact float equalities (two halves of one car, say), so the rule only
decides which equally good proposal is named; it never changes how many cars are matched.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from drisf_ros.eval.estimates import resample_labels
from drisf_ros.eval.metrics import rigid_motion_errors

# Minimum IoU for a predicted instance to count as finding a ground-truth car.
MATCH_IOU = 0.5
# Ground-truth cars smaller than this fraction of the image are not counted in the recall
# (a sliver at the border or behind another car); the same order as the proposals' minimum area.
MIN_GT_AREA_FRACTION = 0.002


def instance_ious(pred: np.ndarray, gt: np.ndarray) -> dict[tuple[int, int], float]:
    """IoU of every overlapping (pred_id > 0, gt_id > 0) pair of two (H, W) instance maps."""
    pred = np.asarray(pred, np.int64).ravel()
    gt = np.asarray(gt, np.int64).ravel()
    both = (pred > 0) & (gt > 0)
    area_p = dict(zip(*np.unique(pred[pred > 0], return_counts=True), strict=True))
    area_g = dict(zip(*np.unique(gt[gt > 0], return_counts=True), strict=True))
    keys, inter = np.unique(np.stack([pred[both], gt[both]]), axis=1, return_counts=True)
    return {(int(p), int(g)): float(n / (area_p[p] + area_g[g] - n)) for (p, g), n in zip(keys.T, inter, strict=True)}


def match_instances(pred: np.ndarray, gt: np.ndarray, *, min_iou: float) -> list[tuple[int, int, float]]:
    """Greedy one-to-one matching of (H, W) instance maps by IoU (0 = background in both).

    Returns (pred_id, gt_id, iou) for pairs with IoU >= ``min_iou``, best IoU first; equal IoUs
    go to the smaller pred_id, then the smaller gt_id (the module's rule). Raises ValueError
    when the maps differ in size.
    """
    pred = np.asarray(pred, np.int64)
    gt = np.asarray(gt, np.int64)
    if pred.shape != gt.shape:
        msg = f'instance maps differ in size: {pred.shape} vs {gt.shape}'
        raise ValueError(msg)
    pairs = sorted((-iou, p, g) for (p, g), iou in instance_ious(pred, gt).items() if iou >= min_iou)
    used_p: set[int] = set()
    used_g: set[int] = set()
    out = []
    for neg_iou, p, g in pairs:
        if p in used_p or g in used_g:
            continue
        used_p.add(p)
        used_g.add(g)
        out.append((p, g, -neg_iou))
    return out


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
