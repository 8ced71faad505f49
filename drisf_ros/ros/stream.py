"""The ROS-message-level stream core shared by the node and the replay (no rclpy imports).

Messages are read by duck typing (fields only), so rclpy messages and rosbags-decoded messages
both work; every outgoing message is built with ``msg_adapters`` from a ``types`` source
(``msg_adapters.factory.RCLPY_TYPES`` for the node, a rosbags typestore for the replay).

Public API
----------
Inputs::

    frame_from_messages(left, right, left_info, right_info, instances=None, *,
                        max_pixels=MAX_INPUT_PIXELS, require_equal_stamps=True,
                        frame_id=None) -> StereoFrame

``left``/``right`` are sensor_msgs/Image, or CompressedImage (recognised by a ``format`` field);
``instances`` an optional 16UC1/32SC1/mono16/8UC1 Image of ids on the left image. The frame's
``stamp`` is the left header stamp in seconds and ``frame_id`` the left header frame (unless
given). Every bad input raises a subclass of :class:`InputError` whose ``kind`` names the case
(the counter key): ``encoding``, ``layout`` (step/data length), ``empty``, ``dimensions``,
``non_finite``, ``size_mismatch``, ``camera_info``, ``stamp_mismatch``, ``instances``.

Processing::

    StreamConfig(camera_frame='', odom_frame='odom', base_frame='base_link',
                 camera_to_base=OPTICAL_TO_BODY (4x4, pose of the camera optical frame in
                 base_link), max_gap=1.0, keep_t0_on_ego_failure=True, max_pixels=...,
                 points_stride=1, require_equal_stamps=True)
    Topics(prefix='~', diagnostics='/diagnostics')   .name(key) / .types() / .keys
    processor = StreamProcessor(pipeline, config, *, topics=Topics('/drisf'), types=typestore.types)
    out = processor.process(frame, stamp_ns=header_stamp_ns(left_msg),
                            with_points=True, with_colour=True) -> ProcessOutput
    out.kind        'primed' (first set: becomes t0, no outputs) | 'reset' (pair reset, the
                    set becomes t0, no outputs) | 'processed' | 'failed' (the pipeline
                    raised; the set becomes t0)
    out.reason      reset / failure reason ('' when processed)
    out.messages    {topic name: message} — every output of the pair (see OUTPUTS)
    out.status      diagnostic_msgs/DiagnosticStatus for the set (always built)
    out.result      SceneFlowResult or None; out.odometry OdometryState or None
    out.timings_ms  {'pipeline': ms, 'messages': ms} of a processed pair
    processor.counters   Counter: sets, pairs, resets, reset/<reason>, failed, ego_failed,
                         objects_failed, sets_without_instances, service_resets
    processor.reset()    forget t0 and restart odometry (the ~/reset service)

Lower-level pieces, usable on their own: :class:`PairTracker` (t0/t1 pairing rules),
:class:`OdometryIntegrator` (odom -> base_link from the ego motions), :func:`result_messages`
(every output message of one result), :func:`disparity_range` (the matcher's range for
stereo_msgs/DisparityImage), :func:`diagnostic_status`, :func:`diagnostic_array`.

Conventions (DESIGN.md)
-----------------------
- Pairing: t0 is the last processed set, t1 the newest received; dt from the stamps. A stamp at
  or before t0 (``stamp_backwards`` / ``stamp_repeated``), a gap beyond ``max_gap``
  (``gap``), or a size change (``size_change``) resets the pair: the new set becomes t0.
- Dense outputs (t0 left grid, t0 stamp, camera frame): ``scene_flow`` 32FC3 (NaN invalid),
  ``disparity`` stereo_msgs/DisparityImage of D0, ``disparity_warped`` 32FC1, ``flow`` 32FC2,
  ``instances`` 16UC1 (32SC1 if an id exceeds 65535), ``points`` PointCloud2 (x y z in cam0,
  dx dy dz scene flow, instance; valid pixels only) and ``scene_flow_colour`` rgb8 when asked.
- Motions (t1 stamp): ``objects`` geometry_msgs/PoseArray in the camera frame (cam1) of the
  object centroids at t1, identity orientation; ``object_motions``
  trajectory_msgs/MultiDOFJointTrajectory, joint_names = object ids, one point with
  transforms[i] = T_i^world = E T_i (the object's own motion, expressed in cam0 axes) and
  velocities[i] = its twist about the centroid in cam1 axes; index-aligned with the PoseArray.
  ``object_markers`` visualization_msgs/MarkerArray (ids and velocity arrows). Objects whose
  solve failed are withheld from all three (their ids and reasons are in the status).
- ``odom`` nav_msgs/Odometry, header.frame_id = odom, child_frame_id = base_link, stamp t1:
  pose T_odom_base integrated from the successful ego motions only (base motion
  M = X E X^-1 with X = ``camera_to_base``), pose covariance accumulated and expressed in odom
  axes (position, then rotation), twist and its covariance in base_link. A failed ego solve
  publishes no odometry (never fabricated motion) and, with ``keep_t0_on_ego_failure``, keeps
  t0 so that the next pair spans the failed one and no motion is lost (bounded by ``max_gap``).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from drisf_ros.core.compose import EgoMotion
from drisf_ros.core.geometry import StereoCamera, adjoint, se3_inverse, se3_log
from drisf_ros.cues.base import CueError
from drisf_ros.cues.instances import validate_instance_ids
from drisf_ros.core.stereo_set import StereoFrame
from msg_adapters.camera_info import stereo_camera_from_infos
from msg_adapters.disparity import disparity_to_msg
from msg_adapters.errors import AdapterError, CameraInfoError, ImageFormatError
from msg_adapters.factory import RCLPY_TYPES, MsgTypes, is_rosbags_class, new, resolve
from msg_adapters.image import MAX_SIDE, array_to_image, check_finite, compressed_to_array, image_to_array, supported_encoding
from msg_adapters.motion import marker_array_msg, multi_dof_trajectory_msg, odometry_msg, pose_array_msg
from msg_adapters.pointcloud2 import create_cloud, scene_flow_points
from msg_adapters.stamps import header_stamp_ns, make_header, ns_to_sec, sec_to_ns

__all__ = [
    'MAX_INPUT_PIXELS',
    'OPTICAL_TO_BODY',
    'OUTPUTS',
    'StreamError',
    'InputError',
    'EncodingError',
    'ImageLayoutError',
    'EmptyImageError',
    'DimensionError',
    'NonFiniteError',
    'SizeMismatchError',
    'CameraInfoInputError',
    'StampMismatchError',
    'InstancesInputError',
    'StreamConfig',
    'Topics',
    'frame_from_messages',
    'PairTracker',
    'OdometryState',
    'OdometryIntegrator',
    'DisparityRange',
    'disparity_range',
    'result_messages',
    'diagnostic_status',
    'diagnostic_array',
    'ProcessOutput',
    'StreamProcessor',
]

LOG = logging.getLogger('drisf_ros.ros.stream')

# Largest input accepted by default (16.7 Mpx, e.g. 4096x4096), checked before any allocation.
MAX_INPUT_PIXELS = 1 << 24

# Pose of a REP-103 optical frame (x right, y down, z forward) in a REP-103 body frame
# (x forward, y left, z up): x_body = z_opt, y_body = -x_opt, z_body = -y_opt.
OPTICAL_TO_BODY = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)

# Output key -> (topic suffix, ROS type). Topic names are Topics.name(key).
OUTPUTS: dict[str, tuple[str, str]] = {
    'scene_flow': ('scene_flow', 'sensor_msgs/msg/Image'),
    'scene_flow_colour': ('scene_flow_colour', 'sensor_msgs/msg/Image'),
    'disparity': ('disparity', 'stereo_msgs/msg/DisparityImage'),
    'disparity_warped': ('disparity_warped', 'sensor_msgs/msg/Image'),
    'flow': ('flow', 'sensor_msgs/msg/Image'),
    'instances': ('instances', 'sensor_msgs/msg/Image'),
    'points': ('points', 'sensor_msgs/msg/PointCloud2'),
    'objects': ('objects', 'geometry_msgs/msg/PoseArray'),
    'object_motions': ('objects/motions', 'trajectory_msgs/msg/MultiDOFJointTrajectory'),
    'object_markers': ('objects/markers', 'visualization_msgs/msg/MarkerArray'),
    'odom': ('odom', 'nav_msgs/msg/Odometry'),
    'diagnostics': ('', 'diagnostic_msgs/msg/DiagnosticArray'),
}

# diagnostic_msgs/DiagnosticStatus levels.
OK, WARN, ERROR = 0, 1, 2


# --- errors ------------------------------------------------------------------------------


class StreamError(Exception):
    """Base of the errors raised by the stream core."""


class InputError(StreamError):
    """A stereo set cannot be used; ``kind`` names the case (a counter key)."""

    kind = 'input'


class EncodingError(InputError):
    kind = 'encoding'


class ImageLayoutError(InputError):
    """``step`` shorter than a row, or ``len(data) != step * height``."""

    kind = 'layout'


class EmptyImageError(InputError):
    kind = 'empty'


class DimensionError(InputError):
    """Width or height zero or absurd (checked before anything is allocated)."""

    kind = 'dimensions'


class NonFiniteError(InputError):
    kind = 'non_finite'


class SizeMismatchError(InputError):
    """Left and right (or image and camera_info, or instances) differ in size."""

    kind = 'size_mismatch'


class CameraInfoInputError(InputError):
    """camera_info missing or unusable (zero focal length, right P[0,3] not negative, ...)."""

    kind = 'camera_info'


class StampMismatchError(InputError):
    kind = 'stamp_mismatch'


class InstancesInputError(InputError):
    kind = 'instances'


# --- configuration -----------------------------------------------------------------------


@dataclass(frozen=True)
class StreamConfig:
    """Frames, pairing and output options of the stream (the pipeline has its own config).

    ``camera_frame``: frame_id of the dense outputs and the object motions; '' takes the left
    image header's. ``camera_to_base``: (4, 4) pose of the left camera optical frame in
    ``base_frame`` (X: x_base = X x_cam). ``max_gap``: largest t1 - t0 (s) that still forms a
    pair. ``keep_t0_on_ego_failure``: after a failed ego solve keep t0, so the next pair spans
    the failed set. ``points_stride``: keep every n-th row and column in ``~/points``.
    ``require_equal_stamps``: left and right image stamps must be equal (ExactTime sync).
    """

    camera_frame: str = ''
    odom_frame: str = 'odom'
    base_frame: str = 'base_link'
    camera_to_base: np.ndarray = field(default_factory=lambda: OPTICAL_TO_BODY.copy())
    max_gap: float = 1.0
    keep_t0_on_ego_failure: bool = True
    max_pixels: int = MAX_INPUT_PIXELS
    points_stride: int = 1
    require_equal_stamps: bool = True

    def __post_init__(self) -> None:
        x = np.asarray(self.camera_to_base, dtype=np.float64)
        rot = x[:3, :3] if x.shape == (4, 4) else None
        if rot is None or not np.isfinite(x).all() or np.abs(rot.T @ rot - np.eye(3)).max() > 1e-6 or np.linalg.det(rot) <= 0:
            msg = f'camera_to_base must be a finite rigid (4, 4) transform; got {x.tolist()}'
            raise ValueError(msg)
        if not self.max_gap > 0:
            msg = f'max_gap must be positive (s); got {self.max_gap}'
            raise ValueError(msg)
        if self.points_stride < 1:
            msg = f'points_stride must be >= 1; got {self.points_stride}'
            raise ValueError(msg)
        object.__setattr__(self, 'camera_to_base', x)


@dataclass(frozen=True)
class Topics:
    """Output topic names: ``'<prefix>/<suffix>'`` of OUTPUTS ('~/odom' in the node,
    '/drisf/odom' with prefix '/drisf' in the replay); diagnostics go to ``diagnostics``."""

    prefix: str = '~'
    diagnostics: str = '/diagnostics'

    def name(self, key: str) -> str:
        if key not in OUTPUTS:
            msg = f"unknown output '{key}'; expected one of {sorted(OUTPUTS)}"
            raise KeyError(msg)
        if key == 'diagnostics':
            return self.diagnostics
        return f'{self.prefix.rstrip("/")}/{OUTPUTS[key][0]}'

    @property
    def keys(self) -> list[str]:
        return list(OUTPUTS)

    def types(self) -> dict[str, str]:
        """Topic name -> ROS type name, for every output."""
        return {self.name(k): OUTPUTS[k][1] for k in OUTPUTS}


# --- inputs ------------------------------------------------------------------------------


def _stamp_ns(msg: Any, what: str) -> int:
    try:
        return header_stamp_ns(msg)
    except (AdapterError, AttributeError) as err:
        text = f'{what} has no usable header stamp: {err}'
        raise InputError(text) from err


def _classify_image_error(msg: Any, err: ImageFormatError, what: str, max_pixels: int) -> InputError:
    """Re-read the header fields (cheap) to tell which bad-input case ``err`` was."""
    text = f'{what}: {err}'
    try:
        encoding = str(msg.encoding)
        width, height = int(msg.width), int(msg.height)
        size = len(msg.data)
    except (AttributeError, TypeError, ValueError):
        return ImageLayoutError(text)
    if not supported_encoding(encoding):
        return EncodingError(text)
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE) or width * height > max_pixels:
        return DimensionError(text)
    if size == 0:
        return EmptyImageError(text)
    return ImageLayoutError(text)


def _image(msg: Any, what: str, max_pixels: int) -> np.ndarray:
    """Image or CompressedImage (duck-typed on ``format``) -> array, typed errors."""
    if msg is None:
        text = f'{what} is missing'
        raise InputError(text)
    if hasattr(msg, 'format'):
        try:
            data = msg.data
            if len(data) == 0:
                text = f'{what}: CompressedImage ({msg.format!r}) has empty data'
                raise EmptyImageError(text)
            return compressed_to_array(msg, max_pixels=max_pixels)
        except ImageFormatError as err:
            text = f'{what}: {err}'
            kind = DimensionError if 'out of range' in str(err) or 'exceeds max_pixels' in str(err) else EncodingError
            raise kind(text) from err
    try:
        array = image_to_array(msg, max_pixels=max_pixels)
    except ImageFormatError as err:
        raise _classify_image_error(msg, err, what, max_pixels) from err
    try:
        check_finite(array, what)
    except ImageFormatError as err:
        raise NonFiniteError(str(err)) from err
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
        camera = stereo_camera_from_infos(left_info, right_info)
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


# --- pairing -----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Set:
    frame: StereoFrame
    stamp_ns: int


class PairTracker:
    """t0 = the last processed set, t1 = the newest received one.

    :meth:`check` says whether a new set forms a pair with t0: None when it does, else the
    reason it cannot ('no_t0', 'stamp_repeated', 'stamp_backwards', 'gap', 'size_change').
    """

    def __init__(self, max_gap: float) -> None:
        self.max_gap = float(max_gap)
        self.t0: _Set | None = None

    @property
    def t0_stamp_ns(self) -> int | None:
        return None if self.t0 is None else self.t0.stamp_ns

    def check(self, stamp_ns: int, shape: tuple[int, ...]) -> str | None:
        if self.t0 is None:
            return 'no_t0'
        dt_ns = stamp_ns - self.t0.stamp_ns
        if dt_ns == 0:
            return 'stamp_repeated'
        if dt_ns < 0:
            return 'stamp_backwards'
        if dt_ns > sec_to_ns(self.max_gap):
            return 'gap'
        if tuple(shape) != self.t0.frame.left.shape:
            return 'size_change'
        return None

    def describe(self, reason: str, stamp_ns: int, shape: tuple[int, ...]) -> str:
        """A log line for a reset reason."""
        t0 = self.t0
        if t0 is None:
            return 'no previous set'
        dt = ns_to_sec(stamp_ns - t0.stamp_ns)
        if reason in ('stamp_repeated', 'stamp_backwards'):
            return f'stamp {ns_to_sec(stamp_ns):.9f} s is not after t0 {ns_to_sec(t0.stamp_ns):.9f} s (dt {dt:+.6f} s); pair reset'
        if reason == 'gap':
            return f'{dt:.3f} s since t0 exceeds max_gap {self.max_gap:.3f} s; pair reset'
        if reason == 'size_change':
            return f'image size changed from {t0.frame.left.shape} to {tuple(shape)}; pair reset'
        return reason

    def set_t0(self, frame: StereoFrame, stamp_ns: int) -> None:
        self.t0 = _Set(frame, int(stamp_ns))

    def clear(self) -> None:
        self.t0 = None


# --- odometry ----------------------------------------------------------------------------


@dataclass
class OdometryState:
    """odom -> base_link after one update. ``pose``: (4, 4) T_odom_base; ``pose_covariance``
    (6, 6) in odom axes [x y z rx ry rz]; ``twist`` (6,) [v, w] in base_link (m/s, rad/s) and its
    covariance; ``motion``: (4, 4) base motion of this pair (pose of base1 in base0)."""

    stamp_ns: int
    pose: np.ndarray
    pose_covariance: np.ndarray
    twist: np.ndarray
    twist_covariance: np.ndarray
    motion: np.ndarray


def _adjoint(transform: np.ndarray) -> np.ndarray:
    return adjoint(torch.from_numpy(np.asarray(transform, dtype=np.float64))).numpy()


def _block_rotate(rot: np.ndarray, cov: np.ndarray) -> np.ndarray:
    r6 = np.zeros((6, 6))
    r6[:3, :3] = rot
    r6[3:, 3:] = rot
    out = r6 @ cov @ r6.T
    return (out + out.T) / 2


class OdometryIntegrator:
    """Pose of base_link in odom from successive ego motions (only successful ones).

    With X the pose of the camera in base_link and E the pose of cam1 in cam0, the base moves
    by M = X E X^-1 and the pose becomes P <- P M. Covariances: E's right-tangent covariance
    (cam1) maps to M's as Σ_M = Ad_X Σ_E Ad_X^T; the pose's right-tangent covariance accumulates
    as Σ <- Ad_{M^-1} Σ Ad_{M^-1}^T + Σ_M and is published rotated into odom axes. The twist
    log(M) / dt is the base's constant body velocity over the pair (base_link axes, [v, w]), its
    covariance Σ_M / dt^2.
    """

    def __init__(self, camera_to_base: np.ndarray) -> None:
        self.x = np.asarray(camera_to_base, dtype=np.float64)
        self.x_inv = se3_inverse(torch.from_numpy(self.x)).numpy()
        self.ad_x = _adjoint(self.x)
        self.reset()

    def reset(self) -> None:
        self.pose = np.eye(4)
        self.covariance = np.zeros((6, 6))  # right tangent, base frame
        self.updates = 0

    def update(self, ego: EgoMotion, dt: float, stamp_ns: int) -> OdometryState | None:
        """Integrate one ego motion; None (nothing integrated) when ``ego.ok`` is False."""
        if not ego.ok:
            return None
        if not dt > 0:
            msg = f'odometry needs a positive time step; got {dt} s'
            raise ValueError(msg)
        e = np.asarray(ego.motion, dtype=np.float64)
        m = self.x @ e @ self.x_inv
        cov_m = self.ad_x @ np.asarray(ego.covariance, dtype=np.float64) @ self.ad_x.T
        ad_m_inv = _adjoint(se3_inverse(torch.from_numpy(m)).numpy())
        self.covariance = ad_m_inv @ self.covariance @ ad_m_inv.T + cov_m
        self.covariance = (self.covariance + self.covariance.T) / 2
        self.pose = self.pose @ m
        # Re-orthonormalise the rotation so rounding never builds up over a long run.
        u, _, vt = np.linalg.svd(self.pose[:3, :3])
        self.pose[:3, :3] = u @ vt
        self.updates += 1
        # The constant body twist that carries base0 to base1 in dt (a turning car has no sideslip).
        twist = se3_log(torch.from_numpy(m)).numpy() / dt
        return OdometryState(
            stamp_ns=int(stamp_ns),
            pose=self.pose.copy(),
            pose_covariance=_block_rotate(self.pose[:3, :3], self.covariance),
            twist=twist,
            twist_covariance=cov_m / dt**2,
            motion=m,
        )


# --- output messages ---------------------------------------------------------------------


@dataclass(frozen=True)
class DisparityRange:
    """The matcher's search range and resolution (px), for stereo_msgs/DisparityImage."""

    min_disparity: float
    max_disparity: float
    delta_d: float


