"""The stereo-set bag writer of ``bags.tools`` (topics, CameraInfo pair, images, ground-truth pose;
the layout is described there)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drisf_ros.core.geometry import StereoCamera
from drisf_ros.bag.writer import BagWriter
from msg_adapters.camera_info import camera_infos_from_stereo
from msg_adapters.factory import new
from msg_adapters.image import array_to_compressed_image, array_to_image
from msg_adapters.motion import pose_msg
from msg_adapters.stamps import make_header

DEFAULT_PREFIX = '/stereo'
GT_POSE_TOPIC = '/ground_truth/camera_pose'
GT_FRAME = 'gt_world'
LEFT_FRAME, RIGHT_FRAME = 'camera', 'camera_right'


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
