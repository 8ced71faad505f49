"""Making input bags: the synthetic KITTI-like sequence with ground truth, and converters from KITTI.

Every bag written here is a rosbag2 mcap (``--storage`` also offers sqlite3 and ros1) holding
stereo sets on the topics the replay and the node find by default::

    <prefix>/left/image_rect    <prefix>/right/image_rect     sensor_msgs/Image (mono8 or rgb8)
      (or .../image_rect/compressed, sensor_msgs/CompressedImage, with --compressed png|jpeg)
    <prefix>/left/camera_info   <prefix>/right/camera_info    sensor_msgs/CameraInfo
    /ground_truth/camera_pose                                 geometry_msgs/PoseStamped (when known)

The four messages of a set share one header stamp (hardware-triggered stereo); the log time is
the stamp. CameraInfo is referenced to the left camera: left P[0,3] = 0, right P[0,3] = -fx*B
(KITTI's P_rect_02/P_rect_03 or P2/P3 both have Tx != 0; B = (Tx_left - Tx_right) / fx).
The ground-truth pose is the left camera of frame k in the left camera of frame 0 (KITTI
``poses.txt``: REP-103 optical axes), frame_id ``gt_world``.

Commands (``drisf-bags --help``)::

    drisf-bags synthetic OUT [--frames 21 --width 416 --height 128 --seed 0 --compressed png]
    drisf-bags kitti-odometry SEQ_DIR OUT [--cameras auto|grey|colour --scale 0.5 --frames 0:11]
    drisf-bags kitti-sf ROOT OUT_DIR [--frames 000002,000003]
    drisf-bags sample [--force]       # regenerates the committed bags/sample and bags/sample_gt
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drisf_ros.core.geometry import StereoCamera
from drisf_ros.bag.io import STORAGES, BagError, BagWriter
from msg_adapters.camera_info import camera_infos_from_stereo
from msg_adapters.factory import new
from msg_adapters.image import array_to_compressed_image, array_to_image
from msg_adapters.motion import pose_msg
from msg_adapters.stamps import make_header, sec_to_ns

__all__ = [
    'DEFAULT_PREFIX',
    'GT_POSE_TOPIC',
    'GT_FRAME',
    'SAMPLE_BAG',
    'SAMPLE_GT',
    'SAMPLE_OPTIONS',
    'StereoTopics',
    'stereo_topics',
    'StereoBagWriter',
    'ConvertError',
    'write_synthetic',
    'convert_kitti_odometry',
    'convert_kitti_scene_flow',
    'load_ground_truth',
    'main',
]

DEFAULT_PREFIX = '/stereo'
GT_POSE_TOPIC = '/ground_truth/camera_pose'
GT_FRAME = 'gt_world'
LEFT_FRAME, RIGHT_FRAME = 'camera', 'camera_right'
KITTI_DT = 0.1  # s, KITTI's 10 Hz

HERE = Path(__file__).resolve().parent
SAMPLE_BAG = HERE / 'sample'
SAMPLE_GT = HERE / 'sample_gt'
# The committed sample: what `drisf-bags sample` regenerates (see bags/README.md).
SAMPLE_OPTIONS: dict[str, Any] = dict(n_frames=21, width=320, height=96, seed=7, n_cars=4, n_parked=1,
                                      compressed='png', dense='all')


class ConvertError(Exception):
    """An input folder cannot be converted (missing files, inconsistent sizes, bad options)."""


@dataclass(frozen=True)
class StereoTopics:
    left_image: str
    right_image: str
    left_info: str
    right_info: str


def stereo_topics(prefix: str = DEFAULT_PREFIX, compressed: bool = False) -> StereoTopics:
    """Topic names under ``prefix`` (image_transport's ``/compressed`` suffix for CompressedImage)."""
    p = prefix.rstrip('/')
    suffix = '/compressed' if compressed else ''
    return StereoTopics(f'{p}/left/image_rect{suffix}', f'{p}/right/image_rect{suffix}',
                        f'{p}/left/camera_info', f'{p}/right/camera_info')


def _encoding(image: np.ndarray) -> str:
    bits = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}.get(image.dtype)
    if bits is None:
        msg = f'images must be uint8 or uint16 to go into a bag; got {image.dtype}'
        raise ConvertError(msg)
    if image.ndim == 2:
        return f'mono{bits}'
    if image.ndim == 3 and image.shape[2] == 3:
        return f'rgb{bits}'
    msg = f'images must be (H, W) grey or (H, W, 3) RGB; got shape {image.shape}'
    raise ConvertError(msg)


