"""Instance maps against ground truth: IoU of every overlapping pair and the one-to-one match.

The one matching rule of the package (the KITTI/synthetic evaluation and the sample-bag demo):
greedy by IoU, best first; on equal IoU the smaller predicted id wins, then the smaller
ground-truth id. Ties are exact float equalities (two halves of one car, say), so the rule only
decides which equally good proposal is named; it never changes how many cars are matched.
"""

from __future__ import annotations

import numpy as np

__all__ = ['instance_ious', 'match_instances']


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