def disparity_range(stereo: Any) -> DisparityRange:
    """Range of a stereo provider: [0, max_disparity) corrected px (SGBM, PSM-Net) and its
    ``delta_d`` (SGBM 1/16 px; a regressing network's output is continuous, given as 1/16)."""
    max_d = float(getattr(stereo, 'max_disparity', 192))
    delta = float(getattr(stereo, 'delta_d', 1.0 / 16.0))
    return DisparityRange(0.0, max_d, delta)


def _level_field(types: MsgTypes, level: int) -> Any:
    cls = resolve(types, 'diagnostic_msgs/msg/DiagnosticStatus')
    return int(level) if is_rosbags_class(cls) else bytes([int(level)])


def diagnostic_status(
    name: str, level: int, message: str, values: dict[str, Any], *, hardware_id: str = '', types: MsgTypes = RCLPY_TYPES
) -> Any:
    """diagnostic_msgs/DiagnosticStatus with KeyValue pairs (values turned into strings)."""
    kvs = [new(types, 'diagnostic_msgs/msg/KeyValue', key=str(k), value=_fmt(v)) for k, v in values.items()]
    return new(
        types,
        'diagnostic_msgs/msg/DiagnosticStatus',
        level=_level_field(types, level),
        name=name,
        message=message,
        hardware_id=hardware_id,
        values=kvs,
    )


