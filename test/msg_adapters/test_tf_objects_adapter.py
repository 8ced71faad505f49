"""msg_adapters.tf and msg_adapters.objects: TFMessage and ObjectMotionArray built and read back,
with rclpy's classes and with rosbags' (drisf_msgs registered from the shipped .msg files)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from msg_adapters import objects
from msg_adapters.errors import MotionError
from msg_adapters.factory import RCLPY_TYPES
from msg_adapters.interfaces import register_drisf_types
from msg_adapters.objects import ObjectRecord, object_motion_array, read_object_motion_array, status_for_reason
from msg_adapters.rigid import matrix_to_quaternion, quaternion_to_matrix
from msg_adapters.stamps import make_header
from msg_adapters.tf import read_tf_message, tf_message, transform_stamped

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
register_drisf_types(TYPESTORE)
BACKENDS = {'rclpy': RCLPY_TYPES, 'rosbags': TYPESTORE}


def rotation(axis, angle: float) -> np.ndarray:
    """Rodrigues: a rotation of ``angle`` about ``axis``."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def rigid(axis, angle: float, t) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation(axis, angle)
    out[:3, 3] = t
    return out


def spd(seed: int) -> np.ndarray:
    a = np.random.default_rng(seed).normal(size=(6, 6))
    return a @ a.T + 0.1 * np.eye(6)


def records() -> list[ObjectRecord]:
    return [
        ObjectRecord(id=0, status=objects.STATUS_OK, reason='ok', moving=False, pose=np.array([0.5, -0.2, 12.0]),
                     world_motion=rigid([0, 1, 0], 0.01, [0.0, 0.0, 0.02]), world_motion_covariance=spd(0),
                     twist=np.array([0.0, 0.0, 0.2, 0.0, 0.1, 0.0]), twist_covariance=spd(1), points=52_000),
        ObjectRecord(id=7, status=objects.STATUS_OK, reason='ok', moving=True, pose=rigid([1, 2, 3], 2.5, [3.0, 1.0, 20.0]),
                     world_motion=rigid([0.1, 1, 0], -3.0, [1.2, 0.0, -0.4]), world_motion_covariance=spd(2),
                     twist=np.array([12.0, 0.0, -4.0, 0.0, -0.3, 0.0]), twist_covariance=spd(3), points=840,
                     class_name='car', score=0.875),
        ObjectRecord(id=9, status=objects.STATUS_NOT_RIGID, reason='not_rigid', moving=False, pose=np.array([-4.0, 0.3, 8.0]), points=31),
    ]


def assert_records_equal(got: list[ObjectRecord], want: list[ObjectRecord]) -> None:
    assert [r.id for r in got] == [r.id for r in want]
    for g, w in zip(got, want):
        pose = np.asarray(w.pose)
        if pose.shape == (3,):
            pose = np.eye(4)
            pose[:3, 3] = w.pose
        assert (g.status, g.reason, g.moving, g.points, g.class_name) == (w.status, w.reason, w.moving, w.points, w.class_name)
        np.testing.assert_allclose(g.pose, pose, atol=1e-12)
        np.testing.assert_allclose(g.world_motion, w.world_motion, atol=1e-12)
        np.testing.assert_array_equal(g.twist, w.twist)
        for got_cov, want_cov in ((g.world_motion_covariance, w.world_motion_covariance), (g.twist_covariance, w.twist_covariance)):
            if want_cov is None:
                assert got_cov is None
            else:
                np.testing.assert_allclose(got_cov, want_cov, rtol=1e-15)
        if math.isnan(w.score):
            assert math.isnan(g.score)
        else:
            assert g.score == pytest.approx(w.score, rel=1e-7)  # float32 on the wire


def test_quaternion_conversions_invert_each_other_on_every_branch():
    # Angles near pi exercise the branches where the trace is negative (x, y or z largest).
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [-2, 0.5, 0.1]):
        for angle in (0.0, 0.3, 2.0, math.pi - 1e-3, math.pi):
            r = rotation(axis, angle)
            q = matrix_to_quaternion(r)
            assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
            np.testing.assert_allclose(quaternion_to_matrix(q), r, atol=1e-12)
    # geometry_msgs order [x, y, z, w]: a quarter turn about z.
    np.testing.assert_allclose(matrix_to_quaternion(rotation([0, 0, 1], math.pi / 2)), [0, 0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-15)


@pytest.mark.parametrize('backend', BACKENDS)
def test_tf_message_round_trip(backend: str) -> None:
    types = BACKENDS[backend]
    odom_base = rigid([0, 0, 1], 0.7, [105.25, -3.5, 0.0])
    base_camera = rigid([1, -1, 1], 2.0944, [1.7, 0.06, 1.4])
    msg = tf_message([
        transform_stamped(odom_base, 'odom', 'base_link', 1_700_000_000_123_456_789, types=types),
        transform_stamped(base_camera, 'base_link', 'camera_left_optical', 0, types=types),
    ], types=types)
    if backend == 'rosbags':
        msg = TYPESTORE.deserialize_cdr(TYPESTORE.serialize_cdr(msg, 'tf2_msgs/msg/TFMessage'), 'tf2_msgs/msg/TFMessage')
    else:
        assert type(msg).__module__.startswith('tf2_msgs.msg')
    got = read_tf_message(msg)
    assert [(t.parent, t.child, t.stamp_ns) for t in got] == [
        ('odom', 'base_link', 1_700_000_000_123_456_789), ('base_link', 'camera_left_optical', 0)]
    np.testing.assert_allclose(got[0].matrix, odom_base, atol=1e-12)
    np.testing.assert_allclose(got[1].matrix, base_camera, atol=1e-12)
    # The wire holds the quaternion [x y z w], w >= 0: here a yaw of 0.7 rad about z.
    q = msg.transforms[0].transform.rotation
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [0, 0, math.sin(0.35), math.cos(0.35)], atol=1e-15)