class StereoBagWriter:
    """Stereo sets (and ground-truth poses) into a new bag; see the module doc for topics."""

    def __init__(self, path: str | Path, *, prefix: str = DEFAULT_PREFIX, compressed: str | None = None,
                 storage: str = 'mcap', overwrite: bool = False) -> None:
        if compressed not in (None, 'png', 'jpeg'):
            msg = f"compressed must be None, 'png' or 'jpeg'; got {compressed!r}"
            raise ConvertError(msg)
        self.bag = BagWriter(path, storage=storage, overwrite=overwrite)
        self.types = self.bag.typestore
        self.compressed = compressed
        self.topics = stereo_topics(prefix, compressed is not None)
        self.sets = 0

    def __enter__(self) -> StereoBagWriter:
        self.bag.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bag.close()

    def _infos(self, camera: StereoCamera, hl: Any, hr: Any) -> tuple[Any, Any]:
        out = []
        for fields, header in zip(camera_infos_from_stereo(camera), (hl, hr)):
            if self.bag.ros1:  # ROS 1 spells the matrices D, K, R, P
                fields = {(k.upper() if k in ('d', 'k', 'r', 'p') else k): v for k, v in fields.items()}
            roi = new(self.types, 'sensor_msgs/msg/RegionOfInterest', x_offset=0, y_offset=0, height=0, width=0,
                      do_rectify=False)
            out.append(new(self.types, 'sensor_msgs/msg/CameraInfo', header=header, roi=roi, **fields))
        return out[0], out[1]

    def _image(self, image: np.ndarray, header: Any) -> Any:
        if self.compressed is None:
            return array_to_image(image, _encoding(image), header, types=self.types)
        return array_to_compressed_image(image, header, self.compressed, types=self.types)

    def write_set(self, stamp_ns: int, left: np.ndarray, right: np.ndarray, camera: StereoCamera,
                  *, gt_pose: np.ndarray | None = None) -> None:
        """One stereo set at ``stamp_ns``; ``gt_pose`` (4, 4) left camera in the first camera."""
        if left.shape != right.shape or left.shape[:2] != (camera.height, camera.width):
            msg = f'left {left.shape}, right {right.shape} and camera {camera.width}x{camera.height} disagree'
            raise ConvertError(msg)
        hl = make_header(stamp_ns, LEFT_FRAME, types=self.types)
        hr = make_header(stamp_ns, RIGHT_FRAME, types=self.types)
        info_l, info_r = self._infos(camera, hl, hr)
        t = self.topics
        self.bag.write(t.left_info, info_l, stamp_ns)
        self.bag.write(t.right_info, info_r, stamp_ns)
        self.bag.write(t.left_image, self._image(left, hl), stamp_ns)
        self.bag.write(t.right_image, self._image(right, hr), stamp_ns)
        if gt_pose is not None:
            pose = pose_msg(np.asarray(gt_pose, dtype=np.float64), types=self.types)
            msg = new(self.types, 'geometry_msgs/msg/PoseStamped',
                      header=make_header(stamp_ns, GT_FRAME, types=self.types), pose=pose)
            self.bag.write(GT_POSE_TOPIC, msg, stamp_ns)
        self.sets += 1


# ---------------------------------------------------------------- synthetic


def _mat_list(m: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(m, dtype=np.float64).reshape(-1)]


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
    from drisf_ros.eval.kitti import write_disparity_png, write_flow_png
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
    h, w = cam.height, cam.width
    vv, uu = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing='ij')
    parked = {c.id for c in seq.cars if c.parked}
    pairs = []
    for k in range(n_frames - 1):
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
    if dense in ('instances', 'all'):
        gt['files']['instances'] = 'instances/{k:06d}.png (uint16 ids of frame k, 0 = static background)'
        for k in range(n_frames):
            path = gt_dir / 'instances' / f'{k:06d}.png'
            path.parent.mkdir(exist_ok=True)
            if not cv2.imwrite(str(path), seq.instances[k].astype(np.uint16)):
                msg = f'could not write {path}'
                raise ConvertError(msg)
    if dense == 'all':
        gt['files']['disparity'] = 'disparity/{k:06d}.png (KITTI devkit encoding, frame k)'
        gt['files']['flow'] = 'flow/{k:06d}.png (KITTI devkit encoding, pair k -> k+1, t0 grid)'
        for k in range(n_frames):
            write_disparity_png(gt_dir / 'disparity' / f'{k:06d}.png', seq.disparities[k])
        for k in range(n_frames - 1):
            pair = seq.pair(k)
            write_flow_png(gt_dir / 'flow' / f'{k:06d}.png', pair.flow)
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


