"""Messages -> StereoFrame: one synchronised set of Image/CompressedImage + CameraInfo (+ mask).

Messages are read by their fields only, so rclpy messages and rosbags-decoded messages both
work. Every unusable input raises a subclass of :class:`~drisf_ros.ros.errors.InputError`
whose ``kind`` names the case (the counter key): ``encoding``, ``layout`` (step/data length),
``empty``, ``dimensions``, ``non_finite``, ``size_mismatch``, ``camera_info``,
``stamp_mismatch``, ``instances``. Sizes are checked before any pixel buffer is allocated.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np

from drisf_ros.core.geometry import StereoCamera
from drisf_ros.core.stereo_set import StereoFrame
from drisf_ros.cues.base import CueError
from drisf_ros.cues.instances import validate_instance_ids
from drisf_ros.ros.config import MAX_INPUT_PIXELS
from drisf_ros.ros.errors import (
    CameraInfoInputError,
    DimensionError,
    EmptyImageError,
    EncodingError,
    ImageLayoutError,
    InputError,
    InstancesInputError,
    NonFiniteError,
    SizeMismatchError,
    StampMismatchError,
)
from msg_adapters.camera_info import stereo_intrinsics_from_infos
from msg_adapters.errors import (
    AdapterError,
    CameraInfoError,
    CompressedImageError,
    ImageEmptyError,
    ImageEncodingError,
    ImageFormatError,
    ImageSizeError,
    NonFiniteImageError,
)
from msg_adapters.image import MAX_SIDE, check_finite, compressed_to_array, image_to_array
from msg_adapters.stamps import header_stamp_ns, ns_to_sec

__all__ = ['frame_from_messages']


def _stamp_ns(msg: Any, what: str) -> int:
    try:
        return header_stamp_ns(msg)
    except (AdapterError, AttributeError) as err:
        text = f'{what} has no usable header stamp: {err}'
        raise InputError(text) from err


# Adapter error class -> the input case it is (the first match wins; subclasses first).
_IMAGE_ERRORS: tuple[tuple[type[ImageFormatError], type[InputError]], ...] = (
    (ImageSizeError, DimensionError),
    (ImageEmptyError, EmptyImageError),
    (ImageEncodingError, EncodingError),
    (NonFiniteImageError, NonFiniteError),
    (CompressedImageError, EncodingError),  # does not decode
)


def _input_error(err: ImageFormatError, what: str) -> InputError:
    kind = next((case for cls, case in _IMAGE_ERRORS if isinstance(err, cls)), ImageLayoutError)
    return kind(f'{what}: {err}')


def _image(msg: Any, what: str, max_pixels: int) -> np.ndarray:
    """Image or CompressedImage (duck-typed on ``format``) -> array, typed errors."""
    if msg is None:
        text = f'{what} is missing'
        raise InputError(text)
    try:
        if hasattr(msg, 'format'):
            return compressed_to_array(msg, max_pixels=max_pixels)
        array = image_to_array(msg, max_pixels=max_pixels)
        check_finite(array, what)
    except ImageFormatError as err:
        raise _input_error(err, what) from err
    except (AttributeError, TypeError, ValueError) as err:
        text = f'{what}: unusable image fields: {err}'
        raise ImageLayoutError(text) from err
    if array.ndim == 3 and array.shape[2] != 3:
        text = f'{what} has {array.shape[2]} channels ({msg.encoding}); expected mono or a colour (rgb/bgr) encoding'
        raise EncodingError(text)
    return array


def _instances(msg: Any, shape: tuple[int, int], max_pixels: int) -> np.ndarray:
    try:
        ids = image_to_array(msg, max_pixels=max_pixels)
    except ImageFormatError as err:
        text = f'instances image: {err}'
        raise InstancesInputError(text) from err
    if ids.ndim != 2:
        text = f'instances image has encoding {msg.encoding}; expected a one-channel id image (16UC1, 32SC1, mono16, 8UC1)'
        raise InstancesInputError(text)
    if ids.shape != shape:
        text = f'instances image is {ids.shape[1]}x{ids.shape[0]} but the left image is {shape[1]}x{shape[0]}'
        raise SizeMismatchError(text)
    try:
        return validate_instance_ids(np.ascontiguousarray(ids), shape)
    except CueError as err:
        text = f'instances image: {err}'
        raise InstancesInputError(text) from err


def frame_from_messages(
    left: Any,
    right: Any,
    left_info: Any,
    right_info: Any,
    instances: Any = None,
    *,
    max_pixels: int = MAX_INPUT_PIXELS,
    require_equal_stamps: bool = True,
    frame_id: str | None = None,
) -> StereoFrame:
    """One synchronised set of messages -> StereoFrame (stamp = left stamp, s).

    Raises a subclass of :class:`InputError` for every unusable input (see the module docstring);
    sizes are checked before any pixel buffer is allocated.
    """
    if left is None or right is None:
        text = f'stereo set lacks the {"left" if left is None else "right"} image'
        raise InputError(text)
    if left_info is None or right_info is None:
        text = f'stereo set lacks the {"left" if left_info is None else "right"} camera_info'
        raise CameraInfoInputError(text)
    stamp_l = _stamp_ns(left, 'left image')
    stamp_r = _stamp_ns(right, 'right image')
    if require_equal_stamps and stamp_l != stamp_r:
        text = f'left image stamp {ns_to_sec(stamp_l):.9f} s differs from right {ns_to_sec(stamp_r):.9f} s; expected equal (ExactTime)'
        raise StampMismatchError(text)
    try:
        camera = StereoCamera(**asdict(stereo_intrinsics_from_infos(left_info, right_info)))
    except CameraInfoError as err:
        raise CameraInfoInputError(str(err)) from err
    # Header sizes first, so a mismatch costs no decoding.
    if not hasattr(left, 'format') and not hasattr(right, 'format'):
        try:
            sl, sr = (int(left.width), int(left.height)), (int(right.width), int(right.height))
        except (AttributeError, TypeError, ValueError) as err:
            text = f'image header has no usable width/height: {err}'
            raise ImageLayoutError(text) from err
        if sl != sr and all(0 < v <= MAX_SIDE for v in (*sl, *sr)):
            text = f'left image is {sl[0]}x{sl[1]} but right is {sr[0]}x{sr[1]}; expected equal sizes'
            raise SizeMismatchError(text)
    left_arr = _image(left, 'left image', max_pixels)
    right_arr = _image(right, 'right image', max_pixels)
    h, w = left_arr.shape[:2]
    if right_arr.shape[:2] != (h, w):
        text = f'left image is {w}x{h} but right is {right_arr.shape[1]}x{right_arr.shape[0]}; expected equal sizes'
        raise SizeMismatchError(text)
    if left_arr.ndim != right_arr.ndim or left_arr.dtype != right_arr.dtype:
        text = f'left image is {left_arr.dtype} {left_arr.shape} but right is {right_arr.dtype} {right_arr.shape}; expected the same encoding'
        raise EncodingError(text)
    if (camera.width, camera.height) != (w, h):
        text = f'images are {w}x{h} but camera_info describes {camera.width}x{camera.height} (after binning and roi)'
        raise SizeMismatchError(text)
    ids = _instances(instances, (h, w), max_pixels) if instances is not None else None
    fid = str(left.header.frame_id) if frame_id is None else frame_id
    return StereoFrame(left=left_arr, right=right_arr, camera=camera, stamp=ns_to_sec(stamp_l), instances=ids, frame_id=fid)
