"""``drisf-bags synthetic`` and ``sample``: a synthetic sequence as a bag plus its ground-truth
folder (``gt.json``, instance maps), and reading that folder back."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from msg_adapters.stamps import sec_to_ns
from bags.stereo_bag import DEFAULT_PREFIX, ConvertError, StereoBagWriter

HERE = Path(__file__).resolve().parent
SAMPLE_BAG = HERE / 'sample'
SAMPLE_GT = HERE / 'sample_gt'
# The committed sample: what `drisf-bags sample` regenerates (see bags/README.md).
SAMPLE_OPTIONS: dict[str, Any] = dict(n_frames=21, width=320, height=96, seed=7, n_cars=4, n_parked=1,
                                      compressed='png', dense='all')


def _mat_list(m: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(m, dtype=np.float64).reshape(-1)]


def _pair_records(seq: Any, stamps_ns: list[int]) -> list[dict[str, Any]]:
    """gt.json's per-pair records: ego motion and, per car, its motions, t0 centroid and pixels."""
    cam = seq.camera
    h, w = cam.height, cam.width
    vv, uu = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing='ij')
    parked = {c.id for c in seq.cars if c.parked}
    pairs = []
    for k in range(len(seq.frames) - 1):
        depth = cam.fxb / seq.disparities[k]
        pts = np.stack([(uu - cam.cx) / cam.fx * depth, (vv - cam.cy) / cam.fy * depth, depth], axis=-1)
        objects = []
        for cid in sorted(int(i) for i in np.unique(seq.instances[k]) if i != 0):
            mask = seq.instances[k] == cid
            objects.append({
                'id': cid,
                'parked': cid in parked,
                'pixels': int(mask.sum()),
                'centroid0': [float(x) for x in pts[mask].mean(axis=0)],
                'motion': _mat_list(seq.object_motions[k][cid]),
                'world_motion': _mat_list(seq.object_world_motions[k][cid]),
            })
        pairs.append({'index': k, 'stamp0_ns': stamps_ns[k], 'stamp1_ns': stamps_ns[k + 1],
                      'ego_motion': _mat_list(seq.ego_motions[k]), 'objects': objects})
    return pairs


def _write_dense_maps(gt_dir: Path, seq: Any, dense: str) -> dict[str, str]:
    """The instance (and, for dense='all', disparity and flow) PNGs; gt.json's 'files' entry."""
    from drisf_ros.eval.kitti import write_disparity_png, write_flow_png

    files: dict[str, str] = {}
    n_frames = len(seq.frames)
    if dense in ('instances', 'all'):
        files['instances'] = 'instances/{k:06d}.png (uint16 ids of frame k, 0 = static background)'
        for k in range(n_frames):
            path = gt_dir / 'instances' / f'{k:06d}.png'
            path.parent.mkdir(exist_ok=True)
            if not cv2.imwrite(str(path), seq.instances[k].astype(np.uint16)):
                msg = f'could not write {path}'
                raise ConvertError(msg)
    if dense == 'all':
        files['disparity'] = 'disparity/{k:06d}.png (KITTI devkit encoding, frame k)'
        files['flow'] = 'flow/{k:06d}.png (KITTI devkit encoding, pair k -> k+1, t0 grid)'
        for k in range(n_frames):
            write_disparity_png(gt_dir / 'disparity' / f'{k:06d}.png', seq.disparities[k])
        for k in range(n_frames - 1):
            pair = seq.pair(k)
            write_flow_png(gt_dir / 'flow' / f'{k:06d}.png', pair.flow)
    return files