# ---------------------------------------------------------------- KITTI odometry


def _parse_calib(path: Path) -> dict[str, np.ndarray]:
    """The 3x4 projection matrices of a calibration file, by key."""
    from drisf_ros.eval.kitti import KittiError, read_key_values

    try:
        values = read_key_values(path)
    except KittiError as err:
        raise ConvertError(str(err)) from err
    return {key: vals.reshape(3, 4) for key, vals in values.items() if vals.size == 12}


def _parse_range(text: str | None, n: int) -> range:
    """'START:END' (END exclusive, either may be empty) -> range over [0, n)."""
    if not text:
        return range(n)
    start_s, sep, end_s = text.partition(':')
    if not sep:
        msg = f"frame range must look like 'START:END' (END exclusive); got {text!r}"
        raise ConvertError(msg)
    try:
        start = int(start_s) if start_s else 0
        end = int(end_s) if end_s else n
    except ValueError as err:
        msg = f'frame range {text!r} is not made of integers'
        raise ConvertError(msg) from err
    start, end = max(0, start), min(n, end)
    if end - start < 1:
        msg = f'frame range {text!r} selects no frames of the {n} available'
        raise ConvertError(msg)
    return range(start, end)


def _resize(image: np.ndarray, camera: StereoCamera) -> np.ndarray:
    if image.shape[:2] == (camera.height, camera.width):
        return image
    return cv2.resize(image, (camera.width, camera.height), interpolation=cv2.INTER_AREA)


def convert_kitti_odometry(seq_dir: str | Path, out: str | Path, *, cameras: str = 'auto', scale: float = 1.0,
                           frames: str | None = None, compressed: str | None = None, prefix: str = DEFAULT_PREFIX,
                           storage: str = 'mcap', overwrite: bool = False,
                           start_stamp: float = 0.0) -> dict[str, Any]:
    """A KITTI odometry (or raw-style) sequence folder -> one bag.

    ``cameras``: 'grey' (``image_0``/``image_1`` with P0/P1), 'colour' (``image_2``/``image_3``
    with P2/P3) or 'auto' (grey when present). Stamps: ``times.txt`` when present, else 10 Hz from
    0, plus ``start_stamp`` (s). ``poses.txt``, when present, becomes ``/ground_truth/camera_pose``
    re-based on the first converted frame. ``scale`` resizes images and camera; ``frames``
    'START:END' picks a range. Returns a summary (frames, size, camera, stamps).
    """
    from drisf_ros.eval.kitti import KittiError, read_image as read_colour, stereo_camera_from_projections
    from drisf_ros.eval.odometry import OdometryError, paired_images, read_image as read_grey, read_poses

    seq = Path(seq_dir)
    if not seq.is_dir():
        msg = f'{seq} is not a folder'
        raise ConvertError(msg)
    if cameras == 'auto':
        cameras = 'grey' if (seq / 'image_0').is_dir() else 'colour'
    if cameras not in ('grey', 'colour'):
        msg = f"cameras must be 'auto', 'grey' or 'colour'; got {cameras!r}"
        raise ConvertError(msg)
    left_dir, right_dir, pl, pr = ('image_0', 'image_1', 'P0', 'P1') if cameras == 'grey' else ('image_2', 'image_3', 'P2', 'P3')
    try:
        left, right = paired_images(seq, left_dir, right_dir)
    except OdometryError as err:
        raise ConvertError(str(err)) from err
    calib = _parse_calib(seq / 'calib.txt')
    for key in (pl, pr):
        if key not in calib:
            msg = f'{seq / "calib.txt"} has no {key}: line (12 numbers) for the {cameras} cameras'
            raise ConvertError(msg)
    reader = read_grey if cameras == 'grey' else read_colour
    try:
        first = reader(left[0])
        camera = stereo_camera_from_projections(calib[pl], calib[pr], first.shape[1], first.shape[0],
                                                str(seq / 'calib.txt'))
    except (KittiError, OdometryError) as err:
        raise ConvertError(str(err)) from err
    if scale != 1.0:
        if not 0.0 < scale <= 4.0:
            msg = f'scale must be in (0, 4]; got {scale}'
            raise ConvertError(msg)
        camera_out = camera.scaled(scale)
    else:
        camera_out = camera
    n = len(left)
    times = np.arange(n) * KITTI_DT
    if (seq / 'times.txt').is_file():
        times = np.loadtxt(seq / 'times.txt', dtype=np.float64, ndmin=1)
        if len(times) != n:
            msg = f'{seq / "times.txt"} has {len(times)} stamps for {n} images'
            raise ConvertError(msg)
    poses = None
    if (seq / 'poses.txt').is_file():
        try:
            poses = read_poses(seq / 'poses.txt')
        except OdometryError as err:
            raise ConvertError(str(err)) from err
        if len(poses) != n:
            msg = f'{seq / "poses.txt"} has {len(poses)} poses for {n} images'
            raise ConvertError(msg)
    idx = _parse_range(frames, n)
    base = np.linalg.inv(poses[idx[0]]) if poses is not None else None
    with StereoBagWriter(out, prefix=prefix, compressed=compressed, storage=storage, overwrite=overwrite) as writer:
        for k in idx:
            try:
                img_l, img_r = reader(left[k]), reader(right[k])
            except (KittiError, OdometryError) as err:
                raise ConvertError(str(err)) from err
            if img_l.shape[:2] != (camera.height, camera.width) or img_r.shape[:2] != (camera.height, camera.width):
                msg = (f'{left[k].name}: images are {img_l.shape[1]}x{img_l.shape[0]} / {img_r.shape[1]}x{img_r.shape[0]} '
                       f'but the first frame is {camera.width}x{camera.height}')
                raise ConvertError(msg)
            gt = base @ poses[k] if poses is not None else None
            writer.write_set(sec_to_ns(float(times[k]) + start_stamp), _resize(img_l, camera_out),
                             _resize(img_r, camera_out), camera_out, gt_pose=gt)
    return {'frames': len(idx), 'first': idx[0], 'camera': camera_out, 'cameras': cameras,
            'ground_truth': poses is not None, 'path': str(out)}


