"""The frames an evaluation walks: ``EvalItem`` (inputs + ground truth) from KITTI 2015/2012
folders and synthetic sequences (with their exact ground truth)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drisf_ros.core.stereo_set import StereoFrame
from drisf_ros.eval import kitti
from drisf_ros.eval.kitti import Valued
from drisf_ros.eval.errors import EvalError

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
