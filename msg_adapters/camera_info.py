"""sensor_msgs/CameraInfo pair <-> plain rectified stereo intrinsics (:class:`StereoIntrinsics`).

The adapter converts only: it returns a :class:`StereoIntrinsics` and accepts any object with
the same read-only fields (:class:`StereoModel`, which ``drisf_ros.core.geometry.StereoCamera``
satisfies), so this package imports nothing from ``drisf_ros``; the callers build their camera
model from the fields (``StereoCamera(**dataclasses.asdict(intrinsics))``).

The images are rectified, so only the projection matrix P (3x4, row-major) is used:
fx = P[0], fy = P[5], cx = P[2], cy = P[6], Tx = P[3] = -fx * (position of the camera
along x in the left frame). Like image_geometry, ``binning_x``/``binning_y`` (0 or 1 = none)
divide fx, cx, Tx (fy, cy) and the image size, and a non-zero ``roi`` shifts the principal
point by its offset and gives the image size before binning. Both the ROS 2 lower-case field
names (``p``, ``k``) and the ROS 1 ones (``P``, ``K``) are read.

Baseline B = (P_left[0,3] - P_right[0,3]) / fx (metres, positive), so it is right for ROS
infos (left Tx = 0, right Tx = -fx*B) and for KITTI's P_rect_02/P_rect_03, whose Tx are both
non-zero. ``doffs = cx_left - cx_right`` (the offset-corrected disparity is x_l - x_r - doffs).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from msg_adapters.errors import CameraInfoError
from msg_adapters.factory import RCLPY_TYPES, MsgTypes, new

__all__ = [
    'Intrinsics',
    'StereoIntrinsics',
    'StereoModel',
    'intrinsics_from_info',
    'stereo_intrinsics_from_infos',
    'camera_infos_from_stereo',
    'camera_info_msgs_from_stereo',
]

# Relative fx/fy and absolute cy (px) differences tolerated between the two rectified cameras.
_FOCAL_RTOL = 1e-3
_CY_ATOL = 0.5


@dataclass(frozen=True)
class Intrinsics:
    """One camera's rectified intrinsics in the pixels of the published (binned, cropped) image."""

    fx: float
    fy: float
    cx: float
    cy: float
    tx: float  # P[0,3] after binning: -fx * x-position of this camera in the reference frame
    width: int
    height: int