def diagnostic_array(header: Any, statuses: list[Any], *, types: MsgTypes = RCLPY_TYPES) -> Any:
    return new(types, 'diagnostic_msgs/msg/DiagnosticArray', header=header, status=list(statuses))


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f'{value:.6g}'
    return str(value)


def _points(result: Any, stride: int) -> np.ndarray:
    cam: StereoCamera = result.camera
    d = result.disparity0[::stride, ::stride]
    sf = result.scene_flow[::stride, ::stride]
    ok = np.isfinite(sf).all(-1) & np.isfinite(d) & (d > 0)
    v, u = np.nonzero(ok)
    u = u.astype(np.float64) * stride
    v = v.astype(np.float64) * stride
    z = cam.fxb / d[ok].astype(np.float64)
    xyz = np.stack([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z], axis=-1)
    inst = np.clip(result.instances[::stride, ::stride][ok], 0, None).astype(np.uint32)
    return scene_flow_points(xyz, sf[ok].astype(np.float64), inst)


def result_messages(
    result: Any,
    header0: Any,
    header1: Any,
    *,
    stereo: DisparityRange,
    odometry: OdometryState | None,
    odom_header: Any | None = None,
    base_frame: str = 'base_link',
    topics: Topics = Topics(),
    status: Any = None,
    with_points: bool = False,
    with_colour: bool = False,
    points_stride: int = 1,
    types: MsgTypes = RCLPY_TYPES,
) -> dict[str, Any]:
    """Every output message of one SceneFlowResult, keyed by topic name (see the module docstring).

    ``header0``: t0 stamp + camera frame (dense outputs); ``header1``: t1 stamp + camera frame
    (objects); ``odom_header``: t1 stamp + odom frame (``odometry`` None: no odometry message);
    ``status``: a DiagnosticStatus to publish on ``topics.diagnostics`` (stamped t1).
    """
    out: dict[str, Any] = {}
    name = topics.name
    out[name('scene_flow')] = array_to_image(result.scene_flow, '32FC3', header0, types=types)
    out[name('disparity')] = disparity_to_msg(
        result.disparity0,
        header0,
        result.camera,
        min_disparity=stereo.min_disparity,
        max_disparity=stereo.max_disparity,
        delta_d=stereo.delta_d,
        types=types,
    )
    out[name('disparity_warped')] = array_to_image(result.disparity_warp, '32FC1', header0, types=types)
    out[name('flow')] = array_to_image(result.flow_rigid, '32FC2', header0, types=types)
    ids = np.clip(result.instances, 0, None)
    out[name('instances')] = array_to_image(ids, '16UC1' if ids.max(initial=0) <= 65535 else '32SC1', header0, types=types)
    if with_points:
        out[name('points')] = create_cloud(header0, _points(result, points_stride), types=types)
    if with_colour:
        from drisf_ros.eval.colour import scene_flow_to_colour

        out[name('scene_flow_colour')] = array_to_image(scene_flow_to_colour(result.scene_flow), 'rgb8', header0, types=types)

    good = [o for o in result.objects if o.ok]
    obj_ids = [int(o.instance_id) for o in good]
    centroids = np.array([o.centroid for o in good]).reshape(-1, 3)
    poses = np.tile(np.eye(4), (len(good), 1, 1))
    poses[:, :3, 3] = centroids
    out[name('objects')] = pose_array_msg(header1, poses, types=types)
    world = np.array([o.world_motion for o in good]).reshape(-1, 4, 4)
    twists = np.array([np.concatenate([o.linear, o.angular]) for o in good]).reshape(-1, 6)
    out[name('object_motions')] = multi_dof_trajectory_msg(header1, obj_ids, world, twists, types=types)
    out[name('object_markers')] = marker_array_msg(header1, obj_ids, centroids, twists[:, :3], types=types)
    if odometry is not None:
        if odom_header is None:
            msg = 'odometry given without an odom_header'
            raise ValueError(msg)
        out[name('odom')] = odometry_msg(
            odom_header,
            odometry.pose,
            odometry.twist,
            pose_covariance=odometry.pose_covariance,
            twist_covariance=odometry.twist_covariance,
            child_frame_id=base_frame,
            types=types,
        )
    if status is not None:
        out[name('diagnostics')] = diagnostic_array(header1, [status], types=types)
    return out