# ---------------------------------------------------------------- KITTI scene flow


def convert_kitti_scene_flow(root: str | Path, out_dir: str | Path, *, frames: list[str] | None = None,
                             compressed: str | None = None, prefix: str = DEFAULT_PREFIX, storage: str = 'mcap',
                             overwrite: bool = False) -> list[Path]:
    """A KITTI Scene Flow folder -> one two-set bag per frame pair, ``<out_dir>/<id>``.

    The frames are unrelated scenes of differing sizes, so each pair gets its own bag (and
    CameraInfo) with stamps 0 and 0.1 s.
    """
    from drisf_ros.eval.kitti import KittiError, list_frames, load_frame

    try:
        ids = list_frames(root)
    except KittiError as err:
        raise ConvertError(str(err)) from err
    if frames:
        unknown = sorted(set(frames) - set(ids))
        if unknown:
            msg = f'{root}: no frames {unknown}; available: {ids[:10]}{"..." if len(ids) > 10 else ""}'
            raise ConvertError(msg)
        ids = [i for i in ids if i in set(frames)]
    if not ids:
        msg = f'{root} holds no scene flow frames (image_2/<id>_10.png)'
        raise ConvertError(msg)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for fid in ids:
        try:
            frame = load_frame(root, fid)
        except KittiError as err:
            raise ConvertError(str(err)) from err
        path = out_dir / (fid + ('.bag' if storage == 'ros1' else ''))
        with StereoBagWriter(path, prefix=prefix, compressed=compressed, storage=storage, overwrite=overwrite) as w:
            w.write_set(0, frame.left0, frame.right0, frame.camera)
            w.write_set(sec_to_ns(KITTI_DT), frame.left1, frame.right1, frame.camera)
        paths.append(path)
    return paths


# ---------------------------------------------------------------- CLI


def _compression(text: str) -> str | None:
    return None if text == 'none' else text


