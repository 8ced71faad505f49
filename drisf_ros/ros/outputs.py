"""Output messages of one processed pair, and diagnostics (message building only, no rclpy).

Every outgoing message is built with ``msg_adapters`` from a ``types`` source
(``msg_adapters.factory.RCLPY_TYPES`` for the node, a rosbags typestore for the replay).
Topics and stamps (docs/conventions.md): dense outputs on the t0 left grid, stamped t0;
object motions, odometry and its ``/tf`` transform stamped t1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from drisf_ros.core import fused
from drisf_ros.core.geometry import MAX_DEPTH
from drisf_ros.core.odometry import OPTICAL_TO_BODY, OdometryState, adjoint_of, rotate_covariance
from drisf_ros.ros.config import Topics
from drisf_ros.viz.colour import disparity_to_colour, flow_to_colour, id_colours, instance_colours, scene_flow_to_colour
from msg_adapters.camera_info import camera_info_msgs_from_stereo
from msg_adapters.disparity import disparity_to_msg
from msg_adapters.factory import RCLPY_TYPES, MsgTypes, is_rosbags_class, new, resolve
from msg_adapters.image import array_to_image
from msg_adapters.motion import marker_array_msg, multi_dof_trajectory_msg, odometry_msg, pose_array_msg
from msg_adapters.objects import STATUS_OK, STATUS_STATIC, ObjectRecord, object_motion_array, status_for_reason
from msg_adapters.pointcloud2 import SCENE_FLOW_DTYPE, create_cloud, scene_flow_points
from msg_adapters.stamps import stamp_to_ns
from msg_adapters.tf import tf_message, transform_stamped

__all__ = ['OK', 'WARN', 'ERROR', 'DisparityRange', 'disparity_range', 'diagnostic_status', 'diagnostic_array', 'object_records',
           'odom_tf_message', 'static_tf_message', 'result_messages']

# diagnostic_msgs/DiagnosticStatus levels.
OK, WARN, ERROR = 0, 1, 2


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
    """Valid pixels (every ``stride``-th row and column) -> scene_flow_points records (cam0).
    By the compiled kernel (core/fused_cloud.c) where it serves; else flat indices, one gather
    per input and core.geometry.backproject's arithmetic in float64 numpy on the kept pixels only
    (a full-resolution cloud every pair). Both give the same records to the bit."""
    cam = result.camera
    records = fused.cloud_records(cam, result.disparity0, result.scene_flow, result.instances, stride,
                                  cam.fxb / MAX_DEPTH, SCENE_FLOW_DTYPE)
    if records is not None:
        return records
    d = result.disparity0[::stride, ::stride]
    sf = result.scene_flow[::stride, ::stride]
    # backproject's own test (finite, depth under MAX_DEPTH) besides the scene flow's; a test per
    # component (isfinite(sf).all(-1) reduces over a short axis at ~20x the cost).
    finite_sf = np.isfinite(sf[..., 0]) & np.isfinite(sf[..., 1]) & np.isfinite(sf[..., 2])
    flat = np.flatnonzero(finite_sf & np.isfinite(d) & (d > 0) & (d > cam.fxb / MAX_DEPTH))
    v, u = np.divmod(flat, d.shape[1])
    xyz = np.empty((flat.size, 3))
    xyz[:, 2] = cam.fxb / d.reshape(-1)[flat].astype(np.float64)
    xyz[:, 0] = (u * float(stride) - cam.cx) * xyz[:, 2] / cam.fx
    xyz[:, 1] = (v * float(stride) - cam.cy) * xyz[:, 2] / cam.fy
    inst = np.clip(result.instances[::stride, ::stride].reshape(-1)[flat], 0, None).astype(np.uint32)
    return scene_flow_points(xyz, sf.reshape(-1, 3)[flat], inst)


def odom_tf_message(pose: Any, odom_frame: str, base_frame: str, stamp_ns: int, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """``/tf``: tf2_msgs/TFMessage with the one transform odom -> base_link (the odometry's pose)."""
    return tf_message([transform_stamped(pose, odom_frame, base_frame, stamp_ns, types=types)], types=types)


def static_tf_message(camera_to_base: Any, base_frame: str, camera_frame: str, stamp_ns: int, *,
                      types: MsgTypes = RCLPY_TYPES) -> Any:
    """``/tf_static``: tf2_msgs/TFMessage with base_link -> the camera frame (the extrinsic X)."""
    return tf_message([transform_stamped(camera_to_base, base_frame, camera_frame, stamp_ns, types=types)], types=types)


def object_records(result: Any, odometry: OdometryState | None, camera_to_base: np.ndarray) -> list[ObjectRecord]:
    """Every object of a SceneFlowResult (failed ones too) in the odom frame, for ObjectMotionArray.

    With O1 the odometry pose (odom -> base_link at t1), X the extrinsic and E the ego motion, the
    camera at t1 is C1 = O1 X and at t0 C0 = C1 E^-1. An object's pose is its t1 centroid C1 c1;
    its world motion C0 (E T_i) C0^-1 (odom points at t0 -> t1) with covariance
    Ad_C1 (Σ_i + Σ_E) Ad_C1^T (its own solve's and the ego motion's); its twist (cam1 axes) is
    rotated into odom axes. Objects without an estimate (their solve failed, or the ego solve
    did: no odometry) get status FAILED or the solver's, identity pose and motion, zero twist
    and no covariance (-1). The reason of an object the ego failure left without a motion is
    'ego_failed'.
    """
    cues = getattr(result, 'cues', None)
    classes = getattr(cues, 'instance_classes', None) or {}
    scores = getattr(cues, 'instance_scores', None) or {}
    ego = getattr(result, 'ego', None)
    world_cam1 = None
    if odometry is not None and ego is not None:
        world_cam1 = np.asarray(odometry.pose, dtype=np.float64) @ np.asarray(camera_to_base, dtype=np.float64)
        world_cam0 = world_cam1 @ np.linalg.inv(np.asarray(ego.motion, dtype=np.float64))
        ad = adjoint_of(world_cam1)
        ego_cov = np.asarray(ego.covariance, dtype=np.float64)
    out = []
    for o in result.objects:
        oid = int(o.instance_id)
        reason = str(o.status.reason)
        extra = {'points': int(o.pixels), 'class_name': str(classes.get(oid, '')), 'score': float(scores.get(oid, float('nan')))}
        if not o.ok or world_cam1 is None:
            if status_for_reason(reason) in (STATUS_OK, STATUS_STATIC):  # its own solve was fine, the ego's was not
                reason = 'ego_failed'
            out.append(ObjectRecord(oid, status_for_reason(reason), reason, False, np.eye(4), **extra))
            continue
        pose = np.eye(4)
        pose[:3, 3] = world_cam1[:3, :3] @ np.asarray(o.centroid, dtype=np.float64) + world_cam1[:3, 3]
        world = world_cam0 @ np.asarray(o.world_motion, dtype=np.float64) @ np.linalg.inv(world_cam0)
        motion_cov = ad @ (np.asarray(o.motion_covariance, dtype=np.float64) + ego_cov) @ ad.T
        motion_cov = (motion_cov + motion_cov.T) / 2
        rot = world_cam1[:3, :3]
        twist = np.concatenate([rot @ np.asarray(o.linear, dtype=np.float64), rot @ np.asarray(o.angular, dtype=np.float64)])
        twist_cov = rotate_covariance(rot, np.asarray(o.twist_covariance, dtype=np.float64))
        out.append(ObjectRecord(oid, status_for_reason(reason), reason, reason != 'static', pose, world, motion_cov, twist, twist_cov,
                                **extra))
    return out


def result_messages(
    result: Any,
    header0: Any,
    header1: Any,
    *,
    stereo: DisparityRange,
    odometry: OdometryState | None,
    odom_header: Any | None = None,
    base_frame: str = 'base_link',
    camera_to_base: np.ndarray | None = None,
    topics: Topics = Topics(),
    status: Any = None,
    with_points: bool = False,
    with_colour: bool = False,
    points_stride: int = 1,
    types: MsgTypes = RCLPY_TYPES,
) -> dict[str, Any]:
    """Every output message of one SceneFlowResult, keyed by topic name (see the module docstring).

    ``header0``: t0 stamp + camera frame (dense outputs); ``header1``: t1 stamp + camera frame
    (objects); ``odom_header``: t1 stamp + odom frame, of the ObjectMotionArray (in odom, see
    :func:`object_records`; ``camera_to_base`` X, default the optical -> body rotation) and of the
    odometry and its ``/tf`` transform (``odometry`` None: neither; no ``odom_header``: no array);
    ``status``: the set's DiagnosticStatus, on ``~/status`` (stamped t1; /diagnostics carries the
    node's own at ~1 Hz, with the latest of these).
    """
    out = _dense_messages(result, header0, stereo, topics, with_points, with_colour, points_stride, types)
    out.update(_object_messages(result, header1, odometry, odom_header, camera_to_base, topics, types))
    if odometry is not None:
        if odom_header is None:
            msg = 'odometry given without an odom_header'
            raise ValueError(msg)
        out.update(_odometry_messages(odometry, odom_header, base_frame, topics, types))
    if status is not None:
        out[topics.name('status')] = diagnostic_array(header1, [status], types=types)
    return out


def _dense_messages(result: Any, header0: Any, stereo: DisparityRange, topics: Topics, with_points: bool,
                    with_colour: bool, points_stride: int, types: MsgTypes) -> dict[str, Any]:
    """The per-pixel outputs at t0: scene flow, disparities, flow, instances, points, camera_info, pictures."""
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
        # (the records hold only pixels with a finite point and scene flow: a dense cloud)
        out[name('points')] = create_cloud(header0, _points(result, points_stride), is_dense=True, types=types)
    # The processed grid's camera (processing_scale < 1 shrinks it), on the dense outputs' stamp.
    out[name('camera_info')] = camera_info_msgs_from_stereo(result.camera, header0, types=types)[0]
    if with_colour:
        # rgb8 pictures any image viewer shows (RViz and Foxglove show no 32FC2/32FC3 or 16UC1 ids).
        out[name('scene_flow_colour')] = array_to_image(scene_flow_to_colour(result.scene_flow), 'rgb8', header0, types=types)
        out[name('flow_colour')] = array_to_image(flow_to_colour(result.flow_rigid), 'rgb8', header0, types=types)
        out[name('instances_colour')] = array_to_image(instance_colours(ids), 'rgb8', header0, types=types)
        # D0 in the devkit's colours on the matcher's whole range (the same colour for the same
        # depth in every set); Foxglove's Image panel cannot show a DisparityImage.
        out[name('disparity_colour')] = array_to_image(disparity_to_colour(result.disparity0, max_disp=stereo.max_disparity),
                                                       'rgb8', header0, types=types)
    return out


def _object_messages(result: Any, header1: Any, odometry: OdometryState | None, odom_header: Any | None,
                     camera_to_base: np.ndarray | None, topics: Topics, types: MsgTypes) -> dict[str, Any]:
    """The solved objects at t1 (camera frame), and their ObjectMotionArray in odom when ``odom_header``."""
    out: dict[str, Any] = {}
    name = topics.name
    good = [o for o in result.objects if o.ok]
    obj_ids = [int(o.instance_id) for o in good]
    centroids = np.array([o.centroid for o in good]).reshape(-1, 3)
    poses = np.tile(np.eye(4), (len(good), 1, 1))
    poses[:, :3, 3] = centroids
    out[name('objects')] = pose_array_msg(header1, poses, types=types)
    world = np.array([o.world_motion for o in good]).reshape(-1, 4, 4)
    twists = np.array([np.concatenate([o.linear, o.angular]) for o in good]).reshape(-1, 6)
    out[name('object_motions')] = multi_dof_trajectory_msg(header1, obj_ids, world, twists, types=types)
    out[name('object_markers')] = marker_array_msg(header1, obj_ids, centroids, twists[:, :3], colours=id_colours(np.array(obj_ids)),
                                                   types=types)
    if odom_header is not None:
        x = OPTICAL_TO_BODY if camera_to_base is None else camera_to_base
        out[name('object_motion_array')] = object_motion_array(odom_header, object_records(result, odometry, x), types=types)
    return out


def _odometry_messages(odometry: OdometryState, odom_header: Any, base_frame: str, topics: Topics,
                       types: MsgTypes) -> dict[str, Any]:
    """The ego odometry and its odom -> base ``/tf`` transform."""
    return {
        topics.name('odom'): odometry_msg(
            odom_header,
            odometry.pose,
            odometry.twist,
            pose_covariance=odometry.pose_covariance,
            twist_covariance=odometry.twist_covariance,
            child_frame_id=base_frame,
            types=types,
        ),
        topics.name('tf'): odom_tf_message(odometry.pose, str(odom_header.frame_id), base_frame,
                                           stamp_to_ns(odom_header.stamp), types=types),
    }