# --- the processor -----------------------------------------------------------------------


@dataclass
class ProcessOutput:
    """What one set produced (see the module docstring)."""

    kind: str
    messages: dict[str, Any]
    status: Any
    reason: str = ''
    result: Any = None
    odometry: OdometryState | None = None
    stamp0_ns: int | None = None
    stamp1_ns: int = 0
    timings_ms: dict[str, float] = field(default_factory=dict)


STATUS_NAME = 'drisf_ros: scene flow pair'


class StreamProcessor:
    """SceneFlowPipeline + pairing + odometry + output messages, for a stream of stereo sets.

    ``pipeline``: a SceneFlowPipeline (or anything with ``step(f0, f1)``, ``reset()``,
    ``providers`` and ``stereo``). Not thread-safe: call it from one thread.
    """

    def __init__(
        self,
        pipeline: Any,
        config: StreamConfig | None = None,
        *,
        topics: Topics | None = None,
        types: MsgTypes = RCLPY_TYPES,
        logger: logging.Logger | None = None,
    ) -> None:
        self.pipeline = pipeline
        self.config = config or StreamConfig()
        self.topics = topics or Topics()
        self.types = types
        self.log = logger or LOG
        self.pairing = PairTracker(self.config.max_gap)
        self.odometry = OdometryIntegrator(self.config.camera_to_base)
        self.counters: Counter[str] = Counter()
        self.last_output: ProcessOutput | None = None

    @property
    def t0_stamp_ns(self) -> int | None:
        return self.pairing.t0_stamp_ns

    def configure(self, config: StreamConfig) -> None:
        """Swap the stream options (frames, max_gap, ...); a new extrinsic restarts odometry."""
        changed_x = not np.array_equal(config.camera_to_base, self.config.camera_to_base)
        self.config = config
        self.pairing.max_gap = float(config.max_gap)
        if changed_x:
            self.odometry = OdometryIntegrator(config.camera_to_base)

    def reset(self) -> None:
        """Forget t0 and restart odometry at the identity (the ``~/reset`` service)."""
        self.pairing.clear()
        self.odometry.reset()
        self.pipeline.reset()
        self.counters['service_resets'] += 1

    def _headers(self, frame: StereoFrame, stamp0: int, stamp1: int) -> tuple[Any, Any, Any]:
        cam = self.config.camera_frame or frame.frame_id
        t = self.types
        return (
            make_header(stamp0, cam, types=t),
            make_header(stamp1, cam, types=t),
            make_header(stamp1, self.config.odom_frame, types=t),
        )

    def _status(self, level: int, message: str, values: dict[str, Any]) -> Any:
        return diagnostic_status(STATUS_NAME, level, message, values, types=self.types)

    def process(
        self, frame: StereoFrame, *, stamp_ns: int | None = None, with_points: bool = False, with_colour: bool = False
    ) -> ProcessOutput:
        """Pair ``frame`` (t1) with t0 and build every output; ``stamp_ns`` defaults to frame.stamp."""
        stamp1 = sec_to_ns(frame.stamp) if stamp_ns is None else int(stamp_ns)
        self.counters['sets'] += 1
        reason = self.pairing.check(stamp1, frame.left.shape)
        if reason is not None:
            return self._restart(frame, stamp1, reason)
        t0 = self.pairing.t0
        assert t0 is not None
        frame0 = t0.frame
        if getattr(getattr(self.pipeline, 'instance_provider', None), 'name', '') == 'external' and frame0.instances is None:
            # "Processed without it": no external mask means no objects, all background.
            frame0 = replace(frame0, instances=np.zeros(frame0.left.shape[:2], dtype=np.int32))
            self.counters['sets_without_instances'] += 1
        start = time.perf_counter()
        try:
            result = self.pipeline.step(frame0, frame)
        except (CueError, ValueError, RuntimeError) as err:
            self.counters['failed'] += 1
            text = f'processing the pair {ns_to_sec(t0.stamp_ns):.6f} -> {ns_to_sec(stamp1):.6f} s failed: {err}'
            self.log.warning(text)
            self.pairing.set_t0(frame, stamp1)
            status = self._status(ERROR, text, {'stamp1': ns_to_sec(stamp1)})
            return self._done(ProcessOutput('failed', {}, status, text, stamp0_ns=t0.stamp_ns, stamp1_ns=stamp1))
        self.counters['pairs'] += 1
        dt = ns_to_sec(stamp1 - t0.stamp_ns)
        odom = self.odometry.update(result.ego, dt, stamp1)
        failed_objects = [o for o in result.objects if not o.ok]
        self.counters['objects_failed'] += len(failed_objects)
        values: dict[str, Any] = {
            'stamp0': ns_to_sec(t0.stamp_ns),
            'stamp1': ns_to_sec(stamp1),
            'dt': dt,
            'ego_ok': result.ego.ok,
            'ego_reason': result.ego.status.reason,
            'ego_iterations': result.ego.status.iterations,
            'objects_ok': ' '.join(str(o.instance_id) for o in result.objects if o.ok),
            'objects_failed': ' '.join(f'{o.instance_id}:{o.status.reason}' for o in failed_objects),
            'valid_fraction': float(np.mean(result.valid)) if result.valid.size else 0.0,
            **{f'provider.{k}': v for k, v in result.providers.items()},
            **{f'time_ms.{k}': float(v) for k, v in result.timings_ms.items()},
        }
        if result.ego.ok:
            level, message = (WARN, f'{len(failed_objects)} object solve(s) failed') if failed_objects else (OK, 'ok')
            self.pairing.set_t0(frame, stamp1)
        else:
            self.counters['ego_failed'] += 1
            keep = self.config.keep_t0_on_ego_failure
            level = WARN
            message = (
                f'ego motion solve failed ({result.ego.status.reason}); odometry withheld'
                + ('; t0 kept for the next pair' if keep else '')
            )
            if not keep:
                self.pairing.set_t0(frame, stamp1)
        status = self._status(level, message, values)
        header0, header1, odom_header = self._headers(frame, t0.stamp_ns, stamp1)
        built = time.perf_counter()
        messages = result_messages(
            result,
            header0,
            header1,
            stereo=disparity_range(self.pipeline.stereo),
            odometry=odom,
            odom_header=odom_header,
            base_frame=self.config.base_frame,
            topics=self.topics,
            status=status,
            with_points=with_points,
            with_colour=with_colour,
            points_stride=self.config.points_stride,
            types=self.types,
        )
        timings = {'pipeline': (built - start) * 1e3, 'messages': (time.perf_counter() - built) * 1e3}
        out = ProcessOutput('processed', messages, status, '', result, odom, t0.stamp_ns, stamp1, timings)
        return self._done(out)

    def _restart(self, frame: StereoFrame, stamp1: int, reason: str) -> ProcessOutput:
        if reason == 'no_t0':
            self.pairing.set_t0(frame, stamp1)
            status = self._status(OK, 'first set: waiting for the next one to form a pair', {'stamp1': ns_to_sec(stamp1)})
            return self._done(ProcessOutput('primed', {}, status, 'no_t0', stamp1_ns=stamp1))
        text = self.pairing.describe(reason, stamp1, frame.left.shape)
        self.log.warning(text)
        self.counters['resets'] += 1
        self.counters[f'reset/{reason}'] += 1
        stamp0 = self.pairing.t0_stamp_ns
        self.pairing.set_t0(frame, stamp1)
        self.pipeline.reset()
        status = self._status(WARN, text, {'reason': reason, 'stamp1': ns_to_sec(stamp1)})
        return self._done(ProcessOutput('reset', {}, status, reason, stamp0_ns=stamp0, stamp1_ns=stamp1))

    def _done(self, out: ProcessOutput) -> ProcessOutput:
        self.last_output = out
        return out
