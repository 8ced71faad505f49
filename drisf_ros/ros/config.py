"""Stream options (frames, pairing, output) and the output topics, shared by node and replay."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drisf_ros.core.odometry import OPTICAL_TO_BODY

__all__ = ['ABSOLUTE_OUTPUTS', 'COLOUR_OUTPUTS', 'MAX_INPUT_PIXELS', 'OPTICAL_TO_BODY', 'OUTPUTS', 'StreamConfig', 'Topics']

# Largest input accepted by default (16.7 Mpx, e.g. 4096x4096), checked before any allocation.
MAX_INPUT_PIXELS = 1 << 24

# Output key -> (topic suffix, ROS type). Topic names are Topics.name(key).
OUTPUTS: dict[str, tuple[str, str]] = {
    'scene_flow': ('scene_flow', 'sensor_msgs/msg/Image'),
    'scene_flow_colour': ('scene_flow_colour', 'sensor_msgs/msg/Image'),
    'flow_colour': ('flow_colour', 'sensor_msgs/msg/Image'),
    'instances_colour': ('instances_colour', 'sensor_msgs/msg/Image'),
    'disparity_colour': ('disparity_colour', 'sensor_msgs/msg/Image'),
    'camera_info': ('camera_info', 'sensor_msgs/msg/CameraInfo'),
    'disparity': ('disparity', 'stereo_msgs/msg/DisparityImage'),
    'disparity_warped': ('disparity_warped', 'sensor_msgs/msg/Image'),
    'flow': ('flow', 'sensor_msgs/msg/Image'),
    'instances': ('instances', 'sensor_msgs/msg/Image'),
    'points': ('points', 'sensor_msgs/msg/PointCloud2'),
    'objects': ('objects', 'geometry_msgs/msg/PoseArray'),
    'object_motions': ('objects/motions', 'trajectory_msgs/msg/MultiDOFJointTrajectory'),
    'object_markers': ('objects/markers', 'visualization_msgs/msg/MarkerArray'),
    'object_motion_array': ('objects/motion_array', 'drisf_msgs/msg/ObjectMotionArray'),
    'odom': ('odom', 'nav_msgs/msg/Odometry'),
    'status': ('status', 'diagnostic_msgs/msg/DiagnosticArray'),
    'diagnostics': ('', 'diagnostic_msgs/msg/DiagnosticArray'),
    'tf': ('', 'tf2_msgs/msg/TFMessage'),
    'tf_static': ('', 'tf2_msgs/msg/TFMessage'),
}
# The rgb8 pictures: built only while watched (node), written unless --no-colour (replay).
COLOUR_OUTPUTS = ('scene_flow_colour', 'flow_colour', 'instances_colour', 'disparity_colour')
# Outputs on absolute topics, named by the Topics field of the same name (not under the prefix).
ABSOLUTE_OUTPUTS = ('diagnostics', 'tf', 'tf_static')


@dataclass(frozen=True)
class StreamConfig:
    """Frames, pairing and output options of the stream (the pipeline has its own config).

    ``camera_frame``: frame_id of the dense outputs and the object motions; '' takes the left
    image header's. ``camera_to_base``: (4, 4) pose of the left camera optical frame in
    ``base_frame`` (X: x_base = X x_cam). ``max_gap``: largest stamp gap (s) between consecutive
    input sets (judged by the InputAssembler; without input segments, between t0 and t1).
    ``keep_t0_on_ego_failure``: after a failed ego solve keep t0 once, so the next pair spans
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
    '/drisf/odom' with prefix '/drisf' in the replay); diagnostics and the transforms go to
    ``diagnostics``, ``tf`` and ``tf_static`` (ABSOLUTE_OUTPUTS)."""

    prefix: str = '~'
    diagnostics: str = '/diagnostics'
    tf: str = '/tf'
    tf_static: str = '/tf_static'

    def name(self, key: str) -> str:
        if key not in OUTPUTS:
            msg = f"unknown output '{key}'; expected one of {sorted(OUTPUTS)}"
            raise KeyError(msg)
        if key in ABSOLUTE_OUTPUTS:
            return str(getattr(self, key))
        return f'{self.prefix.rstrip("/")}/{OUTPUTS[key][0]}'

    @property
    def keys(self) -> list[str]:
        return list(OUTPUTS)

    def types(self) -> dict[str, str]:
        """Topic name -> ROS type name, for every output."""
        return {self.name(k): OUTPUTS[k][1] for k in OUTPUTS}