def test_tf_builders_reject_what_tf2_would():
    with pytest.raises(MotionError, match='two different, non-empty frames'):
        transform_stamped(np.eye(4), 'odom', 'odom', 0)
    with pytest.raises(MotionError, match='two different, non-empty frames'):
        transform_stamped(np.eye(4), '', 'base_link', 0)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(MotionError, match='transform odom -> base_link is not rigid'):
        transform_stamped(bad, 'odom', 'base_link', 0)
    one = transform_stamped(np.eye(4), 'odom', 'base_link', 0)
    with pytest.raises(MotionError, match='one parent'):
        tf_message([one, transform_stamped(np.eye(4), 'map', 'base_link', 0)])


@pytest.mark.parametrize('backend', BACKENDS)
def test_object_motion_array_round_trip(backend: str) -> None:
    types = BACKENDS[backend]
    want = records()
    msg = object_motion_array(make_header(1_000_000_050, 'odom', types=types), want, types=types)
    if backend == 'rosbags':
        name = 'drisf_msgs/msg/ObjectMotionArray'
        msg = TYPESTORE.deserialize_cdr(TYPESTORE.serialize_cdr(msg, name), name)
    else:
        assert type(msg).__module__.startswith('drisf_msgs.msg')
    got = read_object_motion_array(msg)
    assert (got.frame_id, got.stamp_ns) == ('odom', 1_000_000_050)
    assert_records_equal(got.objects, want)
    # On the wire: the covariance row-major in ROS order, -1 first where there is no estimate, NaN score without a detector.
    assert list(msg.objects[1].world_motion_covariance[:6]) == list(spd(2)[0])
    assert msg.objects[2].twist_covariance[0] == -1.0 and not np.any(msg.objects[2].twist_covariance[1:])
    assert math.isnan(msg.objects[0].score) and msg.objects[1].class_name == 'car'


@pytest.mark.parametrize('backend', BACKENDS)
def test_an_empty_array_is_a_valid_message(backend: str) -> None:
    types = BACKENDS[backend]
    got = read_object_motion_array(object_motion_array(make_header(5, 'odom', types=types), [], types=types))
    assert got == ('odom', 5, [])


def test_object_builders_name_the_bad_field():
    good = records()[1]
    cases = {
        'object 7: status 9': {'status': 9},
        'object 7 world motion is not rigid': {'world_motion': np.diag([1.0, 1.0, 2.0, 1.0])},
        'object 7 twist covariance holds NaN': {'twist_covariance': np.full((6, 6), np.nan)},
        'object 7 world motion covariance must be symmetric': {'world_motion_covariance': np.triu(spd(0))},
        'object 7 twist must be 6 finite values': {'twist': np.zeros(3)},
        'object 7: points': {'points': -1},
    }
    for text, change in cases.items():
        with pytest.raises(MotionError, match=text):
            object_motion_array(make_header(0, 'odom'), [ObjectRecord(**{**good.__dict__, **change})])
    with pytest.raises(MotionError, match=r'ids must be unique; got \[7, 7\]'):
        object_motion_array(make_header(0, 'odom'), [good, good])


def test_status_constants_are_the_messages_and_reasons_map_onto_them():
    import drisf_msgs.msg

    for cls in (drisf_msgs.msg.ObjectMotion, TYPESTORE.types['drisf_msgs/msg/ObjectMotion']):
        assert {name: getattr(cls, f'STATUS_{name.upper()}') for name in objects.STATUS_NAMES.values()} == {
            name: code for code, name in objects.STATUS_NAMES.items()}
    solver_words = {'ok': 0, 'static': 1, 'not_rigid': 2, 'too_few_points': 3, 'occluded': 3, 'ransac_failed': 4, 'degenerate': 4,
                    'cholesky_failed': 4, 'nonfinite': 4, 'ego_inconsistent': 4, 'anything else': 4}
    assert {word: status_for_reason(word) for word in solver_words} == solver_words


def test_the_new_adapters_import_neither_torch_nor_drisf_ros():
    code = ('import sys, msg_adapters.tf, msg_adapters.objects, msg_adapters.interfaces, msg_adapters.rigid; '
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'drisf_ros')))")
    run = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == '[]'