@dataclass(frozen=True)
class StereoIntrinsics:
    """A rectified stereo pair read from two CameraInfo, left camera as reference.

    The fields (and their meaning) are those of ``drisf_ros.core.geometry.StereoCamera``:
    ``baseline`` (m, positive), ``doffs = cx_left - cx_right`` (px).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    width: int
    height: int
    doffs: float = 0.0


class StereoModel(Protocol):
    """What the writers read of a stereo rig: StereoIntrinsics, or any camera with these fields."""

    @property
    def fx(self) -> float: ...
    @property
    def fy(self) -> float: ...
    @property
    def cx(self) -> float: ...
    @property
    def cy(self) -> float: ...
    @property
    def baseline(self) -> float: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def doffs(self) -> float: ...


def _field(msg: Any, *names: str) -> Any:
    for name in names:
        if hasattr(msg, name):
            return getattr(msg, name)
    msg_ = f'camera_info has none of the fields {names}; got a {type(msg).__name__}'
    raise CameraInfoError(msg_)


def intrinsics_from_info(info: Any, *, name: str = 'camera_info') -> Intrinsics:
    """Read P, size, binning and roi of one CameraInfo; ``name`` prefixes error messages."""
    try:
        p = np.asarray(_field(info, 'p', 'P'), dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        msg = f'{name} P is not numeric: {err}'
        raise CameraInfoError(msg) from err
    if p.size != 12:
        msg = f'{name} P has {p.size} values; expected 12 (3x4 row-major)'
        raise CameraInfoError(msg)
    if not np.isfinite(p).all():
        msg = f'{name} P holds NaN or inf: {p.tolist()}'
        raise CameraInfoError(msg)
    if not (p[0] > 0 and p[5] > 0):
        msg = (
            f'{name} P has focal lengths P[0,0]={p[0]}, P[1,1]={p[5]}; expected both positive '
            '(an all-zero P means the camera is not calibrated)'
        )
        raise CameraInfoError(msg)
    full_w, full_h = int(_field(info, 'width')), int(_field(info, 'height'))
    if full_w <= 0 or full_h <= 0:
        msg = f'{name} image size is {full_w}x{full_h}; expected positive width and height'
        raise CameraInfoError(msg)
    # Binning 0 and 1 both mean none.
    bx = max(1, int(getattr(info, 'binning_x', 0)))
    by = max(1, int(getattr(info, 'binning_y', 0)))
    roi = getattr(info, 'roi', None)
    x_off = int(getattr(roi, 'x_offset', 0)) if roi is not None else 0
    y_off = int(getattr(roi, 'y_offset', 0)) if roi is not None else 0
    roi_w = int(getattr(roi, 'width', 0)) if roi is not None else 0
    roi_h = int(getattr(roi, 'height', 0)) if roi is not None else 0
    # A zero roi width/height means the full image (image_geometry's rule).
    roi_w = roi_w or full_w - x_off
    roi_h = roi_h or full_h - y_off
    if x_off < 0 or y_off < 0 or x_off + roi_w > full_w or y_off + roi_h > full_h or roi_w <= 0 or roi_h <= 0:
        msg = (
            f'{name} roi (x_offset={x_off}, y_offset={y_off}, width={roi_w}, height={roi_h}) '
            f'does not fit in the {full_w}x{full_h} image'
        )
        raise CameraInfoError(msg)
    width, height = roi_w // bx, roi_h // by
    if width <= 0 or height <= 0:
        msg = f'{name} roi {roi_w}x{roi_h} with binning {bx}x{by} leaves a {width}x{height} image'
        raise CameraInfoError(msg)
    return Intrinsics(
        fx=float(p[0] / bx),
        fy=float(p[5] / by),
        cx=float((p[2] - x_off) / bx),
        cy=float((p[6] - y_off) / by),
        tx=float(p[3] / bx),
        width=width,
        height=height,
    )


def stereo_intrinsics_from_infos(left_info: Any, right_info: Any) -> StereoIntrinsics:
    """Rectified left/right CameraInfo -> StereoIntrinsics in the published image's pixels.

    Raises CameraInfoError when a focal length is missing or zero, the right Tx has the wrong
    sign, the two images differ in size, or the pair is not rectified (fx, fy, cy differ).
    """
    left = intrinsics_from_info(left_info, name='left camera_info')
    right = intrinsics_from_info(right_info, name='right camera_info')
    if (left.width, left.height) != (right.width, right.height):
        msg = (
            f'left camera_info describes a {left.width}x{left.height} image but right '
            f'{right.width}x{right.height}; expected equal sizes (after binning and roi)'
        )
        raise CameraInfoError(msg)
    if abs(left.fx - right.fx) > _FOCAL_RTOL * left.fx or abs(left.fy - right.fy) > _FOCAL_RTOL * left.fy:
        msg = (
            f'left and right focal lengths differ (fx {left.fx} vs {right.fx}, fy {left.fy} vs {right.fy}); '
            'expected a rectified pair with equal P[0,0] and P[1,1]'
        )
        raise CameraInfoError(msg)
    if abs(left.cy - right.cy) > _CY_ATOL:
        msg = f'left and right cy differ ({left.cy} vs {right.cy} px); expected a rectified pair (equal P[1,2])'
        raise CameraInfoError(msg)
    raw_right_tx = float(np.asarray(_field(right_info, 'p', 'P'), dtype=np.float64).reshape(-1)[3])
    if left.tx == 0.0 and not right.tx < 0.0:
        msg = f'right camera_info P[0,3] must be negative (-fx*baseline); got {raw_right_tx}'
        raise CameraInfoError(msg)
    baseline = (left.tx - right.tx) / left.fx
    if not baseline > 0.0:
        msg = (
            f'baseline (P_left[0,3] - P_right[0,3]) / fx = {baseline} m; expected a positive value '
            f'(left Tx {left.tx}, right Tx {right.tx}: are left and right swapped?)'
        )
        raise CameraInfoError(msg)
    return StereoIntrinsics(
        fx=left.fx,
        fy=left.fy,
        cx=left.cx,
        cy=left.cy,
        baseline=baseline,
        width=left.width,
        height=left.height,
        doffs=left.cx - right.cx,
    )


def camera_infos_from_stereo(camera: StereoModel) -> tuple[dict[str, Any], dict[str, Any]]:
    """Stereo rig -> (left, right) CameraInfo fields (header and roi excluded).

    Keys: height, width, distortion_model ('plumb_bob'), d (5 zeros), k (9), r (9, identity),
    p (12), binning_x, binning_y (0). Left Tx = 0, right Tx = -fx*B, right cx = cx - doffs.
    """
    out = []
    for cx, tx in ((camera.cx, 0.0), (camera.cx - camera.doffs, -camera.fx * camera.baseline)):
        k = np.array([camera.fx, 0.0, cx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 1.0])
        p = np.array([camera.fx, 0.0, cx, tx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
        out.append(
            {
                'height': int(camera.height),
                'width': int(camera.width),
                'distortion_model': 'plumb_bob',
                'd': np.zeros(5),
                'k': k,
                'r': np.eye(3).reshape(-1),
                'p': p,
                'binning_x': 0,
                'binning_y': 0,
            }
        )
    return out[0], out[1]


def camera_info_msgs_from_stereo(
    camera: StereoModel, left_header: Any, right_header: Any | None = None, *, types: MsgTypes = RCLPY_TYPES
) -> tuple[Any, Any]:
    """Stereo rig -> (left, right) sensor_msgs/CameraInfo of ``types`` (right header defaults to left's)."""
    left_fields, right_fields = camera_infos_from_stereo(camera)
    msgs = []
    for fields, header in ((left_fields, left_header), (right_fields, right_header or left_header)):
        roi = new(types, 'sensor_msgs/msg/RegionOfInterest', x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        msgs.append(new(types, 'sensor_msgs/msg/CameraInfo', header=header, roi=roi, **fields))
    return msgs[0], msgs[1]
