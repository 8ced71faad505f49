"""stereo_msgs/DisparityImage for D0 <-> numpy.

Conventions (DESIGN.md, "DisparityImage"): ``f`` = fx and ``T`` = baseline of the rig, so depth
Z = f·T / d holds for the published d; d is the offset-corrected disparity
(x_l - x_r - doffs) used throughout the package. ``image`` is 32FC1 on the t0 left grid with
the same header as the outer message. Invalid pixels (NaN/inf, masked out, or below
``min_disparity``) are written as ``min_disparity - 1``, below the valid range, as
stereo_image_proc does. D_warp is not a DisparityImage (publish it with ``array_to_image``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from msg_adapters.camera_info import StereoModel
from msg_adapters.errors import DisparityImageError, ImageFormatError
from msg_adapters.factory import RCLPY_TYPES, MsgTypes, new
from msg_adapters.image import MAX_PIXELS, array_to_image, image_to_array

__all__ = ['INVALID_BELOW', 'Disparity', 'disparity_to_msg', 'disparity_from_msg']

# Invalid pixels are written this far below min_disparity (px).
INVALID_BELOW = 1.0


class Disparity(NamedTuple):
    """A DisparityImage read back. ``image``: (H, W) float32 as sent; ``valid``: (H, W) bool."""

    image: np.ndarray
    valid: np.ndarray
    f: float
    t: float
    min_disparity: float
    max_disparity: float
    delta_d: float
    valid_window: tuple[int, int, int, int]  # x_offset, y_offset, width, height
    header: Any


def disparity_to_msg(
    disparity: np.ndarray,
    header: Any,
    camera: StereoModel,
    *,
    min_disparity: float,
    max_disparity: float,
    delta_d: float,
    valid: np.ndarray | None = None,
    valid_window: tuple[int, int, int, int] | None = None,
    types: MsgTypes = RCLPY_TYPES,
) -> Any:
    """(H, W) disparity D0 (px) -> stereo_msgs/DisparityImage with f = fx, T = baseline.

    ``min_disparity``/``max_disparity``/``delta_d``: the matcher's search range and resolution
    (px). ``valid``: optional (H, W) bool mask. ``valid_window``: (x, y, width, height) of the
    region the matcher can fill; the whole image when None.
    """
    d = np.asarray(disparity)
    if d.ndim != 2:
        msg = f'disparity must be an (H, W) array; got shape {d.shape}'
        raise DisparityImageError(msg)
    height, width = d.shape
    if (width, height) != (camera.width, camera.height):
        msg = f'disparity is {width}x{height} but the camera model is {camera.width}x{camera.height}'
        raise DisparityImageError(msg)
    if not (np.isfinite(min_disparity) and np.isfinite(max_disparity) and min_disparity < max_disparity):
        msg = f'disparity range must satisfy min < max (finite); got min={min_disparity}, max={max_disparity}'
        raise DisparityImageError(msg)
    if not delta_d > 0:
        msg = f'delta_d (disparity resolution) must be positive; got {delta_d}'
        raise DisparityImageError(msg)
    if valid is not None and np.shape(valid) != d.shape:
        msg = f'valid mask has shape {np.shape(valid)}; expected {d.shape}'
        raise DisparityImageError(msg)
    x, y, w, h = valid_window if valid_window is not None else (0, 0, width, height)
    if x < 0 or y < 0 or w <= 0 or h <= 0 or x + w > width or y + h > height:
        msg = f'valid_window (x={x}, y={y}, w={w}, h={h}) does not fit in the {width}x{height} image'
        raise DisparityImageError(msg)

    out = d.astype(np.float32, copy=True)
    invalid = ~np.isfinite(out) | (out < min_disparity)
    if valid is not None:
        invalid |= ~np.asarray(valid, dtype=bool)
    out[invalid] = np.float32(min_disparity - INVALID_BELOW)
    image = array_to_image(out, '32FC1', header, types=types)
    window = new(
        types, 'sensor_msgs/msg/RegionOfInterest', x_offset=int(x), y_offset=int(y), height=int(h), width=int(w), do_rectify=False
    )
    return new(
        types,
        'stereo_msgs/msg/DisparityImage',
        header=header,
        image=image,
        f=float(camera.fx),
        t=float(camera.baseline),
        valid_window=window,
        min_disparity=float(min_disparity),
        max_disparity=float(max_disparity),
        delta_d=float(delta_d),
    )


def disparity_from_msg(msg: Any, *, max_pixels: int = MAX_PIXELS) -> Disparity:
    """stereo_msgs/DisparityImage -> :class:`Disparity` (valid = finite and >= min_disparity)."""
    encoding = str(msg.image.encoding)
    if encoding != '32FC1':
        msg_ = f'DisparityImage image encoding is {encoding!r}; expected 32FC1'
        raise DisparityImageError(msg_)
    try:
        image = image_to_array(msg.image, max_pixels=max_pixels)
    except ImageFormatError as err:
        msg_ = f'DisparityImage image is malformed: {err}'
        raise DisparityImageError(msg_) from err
    min_d = float(msg.min_disparity)
    window = msg.valid_window
    return Disparity(
        image=image,
        valid=np.isfinite(image) & (image >= min_d),
        f=float(msg.f),
        t=float(msg.t if hasattr(msg, 't') else msg.T),  # ROS 2 't', ROS 1 'T'
        min_disparity=min_d,
        max_disparity=float(msg.max_disparity),
        delta_d=float(msg.delta_d),
        valid_window=(int(window.x_offset), int(window.y_offset), int(window.width), int(window.height)),
        header=msg.header,
    )