def _add_common(p: argparse.ArgumentParser, compressed: str = 'none') -> None:
    p.add_argument('--compressed', choices=('none', 'png', 'jpeg'), default=compressed,
                   help=('store sensor_msgs/CompressedImage of this format (topics .../image_rect/compressed); '
                         f'none = raw sensor_msgs/Image (default {compressed})'))
    p.add_argument('--prefix', default=DEFAULT_PREFIX, help=f'topic namespace (default {DEFAULT_PREFIX})')
    p.add_argument('--storage', choices=STORAGES, default='mcap', help='bag storage (default mcap)')
    p.add_argument('--force', action='store_true', help='replace an existing output bag')


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='drisf-bags', description='Make input bags for drisf-replay and the node.')
    sub = ap.add_subparsers(dest='command', required=True)

    p = sub.add_parser('synthetic', help='render a synthetic KITTI-like sequence with ground truth')
    p.add_argument('out', type=Path, help='output bag (a rosbag2 folder)')
    p.add_argument('--gt', type=Path, default=None, help='ground truth folder (default OUT_gt)')
    p.add_argument('--frames', type=int, default=21)
    p.add_argument('--width', type=int, default=416)
    p.add_argument('--height', type=int, default=128)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--cars', type=int, default=4)
    p.add_argument('--parked', type=int, default=None, help='how many of the cars are parked (default half)')
    p.add_argument('--dense', choices=('none', 'instances', 'all'), default='all',
                   help='dense ground truth files: instance maps, + disparity and flow (default all)')
    _add_common(p, compressed='png')

    p = sub.add_parser('kitti-odometry', help='KITTI odometry/raw-style sequence -> one bag')
    p.add_argument('seq_dir', type=Path, help='folder with image_0/image_1 (or image_2/image_3) and calib.txt')
    p.add_argument('out', type=Path)
    p.add_argument('--cameras', choices=('auto', 'grey', 'colour'), default='auto')
    p.add_argument('--scale', type=float, default=1.0, help='resize images and camera (e.g. 0.5)')
    p.add_argument('--frames', default=None, help="'START:END' range of frames (END exclusive)")
    p.add_argument('--start-stamp', type=float, default=0.0, help='seconds added to every stamp')
    _add_common(p)

    p = sub.add_parser('kitti-sf', help='KITTI Scene Flow folder -> one bag per frame pair')
    p.add_argument('root', type=Path, help='KITTI scene flow root (holding training/ or image_2/)')
    p.add_argument('out_dir', type=Path)
    p.add_argument('--frames', default=None, help='comma-separated frame ids (default all)')
    _add_common(p)

    p = sub.add_parser('sample', help='regenerate the committed sample bag and its ground truth')
    p.add_argument('--out', type=Path, default=SAMPLE_BAG)
    p.add_argument('--gt', type=Path, default=None)
    p.add_argument('--force', action='store_true')
    return ap


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob('*') if f.is_file())


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == 'synthetic':
            gt = write_synthetic(args.out, args.gt, n_frames=args.frames, width=args.width, height=args.height,
                                 seed=args.seed, n_cars=args.cars, n_parked=args.parked, compressed=_compression(args.compressed),
                                 dense=args.dense, storage=args.storage, overwrite=args.force, prefix=args.prefix)
            gt_dir = args.gt or args.out.with_name(args.out.name + '_gt')
            print(f'wrote {args.out} ({len(gt["stamps_ns"])} stereo sets, {_size(args.out) / 1e6:.1f} MB) '
                  f'and ground truth {gt_dir}')
        elif args.command == 'sample':
            gt_dir = args.gt or (SAMPLE_GT if args.out == SAMPLE_BAG else args.out.with_name(args.out.name + '_gt'))
            gt = write_synthetic(args.out, gt_dir, overwrite=args.force, **SAMPLE_OPTIONS)
            print(f'wrote {args.out} ({len(gt["stamps_ns"])} stereo sets, {_size(args.out) / 1e6:.2f} MB) '
                  f'and ground truth {gt_dir} ({_size(gt_dir) / 1e6:.2f} MB)')
        elif args.command == 'kitti-odometry':
            info = convert_kitti_odometry(args.seq_dir, args.out, cameras=args.cameras, scale=args.scale,
                                          frames=args.frames, compressed=_compression(args.compressed), prefix=args.prefix,
                                          storage=args.storage, overwrite=args.force, start_stamp=args.start_stamp)
            cam = info['camera']
            print(f'wrote {args.out}: {info["frames"]} stereo sets ({info["cameras"]}, {cam.width}x{cam.height}, '
                  f'baseline {cam.baseline:.4f} m, ground truth {"yes" if info["ground_truth"] else "no"}, '
                  f'{_size(args.out) / 1e6:.1f} MB)')
        else:
            frames = [f.strip() for f in args.frames.split(',')] if args.frames else None
            paths = convert_kitti_scene_flow(args.root, args.out_dir, frames=frames, compressed=_compression(args.compressed),
                                             prefix=args.prefix, storage=args.storage, overwrite=args.force)
            print(f'wrote {len(paths)} bags under {args.out_dir}: {", ".join(p.name for p in paths)}')
    except (ConvertError, BagError) as err:
        print(f'drisf-bags: error: {err}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