def write_synthetic(out: str | Path, gt_dir: str | Path | None = None, *, n_frames: int = 21, width: int = 416,
                    height: int = 128, seed: int = 0, n_cars: int = 4, n_parked: int | None = None,
                    compressed: str | None = 'png', dense: str = 'all', storage: str = 'mcap',
                    overwrite: bool = False, start_stamp: float = 0.0, prefix: str = DEFAULT_PREFIX,
                    **scene: Any) -> dict[str, Any]:
    """Render a synthetic street sequence (drisf_ros.synthetic) into a bag plus ground truth files.

    ``gt_dir`` (default ``<out>_gt``) gets ``gt.json`` (camera, stamps, poses, per-pair ego motion
    E and per-object T_i, world motion E T_i, t0 centroid, pixel count), ``poses.txt`` (KITTI format)
    and, by ``dense``: ``'instances'`` -> ``instances/<k>.png`` (uint16 ids of frame k);
    ``'all'`` adds ``disparity/<k>.png`` (frame k) and ``flow/<k>.png`` (pair k -> k + 1), both in
    the KITTI devkit encoding; ``'none'`` writes no maps. Returns the gt.json content.
    """
    from drisf_ros.synthetic import make_sequence

    if dense not in ('none', 'instances', 'all'):
        msg = f"dense must be 'none', 'instances' or 'all'; got {dense!r}"
        raise ConvertError(msg)
    if n_frames < 2:
        msg = f'a sequence needs at least 2 frames; got {n_frames}'
        raise ConvertError(msg)
    out = Path(out)
    gt_dir = Path(gt_dir) if gt_dir is not None else out.with_name(out.name + '_gt')
    if gt_dir.exists() and not overwrite:
        msg = f'{gt_dir} exists already; not overwriting it (pass --force)'
        raise ConvertError(msg)
    if gt_dir.exists() and any(gt_dir.iterdir()) and not (gt_dir / 'gt.json').is_file():
        msg = f'{gt_dir} exists and holds no gt.json: not a ground-truth folder, not deleting it'
        raise ConvertError(msg)
    seq = make_sequence(n_frames, width=width, height=height, seed=seed, n_cars=n_cars, n_parked=n_parked,
                        start_stamp=start_stamp, **scene)
    cam = seq.camera
    stamps_ns = [sec_to_ns(float(s)) for s in seq.stamps]
    with StereoBagWriter(out, prefix=prefix, compressed=compressed, storage=storage, overwrite=overwrite) as writer:
        for k, frame in enumerate(seq.frames):
            writer.write_set(stamps_ns[k], frame.left, frame.right, cam, gt_pose=seq.poses[k])

    if gt_dir.exists():
        import shutil

        shutil.rmtree(gt_dir)
    gt_dir.mkdir(parents=True)
    pairs = _pair_records(seq, stamps_ns)
    gt = {
        'description': ('drisf_ros synthetic sequence (drisf_ros.synthetic.make_sequence). Matrices are 4x4 '
                        'row-major. poses[k]: left camera of frame k in the left camera of frame 0. '
                        'ego_motion E = pose of cam1 in cam0; motion T_i: X_cam1 = T_i X_cam0; '
                        'world_motion = E T_i (identity for parked cars); centroid0: mean of the '
                        "object's GT 3D points at t0 in cam0 (m). Instance ids are the cars' ids."),
        'generator': {'n_frames': n_frames, 'width': width, 'height': height, 'seed': seed, 'n_cars': n_cars,
                      'n_parked': n_parked, 'compressed': compressed, 'dense': dense, 'start_stamp': start_stamp,
                      **{k: v for k, v in scene.items() if isinstance(v, (int, float, str, bool))}},
        'camera': {'fx': cam.fx, 'fy': cam.fy, 'cx': cam.cx, 'cy': cam.cy, 'baseline': cam.baseline,
                   'width': cam.width, 'height': cam.height, 'doffs': cam.doffs},
        'stamps_ns': stamps_ns,
        'poses': [_mat_list(p) for p in seq.poses],
        'cars': [{'id': c.id, 'parked': c.parked, 'speed': c.speed, 'yaw_rate': c.yaw_rate,
                  'size': [c.length, c.width, c.height]} for c in seq.cars],
        'pairs': pairs,
        'files': {},
    }
    from drisf_ros.eval.odometry import write_poses

    write_poses(gt_dir / 'poses.txt', seq.poses)
    gt['files'] = _write_dense_maps(gt_dir, seq, dense)
    (gt_dir / 'gt.json').write_text(json.dumps(gt, indent=1) + '\n')
    return gt


def load_ground_truth(gt_dir: str | Path) -> dict[str, Any]:
    """Read ``gt.json`` of a synthetic sequence; matrices come back as (4, 4) arrays."""
    gt_dir = Path(gt_dir)
    path = gt_dir / 'gt.json' if gt_dir.is_dir() else gt_dir
    try:
        gt = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        msg = f'cannot read ground truth {path}: {err}'
        raise ConvertError(msg) from err
    gt['poses'] = np.array(gt['poses'], dtype=np.float64).reshape(-1, 4, 4)
    for pair in gt['pairs']:
        pair['ego_motion'] = np.array(pair['ego_motion'], dtype=np.float64).reshape(4, 4)
        for obj in pair['objects']:
            obj['motion'] = np.array(obj['motion'], dtype=np.float64).reshape(4, 4)
            obj['world_motion'] = np.array(obj['world_motion'], dtype=np.float64).reshape(4, 4)
            obj['centroid0'] = np.array(obj['centroid0'], dtype=np.float64)
    gt['root'] = str(path.parent)
    return gt
