"""Motion messages (Pose, Twist, Odometry, PoseArray, MultiDOFJointTrajectory, markers),
time stamps and the message factory, with rclpy and rosbags message classes."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from rosbags.typesys import Stores, get_typestore

from drisf_ros.core.geometry import se3_exp
from msg_adapters.errors import MessageTypeError, MotionError, StampError
from msg_adapters.factory import RCLPY_TYPES, new
from msg_adapters.motion import (
    covariance_from_msg,
    marker_array_msg,
    matrix_from_pose,
    multi_dof_trajectory_msg,
    odometry_msg,
    pose_array_msg,
    pose_msg,
    read_multi_dof_trajectory,
    read_odometry,
    read_pose_array,
    transform_msg,
    twist_from_msg,
    twist_msg,
)
from msg_adapters.stamps import (
    header_stamp_ns,
    make_header,
    make_stamp,
    ns_to_sec,
    ns_to_stamp_fields,
    sec_to_ns,
    stamp_to_ns,
    stamp_to_sec,
)

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
BACKENDS = {'rclpy': RCLPY_TYPES, 'rosbags': TYPESTORE.types}


def random_transforms(n: int, seed: int = 0) -> np.ndarray:
    gen = torch.Generator().manual_seed(seed)
    xi = torch.randn(n, 6, generator=gen, dtype=torch.float64) * torch.tensor([2.0, 2.0, 2.0, 0.8, 0.8, 0.8], dtype=torch.float64)
    return se3_exp(xi).numpy()


def cdr_round_trip(msg):
    return TYPESTORE.deserialize_cdr(TYPESTORE.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)


@pytest.mark.parametrize('backend', BACKENDS)
def test_pose_and_transform_round_trip(backend: str) -> None:
    types = BACKENDS[backend]
    for t in random_transforms(4):
        np.testing.assert_allclose(matrix_from_pose(pose_msg(t, types=types)), t, atol=1e-12)
    # 90 degrees about z: quaternion [x, y, z, w] = [0, 0, sin 45, cos 45].
    rz = np.array([[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]])
    p = pose_msg(rz, types=types)
    assert (p.position.x, p.position.y, p.position.z) == (1.0, 2.0, 3.0)
    q = p.orientation
    assert (q.x, q.y, q.z, q.w) == pytest.approx((0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)), abs=1e-12)
    tf = transform_msg(rz, types=types)
    assert (tf.rotation.z, tf.translation.y) == pytest.approx((math.sqrt(0.5), 2.0))


@pytest.mark.parametrize('backend', BACKENDS)
def test_odometry_covariance_is_row_major_in_ros_order(backend: str) -> None:
    types = BACKENDS[backend]
    pose_cov = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    pose_cov[0, 5] = pose_cov[5, 0] = 0.5  # x with rot z
    pose_cov[2, 3] = pose_cov[3, 2] = -0.25  # z with rot x
    twist_cov = np.diag([10.0, 20.0, 30.0, 40.0, 50.0, 60.0])
    pose = random_transforms(1, seed=4)[0]
    twist = np.array([1.0, 0.0, -0.5, 0.01, 0.02, 0.03])
    msg = odometry_msg(make_header(2_000_000_123, 'odom', types=types), pose, twist, pose_covariance=pose_cov,
                       twist_covariance=twist_cov, types=types)
    c = list(msg.pose.covariance)
    assert (c[0], c[7], c[14], c[21], c[28], c[35]) == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert (c[5], c[30], c[2 * 6 + 3], c[3 * 6 + 2]) == (0.5, 0.5, -0.25, -0.25)
    assert msg.twist.covariance[35] == 60.0 and msg.twist.covariance[6 * 1 + 1] == 20.0
    assert (msg.header.frame_id, msg.child_frame_id) == ('odom', 'base_link')
    assert (msg.twist.twist.linear.z, msg.twist.twist.angular.z) == (-0.5, 0.03)
    if backend == 'rosbags':
        msg = cdr_round_trip(msg)
    back = read_odometry(msg)
    assert (back.frame_id, back.child_frame_id, back.stamp_ns) == ('odom', 'base_link', 2_000_000_123)
    np.testing.assert_allclose(back.pose, pose, atol=1e-12)
    np.testing.assert_array_equal(back.pose_covariance, pose_cov)
    np.testing.assert_array_equal(back.twist, twist)
    np.testing.assert_array_equal(back.twist_covariance, twist_cov)


def test_covariance_and_transform_validation() -> None:
    eye = np.eye(4)
    asym = np.eye(6)
    asym[0, 1] = 0.3
    with pytest.raises(MotionError, match=r'pose covariance must be symmetric with a non-negative diagonal; got asymmetry 0.3'):
        odometry_msg(make_header(0, 'odom'), eye, np.zeros(6), pose_covariance=asym)
    with pytest.raises(MotionError, match=r'twist covariance holds NaN or inf; inflate it or withhold'):
        odometry_msg(make_header(0, 'odom'), eye, np.zeros(6), twist_covariance=np.full((6, 6), np.nan))
    with pytest.raises(MotionError, match=r'must be \(6, 6\) in the order x y z rotx roty rotz; got shape \(3, 3\)'):
        odometry_msg(make_header(0, 'odom'), eye, np.zeros(6), pose_covariance=np.eye(3))
    sheared = np.eye(4)
    sheared[0, 1] = 0.2
    with pytest.raises(MotionError, match=r'pose transform is not rigid: max \|R\^T R - I\| = 0.2'):
        pose_msg(sheared)
    with pytest.raises(MotionError, match=r'must be \(4, 4\) or \(N, 4, 4\); got shape \(3, 4\)'):
        pose_msg(np.eye(4)[:3])
    with pytest.raises(MotionError, match=r'twist must be \(1, 6\) \[vx vy vz wx wy wz\]; got shape \(3,\)'):
        twist_msg(np.zeros(3))
    # Unknown covariance: zeros.
    assert list(odometry_msg(make_header(0, 'odom'), eye, np.zeros(6)).pose.covariance) == [0.0] * 36
    with pytest.raises(MotionError, match=r'covariance has 9 values; expected 36'):
        covariance_from_msg([0.0] * 9)


@pytest.mark.parametrize('backend', BACKENDS)
def test_pose_array_and_multi_dof_are_index_aligned(backend: str) -> None:
    types = BACKENDS[backend]
    header = make_header(5, 'cam1', types=types)
    transforms = random_transforms(3, seed=2)
    twists = np.arange(18, dtype=np.float64).reshape(3, 6) / 10
    ids = [3, 7, 12]
    poses = pose_array_msg(header, transforms, types=types)
    traj = multi_dof_trajectory_msg(header, ids, transforms, twists, types=types)
    if backend == 'rosbags':
        poses, traj = cdr_round_trip(poses), cdr_round_trip(traj)
    assert len(poses.poses) == 3
    np.testing.assert_allclose(read_pose_array(poses), transforms, atol=1e-12)
    assert list(traj.joint_names) == ['3', '7', '12']
    assert len(traj.points) == 1 and len(traj.points[0].transforms) == 3 and len(traj.points[0].velocities) == 3
    back = read_multi_dof_trajectory(traj)
    assert back.ids == ids
    np.testing.assert_allclose(back.transforms, transforms, atol=1e-12)
    np.testing.assert_array_equal(back.twists, twists)
    assert twist_from_msg(traj.points[0].velocities[1]).tolist() == twists[1].tolist()
    # No objects: empty but well formed.
    empty = multi_dof_trajectory_msg(header, [], [], [], types=types)
    assert list(empty.joint_names) == [] and len(empty.points[0].transforms) == 0
    assert read_pose_array(pose_array_msg(header, [], types=types)).shape == (0, 4, 4)


def test_trajectory_errors() -> None:
    header = make_header(0, 'cam1')
    t = random_transforms(2)
    with pytest.raises(MotionError, match=r'object ids must be unique; got \[4, 4\]'):
        multi_dof_trajectory_msg(header, [4, 4], t, np.zeros((2, 6)))
    with pytest.raises(MotionError, match=r'object transforms: 2 transforms for 3 ids'):
        multi_dof_trajectory_msg(header, [1, 2, 3], t, np.zeros((3, 6)))
    with pytest.raises(MotionError, match=r'object twists must be \(2, 6\)'):
        multi_dof_trajectory_msg(header, [1, 2], t, np.zeros((3, 6)))
    bad = SimpleNamespace(joint_names=['car'], points=[])
    with pytest.raises(MotionError, match=r"joint_names must be integer object ids; got \['car'\]"):
        read_multi_dof_trajectory(bad)


@pytest.mark.parametrize('backend', BACKENDS)
def test_markers_delete_all_then_text_and_arrow_per_object(backend: str) -> None:
    types = BACKENDS[backend]
    cls = types['visualization_msgs/msg/Marker']
    positions = np.array([[1.0, 0.0, 10.0], [-2.0, 0.5, 20.0]])
    velocities = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0]])
    msg = marker_array_msg(make_header(9, 'cam1', types=types), [4, 9], positions, velocities, types=types)
    if backend == 'rosbags':
        msg = cdr_round_trip(msg)
    m = msg.markers
    assert len(m) == 5 and m[0].action == cls.DELETEALL
    assert [(k.ns, k.id, k.type) for k in m[1:]] == [
        ('objects/ids', 4, cls.TEXT_VIEW_FACING), ('objects/velocity', 4, cls.ARROW),
        ('objects/ids', 9, cls.TEXT_VIEW_FACING), ('objects/velocity', 9, cls.ARROW),
    ]
    assert (m[1].text, m[3].text) == ('4', '9')
    start, end = m[4].points
    assert (start.x, start.y, start.z, end.x, end.y, end.z) == (-2.0, 0.5, 20.0, -1.0, 0.5, 20.0)
    assert m[2].pose.orientation.w == 1.0 and m[2].color.a == 1.0
    assert m[1].header.frame_id == 'cam1'


# --- stamps --------------------------------------------------------------------------------


@pytest.mark.parametrize('backend', BACKENDS)
def test_stamps_are_exact_in_nanoseconds(backend: str) -> None:
    types = BACKENDS[backend]
    ns = 1_700_000_000_123_456_789
    stamp = make_stamp(ns, types=types)
    assert (stamp.sec, stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert stamp_to_ns(stamp) == ns
    assert header_stamp_ns(SimpleNamespace(header=make_header(ns, 'f', types=types))) == ns
    assert stamp_to_sec(stamp) == pytest.approx(1_700_000_000.123456789, abs=1e-6)
    assert ns_to_stamp_fields(-1) == (-1, 999_999_999)
    assert sec_to_ns(1.5) == 1_500_000_000 and sec_to_ns(-0.25) == -250_000_000
    assert ns_to_sec(2_500_000_001) == pytest.approx(2.500000001, abs=1e-12)
    # Every ns survives stamp -> ns; float seconds round-trip to the ns for small times.
    for value in (0, 1, 999_999_999, 1_000_000_000, 123_456_789_012):
        assert stamp_to_ns(make_stamp(value, types=types)) == value
        assert sec_to_ns(ns_to_sec(value)) == value


def test_stamp_errors() -> None:
    with pytest.raises(StampError, match=r'nanosec must be in \[0, 1e9\); got sec=1, nanosec=1000000000'):
        stamp_to_ns(SimpleNamespace(sec=1, nanosec=1_000_000_000))
    with pytest.raises(StampError, match=r'integer fields sec and nanosec'):
        stamp_to_ns(SimpleNamespace(sec=1))
    with pytest.raises(StampError, match=r'must be finite; got nan'):
        sec_to_ns(float('nan'))
    with pytest.raises(StampError, match=r'does not fit the int32 sec field'):
        ns_to_stamp_fields(2**31 * 1_000_000_000)


def test_factory_errors_and_defaults() -> None:
    with pytest.raises(MessageTypeError, match=r"cannot import rclpy message class no_such_msgs.msg.Thing"):
        new(RCLPY_TYPES, 'no_such_msgs/msg/Thing')
    with pytest.raises(MessageTypeError, match=r"must look like 'pkg/msg/Name'; got 'Image'"):
        new(RCLPY_TYPES, 'Image')
    with pytest.raises(MessageTypeError, match=r"'sensor_msgs/msg/Nope' is not in the given type source"):
        new(TYPESTORE.types, 'sensor_msgs/msg/Nope')
    # rosbags: omitted fields get ROS defaults, nested ones included; a Typestore is accepted too.
    img = new(TYPESTORE, 'sensor_msgs/msg/Image', encoding='mono8')
    assert (img.height, img.encoding, img.header.frame_id, img.header.stamp.sec, img.data.dtype) == (0, 'mono8', '', 0, np.uint8)
