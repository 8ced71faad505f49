"""``drisf-bags kitti-odometry`` and ``kitti-sf``: KITTI odometry sequences and KITTI scene flow
frames as stereo bags (the CameraInfo and pose conventions are in ``bags.tools``)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drisf_ros.core.geometry import StereoCamera
from msg_adapters.stamps import sec_to_ns
from bags.stereo_bag import DEFAULT_PREFIX, ConvertError, StereoBagWriter

KITTI_DT = 0.1  # s, KITTI's 10 Hz


# ---------------------------------------------------------------- KITTI odometry


@contextmanager
def _convert_errors() -> Iterator[None]:
    """The KITTI and odometry readers' errors as ConvertError (the bag tools' error)."""
    from drisf_ros.eval.kitti import KittiError
    from drisf_ros.eval.odometry import OdometryError

    try:
        yield
    except (KittiError, OdometryError) as err:
        raise ConvertError(str(err)) from err


def _parse_calib(path: Path) -> dict[str, np.ndarray]:
    """The 3x4 projection matrices of a calibration file, by key."""
    from drisf_ros.eval.kitti import read_key_values

    with _convert_errors():
        values = read_key_values(path)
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
    from drisf_ros.eval.kitti import read_image as read_colour
    from drisf_ros.eval.odometry import paired_images, read_image as read_grey

    seq = Path(seq_dir)
    if not seq.is_dir():
        msg = f'{seq} is not a folder'
        raise ConvertError(msg)
    if cameras == 'auto':
        cameras = 'grey' if (seq / 'image_0').is_dir() else 'colour'
    if cameras not in ('grey', 'colour'):
        msg = f"cameras must be 'auto', 'grey' or 'colour'; got {cameras!r}"
        raise ConvertError(msg)
    left_dir, right_dir = ('image_0', 'image_1') if cameras == 'grey' else ('image_2', 'image_3')
    with _convert_errors():
        left, right = paired_images(seq, left_dir, right_dir)
    reader = read_grey if cameras == 'grey' else read_colour
    camera = _sequence_camera(seq, cameras, reader, left[0])
    camera_out = _scaled(camera, scale)
    n = len(left)
    times = _sequence_times(seq, n)
    poses = _sequence_poses(seq, n)
    idx = _parse_range(frames, n)
    base = np.linalg.inv(poses[idx[0]]) if poses is not None else None
    with StereoBagWriter(out, prefix=prefix, compressed=compressed, storage=storage, overwrite=overwrite) as writer:
        for k in idx:
            img_l, img_r = _read_pair(reader, left[k], right[k], camera)
            gt = base @ poses[k] if poses is not None else None
            writer.write_set(sec_to_ns(float(times[k]) + start_stamp), _resize(img_l, camera_out),
                             _resize(img_r, camera_out), camera_out, gt_pose=gt)
    return {'frames': len(idx), 'first': idx[0], 'camera': camera_out, 'cameras': cameras,
            'ground_truth': poses is not None, 'path': str(out)}


def _sequence_camera(seq: Path, cameras: str, reader: Callable[[Path], np.ndarray], first_left: Path) -> StereoCamera:
    """The stereo camera of ``calib.txt`` (P0/P1 for the grey cameras, P2/P3 for the colour ones)
    at the size of the first left image."""
    from drisf_ros.eval.kitti import stereo_camera_from_projections

    pl, pr = ('P0', 'P1') if cameras == 'grey' else ('P2', 'P3')
    calib = _parse_calib(seq / 'calib.txt')
    for key in (pl, pr):
        if key not in calib:
            msg = f'{seq / "calib.txt"} has no {key}: line (12 numbers) for the {cameras} cameras'
            raise ConvertError(msg)
    with _convert_errors():
        first = reader(first_left)
        return stereo_camera_from_projections(calib[pl], calib[pr], first.shape[1], first.shape[0],
                                              str(seq / 'calib.txt'))


def _scaled(camera: StereoCamera, scale: float) -> StereoCamera:
    if scale == 1.0:
        return camera
    if not 0.0 < scale <= 4.0:
        msg = f'scale must be in (0, 4]; got {scale}'
        raise ConvertError(msg)
    return camera.scaled(scale)


def _sequence_times(seq: Path, n: int) -> np.ndarray:
    """The ``n`` stamps (s) of ``times.txt``, or 10 Hz from 0 without one."""
    if not (seq / 'times.txt').is_file():
        return np.arange(n) * KITTI_DT
    times = np.loadtxt(seq / 'times.txt', dtype=np.float64, ndmin=1)
    if len(times) != n:
        msg = f'{seq / "times.txt"} has {len(times)} stamps for {n} images'
        raise ConvertError(msg)
    return times


def _sequence_poses(seq: Path, n: int) -> np.ndarray | None:
    """The ``n`` camera poses of ``poses.txt``, or None without one."""
    from drisf_ros.eval.odometry import read_poses

    if not (seq / 'poses.txt').is_file():
        return None
    with _convert_errors():
        poses = read_poses(seq / 'poses.txt')
    if len(poses) != n:
        msg = f'{seq / "poses.txt"} has {len(poses)} poses for {n} images'
        raise ConvertError(msg)
    return poses


def _read_pair(reader: Callable[[Path], np.ndarray], left: Path, right: Path,
               camera: StereoCamera) -> tuple[np.ndarray, np.ndarray]:
    """One stereo pair, checked to have the first frame's size."""
    with _convert_errors():
        img_l, img_r = reader(left), reader(right)
    if img_l.shape[:2] != (camera.height, camera.width) or img_r.shape[:2] != (camera.height, camera.width):
        msg = (f'{left.name}: images are {img_l.shape[1]}x{img_l.shape[0]} / {img_r.shape[1]}x{img_r.shape[0]} '
               f'but the first frame is {camera.width}x{camera.height}')
        raise ConvertError(msg)
    return img_l, img_r


# ---------------------------------------------------------------- KITTI scene flow


def convert_kitti_scene_flow(root: str | Path, out_dir: str | Path, *, frames: list[str] | None = None,
                             compressed: str | None = None, prefix: str = DEFAULT_PREFIX, storage: str = 'mcap',
                             overwrite: bool = False) -> list[Path]:
    """A KITTI Scene Flow folder -> one two-set bag per frame pair, ``<out_dir>/<id>``.

    The frames are unrelated scenes of differing sizes, so each pair gets its own bag (and
    CameraInfo) with stamps 0 and 0.1 s.
    """
    from drisf_ros.eval.kitti import list_frames, load_frame

    with _convert_errors():
        ids = list_frames(root)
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
        with _convert_errors():
            frame = load_frame(root, fid)
        path = out_dir / (fid + ('.bag' if storage == 'ros1' else ''))
        with StereoBagWriter(path, prefix=prefix, compressed=compressed, storage=storage, overwrite=overwrite) as w:
            w.write_set(0, frame.left0, frame.right0, frame.camera)
            w.write_set(sec_to_ns(KITTI_DT), frame.left1, frame.right1, frame.camera)
        paths.append(path)
    return paths
