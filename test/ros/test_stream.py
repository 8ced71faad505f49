"""drisf_ros.ros.stream: input conversion and its typed errors, pairing, odometry, output messages."""

from __future__ import annotations

import copy
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from node_harness import TrajectoryPipeline, camera_pose, image_msgs, instances_msg, tiny_frame

from drisf_ros.core.compose import EgoMotion, ObjectMotion
from drisf_ros.core.geometry import se3_exp
from drisf_ros.core.solver import InstanceStatus
from drisf_ros.core.odometry import OPTICAL_TO_BODY, OdometryIntegrator
from drisf_ros.ros.config import StreamConfig, Topics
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
from drisf_ros.ros.inputs import frame_from_messages
from drisf_ros.ros.outputs import disparity_range, result_messages
from drisf_ros.viz.colour import disparity_to_colour, flow_to_colour, instance_colours
from drisf_ros.ros.stream import PairTracker, StreamProcessor
from drisf_ros.synthetic import kitti_camera
from msg_adapters.disparity import disparity_from_msg
from msg_adapters.image import array_to_compressed_image, array_to_image, image_to_array
from msg_adapters.motion import read_multi_dof_trajectory, read_odometry, read_pose_array
from msg_adapters.pointcloud2 import read_points
from msg_adapters.stamps import header_stamp_ns, make_header, sec_to_ns

STAMP = sec_to_ns(12.25)


def _set(encoding: str = 'rgb8', width: int = 48, height: int = 24) -> tuple:
    frame = tiny_frame(12.25, width=width, height=height)
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    if encoding in ('rgb8', 'bgr8', 'rgba8'):
        frame = SimpleNamespace(left=rgb, right=np.roll(rgb, -2, 1), camera=frame.camera)
    elif encoding == 'mono16':
        frame = SimpleNamespace(left=frame.left.astype(np.uint16) * 257, right=frame.right.astype(np.uint16) * 257, camera=frame.camera)
    elif encoding == '32FC1':
        frame = SimpleNamespace(left=frame.left.astype(np.float32) / 255, right=frame.right.astype(np.float32) / 255, camera=frame.camera)
    return frame, image_msgs(frame, STAMP, encoding=encoding)


@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8', 'rgba8', 'mono8', 'mono16', '32FC1'])
def test_frame_from_messages_reads_every_encoding(encoding):
    frame, msgs = _set(encoding)
    out = frame_from_messages(*msgs)
    np.testing.assert_array_equal(out.left, frame.left)
    np.testing.assert_array_equal(out.right, frame.right)
    assert out.camera == frame.camera
    assert out.stamp == pytest.approx(12.25)
    assert out.frame_id == 'left_camera_optical'
    assert out.instances is None


def test_frame_from_messages_compressed_and_instances():
    frame, msgs = _set('rgb8')
    header = msgs[0].header
    left = array_to_compressed_image(frame.left, header, 'png')
    right = array_to_compressed_image(frame.right, header, 'png')
    ids = np.zeros((24, 48), np.int32)
    ids[5:10, 8:20] = 3
    out = frame_from_messages(left, right, msgs[2], msgs[3], instances_msg(ids, STAMP), frame_id='cam')
    np.testing.assert_array_equal(out.left, frame.left)
    np.testing.assert_array_equal(out.instances, ids)
    assert out.frame_id == 'cam'


def test_frame_from_messages_reads_rosbags_messages():
    from rosbags.typesys import Stores, get_typestore

    types = get_typestore(Stores.ROS2_JAZZY).types
    frame, _ = _set('rgb8')
    header = make_header(STAMP, 'cam', types=types)
    from msg_adapters.camera_info import camera_info_msgs_from_stereo

    li, ri = camera_info_msgs_from_stereo(frame.camera, header, types=types)
    out = frame_from_messages(array_to_image(frame.left, 'rgb8', header, types=types),
                              array_to_image(frame.right, 'rgb8', header, types=types), li, ri)
    np.testing.assert_array_equal(out.left, frame.left)
    assert out.camera == frame.camera


def _bad(case: str) -> tuple:
    frame, msgs = _set('mono8')
    left, right, li, ri = (copy.deepcopy(m) for m in msgs)
    if case == 'encoding':
        left.encoding = 'yuv422_weird'
    elif case == 'size_mismatch':
        small = tiny_frame(12.25, width=40, height=24)
        right = image_msgs(small, STAMP, encoding='mono8')[1]
    elif case == 'info_missing':
        ri = None
    elif case == 'zero_focal':
        li.p = np.zeros(12)
    elif case == 'right_tx_zero':
        p = np.array(ri.p)
        p[3] = 0.0
        ri.p = p
    elif case == 'right_tx_positive':
        p = np.array(ri.p)
        p[3] = 50.0
        ri.p = p
    elif case == 'data_length':
        left.data = bytes(left.data)[:-7]
    elif case == 'step_short':
        left.step = left.width - 1
        left.data = bytes(left.step * left.height)
    elif case == 'empty':
        left.data = b''
    elif case == 'absurd':
        left.width = 1_000_000
        left.height = 1_000_000
        left.step = 1_000_000
        right.width, right.height, right.step = left.width, left.height, left.step
    elif case == 'nan':
        f32 = _set('32FC1')[1]
        left, right, li, ri = (copy.deepcopy(m) for m in f32)
        arr = image_to_array(left).copy()
        arr[3, 4] = np.nan
        left = array_to_image(arr, '32FC1', left.header)
    elif case == 'inf':
        f32 = _set('32FC1')[1]
        left, right, li, ri = (copy.deepcopy(m) for m in f32)
        arr = image_to_array(right).copy()
        arr[0, 0] = np.inf
        right = array_to_image(arr, '32FC1', right.header)
    elif case == 'stamps':
        right.header = make_header(STAMP + 1000, 'left_camera_optical')
    elif case == 'info_size':
        li.width = 64
        ri.width = 64
    return left, right, li, ri


BAD_CASES = {
    'encoding': (EncodingError, 'unsupported image encoding'),
    'size_mismatch': (SizeMismatchError, 'left image is 48x24 but right is 40x24'),
    'info_missing': (CameraInfoInputError, 'lacks the right camera_info'),
    'zero_focal': (CameraInfoInputError, 'focal lengths'),
    'right_tx_zero': (CameraInfoInputError, r'P\[0,3\] must be negative'),
    'right_tx_positive': (CameraInfoInputError, r'P\[0,3\] must be negative'),
    'data_length': (ImageLayoutError, r'has 1145 bytes; expected step \* height'),
    'step_short': (ImageLayoutError, 'shorter than one row'),
    'empty': (EmptyImageError, 'empty data'),
    'absurd': (DimensionError, 'out of range'),
    'nan': (NonFiniteError, 'NaN or inf'),
    'inf': (NonFiniteError, 'NaN or inf'),
    'stamps': (StampMismatchError, 'differs from right'),
    'info_size': (SizeMismatchError, 'camera_info describes 64x24'),
}


@pytest.mark.parametrize('case', sorted(BAD_CASES))
def test_every_bad_input_raises_a_typed_error(case):
    error, text = BAD_CASES[case]
    with pytest.raises(error, match=text) as info:
        frame_from_messages(*_bad(case))
    assert isinstance(info.value, InputError)
    assert info.value.kind == error.kind


def test_bad_instances():
    _, msgs = _set('mono8')
    with pytest.raises(SizeMismatchError, match='instances image is 10x10'):
        frame_from_messages(*msgs, instances_msg(np.zeros((10, 10), np.int32), STAMP))
    floats = array_to_image(np.zeros((24, 48), np.float32), '32FC1', msgs[0].header)
    with pytest.raises(InstancesInputError):
        frame_from_messages(*msgs, floats)


def test_stamps_may_differ_when_not_required():
    left, right, li, ri = _bad('stamps')
    out = frame_from_messages(left, right, li, ri, require_equal_stamps=False)
    assert out.stamp == pytest.approx(12.25)


# --- pairing -----------------------------------------------------------------------------


def test_pair_tracker_rules():
    tracker = PairTracker(max_gap=0.5)
    shape = (24, 48)
    assert tracker.check(sec_to_ns(1.0), shape) == 'no_t0'
    tracker.set_t0(tiny_frame(1.0, width=48, height=24), sec_to_ns(1.0))
    assert tracker.check(sec_to_ns(1.1), shape) is None
    assert tracker.check(sec_to_ns(1.0), shape) == 'stamp_repeated'
    assert tracker.check(sec_to_ns(0.9), shape) == 'stamp_backwards'
    assert tracker.check(sec_to_ns(1.5), shape) is None  # exactly max_gap still pairs
    assert tracker.check(sec_to_ns(1.5) + 1, shape) == 'gap'
    assert tracker.check(sec_to_ns(1.1), (24, 40)) == 'size_change'
    assert 'gap longer than max_gap 0.500 s' in tracker.describe('gap', sec_to_ns(2.0), shape)


def test_pair_tracker_judges_gaps_on_the_input_segment():
    # Node and replay pass the input segment: a long dt inside one segment is the node's own
    # slowness (the sets in between were received) and pairs; a new segment is a gap.
    tracker = PairTracker(max_gap=0.5)
    shape = (24, 48)
    tracker.set_t0(tiny_frame(1.0, width=48, height=24), sec_to_ns(1.0), segment=3, sequence=10)
    assert tracker.check(sec_to_ns(20.0), shape, segment=3) is None
    assert tracker.check(sec_to_ns(1.1), shape, segment=4) == 'gap'
    assert tracker.check(sec_to_ns(0.9), shape, segment=3) == 'stamp_backwards'
    assert tracker.skipped(55) == 44 and tracker.skipped(11) == 0 and tracker.skipped(None) == 0


# --- odometry ----------------------------------------------------------------------------


def _ego(motion: np.ndarray, ok: bool = True, cov: np.ndarray | None = None, dt: float = 0.1) -> EgoMotion:
    cov = np.diag([1e-4, 2e-4, 3e-4, 1e-6, 2e-6, 3e-6]) if cov is None else cov
    status = InstanceStatus(0, ok, ok, 3, 0.0, 'ok' if ok else 'ransac_failed', 100, 90)
    return EgoMotion(ok, motion, cov, np.zeros(3), np.zeros(3), cov / dt**2, status)


def test_default_extrinsic_is_optical_to_body():
    # Camera forward (z_opt) is base forward (x); camera right (x_opt) is base -y; down is -z.
    np.testing.assert_allclose(OPTICAL_TO_BODY[:3, :3] @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_allclose(OPTICAL_TO_BODY[:3, :3] @ [1, 0, 0], [0, -1, 0])
    np.testing.assert_allclose(OPTICAL_TO_BODY[:3, :3] @ [0, 1, 0], [0, 0, -1])


@pytest.mark.parametrize('translation', [(0.0, 0.0, 0.0), (1.2, -0.3, 1.6)])
def test_odometry_integrates_base_motion(translation):
    x = OPTICAL_TO_BODY.copy()
    x[:3, 3] = translation
    odom = OdometryIntegrator(x)
    dt = 0.1
    stamps = np.arange(6) * dt
    state = None
    for k in range(5):
        e = np.linalg.inv(camera_pose(stamps[k])) @ camera_pose(stamps[k + 1])
        state = odom.update(_ego(e), dt, sec_to_ns(stamps[k + 1]))
    # The base follows the camera through the fixed mount: P_base = X P_cam X^-1.
    expected = x @ camera_pose(stamps[-1]) @ np.linalg.inv(x)
    np.testing.assert_allclose(state.pose, expected, atol=1e-9)
    # Body twist of the base: a yaw about optical +y (down) is a turn about base -z.
    np.testing.assert_allclose(state.twist[3:], [0, 0, -0.2], atol=1e-9)
    if translation == (0.0, 0.0, 0.0):
        assert state.twist[0] == pytest.approx(10.0, rel=1e-3)
        np.testing.assert_allclose(state.twist[1:3], 0, atol=1e-9)  # an arc: no sideslip
    assert odom.updates == 5


def test_odometry_covariance_mapping():
    odom = OdometryIntegrator(OPTICAL_TO_BODY)
    cov = np.diag([1e-4, 2e-4, 3e-4, 1e-6, 2e-6, 3e-6])
    state = odom.update(_ego(np.eye(4), cov=cov), 0.1, 1)
    # x_base = z_opt, y_base = -x_opt, z_base = -y_opt: variances permute.
    np.testing.assert_allclose(np.diag(state.pose_covariance), [3e-4, 1e-4, 2e-4, 3e-6, 1e-6, 2e-6], rtol=1e-9)
    np.testing.assert_allclose(np.diag(state.twist_covariance), np.array([3e-4, 1e-4, 2e-4, 3e-6, 1e-6, 2e-6]) / 0.01, rtol=1e-9)
    state2 = odom.update(_ego(np.eye(4), cov=cov), 0.1, 2)
    np.testing.assert_allclose(np.diag(state2.pose_covariance), 2 * np.diag(state.pose_covariance), rtol=1e-9)


def test_failed_ego_is_not_integrated():
    odom = OdometryIntegrator(OPTICAL_TO_BODY)
    step = se3_exp(torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)).numpy()
    odom.update(_ego(step), 0.1, 1)
    assert odom.update(_ego(step, ok=False), 0.1, 2) is None
    np.testing.assert_allclose(odom.pose[:3, 3], [1.0, 0.0, 0.0], atol=1e-12)


# --- output messages ---------------------------------------------------------------------


def _result(objects_ok=(True, False, True)) -> SimpleNamespace:
    cam = kitti_camera(48, 24)
    h, w = 24, 48
    rng = np.random.default_rng(0)
    d = rng.uniform(5, 40, (h, w)).astype(np.float32)
    d[0, :5] = np.nan
    sf = rng.normal(0, 0.1, (h, w, 3)).astype(np.float32)
    sf[0, :5] = np.nan
    inst = np.zeros((h, w), np.int32)
    inst[10:20, 10:20] = 4
    objects = []
    for i, ok in enumerate(objects_ok):
        oid = i + 2
        world = se3_exp(torch.tensor([0.1 * oid, 0, 0.5, 0, 0.01 * oid, 0], dtype=torch.float64)).numpy()
        status = InstanceStatus(oid, ok, ok, 5, 0.1, 'ok' if ok else 'too_few_points', 200, 150)
        objects.append(ObjectMotion(oid, ok, world, world, np.eye(6), np.array([oid, 0.5, 15.0]), np.array([1.0, 0, oid]),
                                    np.array([0, 0.02, 0]), np.eye(6), 200, status))
    return SimpleNamespace(camera=cam, disparity0=d, disparity_warp=d * 1.01, flow_rigid=np.zeros((h, w, 2), np.float32),
                           scene_flow=sf, instances=inst, objects=objects, valid=np.isfinite(sf).all(-1))


@pytest.mark.parametrize('types_name', ['rclpy', 'rosbags'])
def test_result_messages_content(types_name):
    from msg_adapters.factory import RCLPY_TYPES

    if types_name == 'rosbags':
        from rosbags.typesys import Stores, get_typestore

        types = get_typestore(Stores.ROS2_JAZZY).types
    else:
        types = RCLPY_TYPES
    res = _result()
    t0, t1 = sec_to_ns(3.0), sec_to_ns(3.1)
    h0, h1 = make_header(t0, 'cam', types=types), make_header(t1, 'cam', types=types)
    topics = Topics('/drisf')
    msgs = result_messages(res, h0, h1, stereo=disparity_range(SimpleNamespace(max_disparity=128, delta_d=1 / 16)),
                           odometry=None, topics=topics, with_points=True, with_colour=True, types=types)
    pictures = ('scene_flow_colour', 'flow_colour', 'instances_colour', 'disparity_colour')
    assert set(msgs) == {topics.name(k) for k in ('scene_flow', 'disparity', 'disparity_warped', 'flow', 'instances', 'points',
                                                  'camera_info', 'objects', 'object_motions', 'object_markers', *pictures)}
    assert set(msgs) <= set(topics.types())
    for key in ('scene_flow', 'disparity', 'disparity_warped', 'flow', 'instances', 'points', 'camera_info', *pictures):
        assert header_stamp_ns(msgs[topics.name(key)]) == t0, key
    # Viewable as they are: rgb8 pictures of the flow and the instances; the processed grid's camera.
    for key in pictures:
        assert msgs[topics.name(key)].encoding == 'rgb8', key
    np.testing.assert_array_equal(image_to_array(msgs[topics.name('flow_colour')]), flow_to_colour(res.flow_rigid))
    np.testing.assert_array_equal(image_to_array(msgs[topics.name('instances_colour')]),
                                  instance_colours(np.clip(res.instances, 0, None)))
    # D0 on the matcher's whole range: the same depth has the same colour in every set.
    np.testing.assert_array_equal(image_to_array(msgs[topics.name('disparity_colour')]),
                                  disparity_to_colour(res.disparity0, max_disp=128))
    info = msgs[topics.name('camera_info')]
    assert (info.width, info.height, info.k[0], info.k[2]) == (res.camera.width, res.camera.height, res.camera.fx, res.camera.cx)
    without = result_messages(res, h0, h1, stereo=disparity_range(SimpleNamespace(max_disparity=128, delta_d=1 / 16)),
                              odometry=None, topics=topics, types=types)
    assert not {topics.name(k) for k in pictures} & set(without)  # built only when asked for
    for key in ('objects', 'object_motions'):
        assert header_stamp_ns(msgs[topics.name(key)]) == t1, key
    encodings = {k: msgs[topics.name(k)].encoding for k in ('scene_flow', 'disparity_warped', 'flow', 'instances', 'scene_flow_colour')}
    assert encodings == {'scene_flow': '32FC3', 'disparity_warped': '32FC1', 'flow': '32FC2', 'instances': '16UC1', 'scene_flow_colour': 'rgb8'}
    sf = image_to_array(msgs[topics.name('scene_flow')])
    np.testing.assert_array_equal(sf, res.scene_flow)  # NaN where invalid survives
    disp = disparity_from_msg(msgs[topics.name('disparity')])
    assert (disp.f, disp.t, disp.min_disparity, disp.max_disparity, disp.delta_d) == pytest.approx(
        (res.camera.fx, res.camera.baseline, 0.0, 128.0, 1 / 16))
    assert not disp.valid[0, :5].any() and disp.valid[1:].all()
    cloud = read_points(msgs[topics.name('points')])
    assert len(cloud) == int(res.valid.sum())
    # The cloud point of pixel (u, v) = (10, 12) backprojects D0 and carries the scene flow and the id.
    u, v = 12, 10
    z = res.camera.fxb / res.disparity0[v, u]
    hit = np.argmin(np.abs(cloud['x'] - (u - res.camera.cx) * z / res.camera.fx) + np.abs(cloud['y'] - (v - res.camera.cy) * z / res.camera.fy))
    assert cloud['z'][hit] == pytest.approx(z, rel=1e-5)
    assert cloud['dx'][hit] == pytest.approx(res.scene_flow[v, u, 0]) and cloud['instance'][hit] == 4
    # Failed object 3 is withheld; the PoseArray and the trajectory are index-aligned.
    poses = read_pose_array(msgs[topics.name('objects')])
    motions = read_multi_dof_trajectory(msgs[topics.name('object_motions')])
    assert motions.ids == [2, 4]
    np.testing.assert_allclose(poses[:, :3, 3], [[2, 0.5, 15.0], [4, 0.5, 15.0]])
    np.testing.assert_allclose(motions.transforms, np.stack([res.objects[0].world_motion, res.objects[2].world_motion]), atol=1e-9)
    np.testing.assert_allclose(motions.twists[:, :3], [[1, 0, 2], [1, 0, 4]])
    markers = msgs[topics.name('object_markers')].markers
    assert sorted({m.id for m in markers if m.ns.endswith('velocity')}) == [2, 4]


def test_processor_pairs_resets_and_integrates():
    pipe = TrajectoryPipeline(fail_stamps={0.3}, raise_stamps={0.7})
    proc = StreamProcessor(pipe, StreamConfig(max_gap=0.25))
    kinds = {}
    for stamp in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.9, 1.0, 1.0, 0.95, 1.1):
        out = proc.process(tiny_frame(stamp), with_points=False)
        kinds.setdefault(stamp, []).append((out.kind, out.reason))
    assert kinds[0.0] == [('primed', 'no_t0')]
    assert kinds[0.1] == [('processed', '')]
    # Pair ending at 0.3 fails its ego solve: no odometry, and t0 stays 0.2.
    assert pipe.calls[2:4] == [(0.2, 0.3), (0.2, 0.4)]
    assert kinds[0.9] == [('reset', 'gap')]
    assert kinds[1.0] == [('processed', ''), ('reset', 'stamp_repeated')]
    assert kinds[0.95] == [('reset', 'stamp_backwards')]
    assert kinds[1.1] == [('processed', '')]  # paired with 0.95, the set after the last reset
    assert proc.counters['resets'] == 3 and proc.counters['ego_failed'] == 1 and proc.counters['pairs'] == 7
    # Odometry holds the motion of every successful pair (0.0 -> 0.5 with the failed 0.3 spanned),
    # and continues from there after each reset: 0.9 -> 1.0, then 0.95 -> 1.1.
    def seg(a, b):
        return np.linalg.inv(camera_pose(a)) @ camera_pose(b)

    x = OPTICAL_TO_BODY
    expected = x @ seg(0.0, 0.5) @ seg(0.9, 1.0) @ seg(0.95, 1.1) @ np.linalg.inv(x)
    np.testing.assert_allclose(proc.odometry.pose, expected, atol=1e-9)
    proc.reset()
    np.testing.assert_array_equal(proc.odometry.pose, np.eye(4))
    assert proc.process(tiny_frame(1.2)).kind == 'primed'


def test_slow_processing_never_resets_and_lost_motion_is_an_odometry_gap():
    # Every 15th set of a 30 Hz input is processed (1.5 s apart, max_gap 1 s): all pair.
    pipe = TrajectoryPipeline(fail_stamps={round(45 / 30, 6), round(60 / 30, 6)})
    proc = StreamProcessor(pipe, StreamConfig(max_gap=1.0))
    outs = []
    for seq in range(0, 91, 15):
        stamp = round(seq / 30, 6)
        outs.append(proc.process(tiny_frame(stamp), segment=0, sequence=seq))
    assert [o.kind for o in outs] == ['primed'] + ['processed'] * 6
    assert proc.counters['resets'] == 0 and proc.counters['skipped_sets'] == 5 * 14 + 29  # 1.0 -> 2.0 s spans the kept t0
    assert outs[1].status.values[[v.key for v in outs[1].status.values].index('skipped_sets')].value == '14'
    # 1.5 s fails: t0 (1.0 s) is kept once; 2.0 s fails again: t0 moves on, the motion
    # 1.0 -> 2.0 s is lost, and the pose covariance says so (it no longer claims to know).
    assert pipe.calls[3] == (1.0, 2.0) and pipe.calls[4] == (2.0, 2.5)
    assert 't0 kept' in outs[3].status.message and 'odometry gap' in outs[4].status.message
    assert proc.counters['odometry_gaps'] == 1 and proc.counters['odometry_gap/ego_failed'] == 1
    odom = outs[5].odometry
    assert odom is not None and np.all(np.diag(odom.pose_covariance) >= 1e5)
    assert np.all(np.diag(outs[2].odometry.pose_covariance) < 1.0)
    # Stamps in the status at full precision (diagnostics show other floats with 6 digits).
    assert {kv.key: kv.value for kv in outs[5].status.values}['stamp0'] == '2.000000000'
    # A new input segment (a real gap) still resets, and marks the gap too.
    out = proc.process(tiny_frame(3.5), segment=1, sequence=91)
    assert (out.kind, out.reason) == ('reset', 'gap') and proc.counters['odometry_gap/reset/gap'] == 1


def test_processor_outputs_and_failure_status():
    pipe = TrajectoryPipeline(fail_stamps={0.2}, raise_stamps={0.4})
    proc = StreamProcessor(pipe, StreamConfig(camera_frame='cam', odom_frame='map_odom', base_frame='body', keep_t0_on_ego_failure=False))
    proc.process(tiny_frame(0.0))
    out = proc.process(tiny_frame(0.1), stamp_ns=sec_to_ns(0.1))
    assert out.kind == 'processed' and out.stamp0_ns == 0 and out.stamp1_ns == sec_to_ns(0.1)
    odom = read_odometry(out.messages['~/odom'])
    assert (odom.frame_id, odom.child_frame_id, odom.stamp_ns) == ('map_odom', 'body', sec_to_ns(0.1))
    assert out.messages['~/scene_flow'].header.frame_id == 'cam'
    assert out.messages['~/status'].status[0].level == b'\x00' and '/diagnostics' not in out.messages
    failed = proc.process(tiny_frame(0.2))
    assert failed.kind == 'processed' and '~/odom' not in failed.messages
    assert failed.status.level == b'\x01' and 'ego motion solve failed (not_converged)' in failed.status.message
    assert pipe.calls[-1] == (0.1, 0.2)
    proc.process(tiny_frame(0.3))
    assert pipe.calls[-1] == (0.2, 0.3)  # keep_t0_on_ego_failure=False: t0 moved on
    raised = proc.process(tiny_frame(0.4))
    assert raised.kind == 'failed' and 'told to fail' in raised.reason and raised.status.level == b'\x02'
    assert proc.process(tiny_frame(0.5)).kind == 'processed'
    assert pipe.calls[-1] == (0.4, 0.5)


def test_a_pair_whose_odometry_is_the_sparse_motion_warns_and_is_counted():
    pipe = TrajectoryPipeline(sparse_stamps={0.2})
    proc = StreamProcessor(pipe, StreamConfig())
    outs = [proc.process(tiny_frame(stamp)) for stamp in (0.0, 0.1, 0.2, 0.3)]
    sparse = outs[2]
    assert sparse.kind == 'processed' and '~/odom' in sparse.messages  # the motion was not lost
    assert sparse.status.level == b'\x01' and 'ego motion from sparse matches only' in sparse.status.message
    assert {kv.key: kv.value for kv in sparse.status.values}['ego_reason'] == 'sparse_ego'
    assert outs[3].status.level == b'\x00' and pipe.calls[-1] == (0.2, 0.3)  # t0 moved on as after any ok pair
    assert proc.counters['ego_sparse'] == 1 and proc.counters['ego_failed'] == 0


def test_processor_without_external_instances_processes_without():
    pipe = TrajectoryPipeline(instances='external')
    seen = []
    step = pipe.step
    pipe.step = lambda f0, f1: (seen.append(f0.instances), step(f0, f1))[1]
    proc = StreamProcessor(pipe)
    proc.process(tiny_frame(0.0))
    assert proc.process(tiny_frame(0.1)).kind == 'processed'
    assert proc.counters['sets_without_instances'] == 1
    assert seen[0] is not None and not seen[0].any()


@pytest.mark.parametrize('types_name', ['rclpy', 'rosbags'])
def test_object_motion_array_in_odom_every_object_and_empty_without_objects(types_name):
    """drisf_msgs/ObjectMotionArray: every object in order (failed ones with no covariance), in odom
    at t1 (C1 = O1 X); without odometry (a failed ego solve) no object has a motion, and an object
    whose own solve was fine says why ('ego_failed'); no objects give an empty list."""
    from msg_adapters.factory import RCLPY_TYPES
    from msg_adapters.objects import STATUS_FAILED, STATUS_OK, STATUS_TOO_FEW_POINTS, read_object_motion_array

    if types_name == 'rosbags':
        from rosbags.typesys import Stores, get_typestore

        from msg_adapters.interfaces import register_drisf_types

        types = get_typestore(Stores.ROS2_JAZZY)
        register_drisf_types(types)
    else:
        types = RCLPY_TYPES
    t1 = sec_to_ns(3.1)
    h = make_header(t1, 'cam', types=types)
    odom_h = make_header(t1, 'odom', types=types)
    step = se3_exp(torch.tensor([0.0, 0.0, 1.0, 0.0, 0.02, 0.0], dtype=torch.float64)).numpy()
    res = _result()
    res.ego = _ego(step)
    integrator = OdometryIntegrator(OPTICAL_TO_BODY)
    odom = integrator.update(res.ego, 0.1, t1)
    topics = Topics('/drisf')
    stereo = disparity_range(SimpleNamespace(max_disparity=128, delta_d=1 / 16))

    def array(result, odometry):
        msgs = result_messages(result, h, h, stereo=stereo, odometry=odometry, odom_header=odom_h, topics=topics, types=types)
        return read_object_motion_array(msgs['/drisf/objects/motion_array'])

    got = array(res, odom)
    assert (got.frame_id, got.stamp_ns) == ('odom', t1)
    assert [(o.id, o.status, o.reason, o.moving, o.points) for o in got.objects] == [
        (2, STATUS_OK, 'ok', True, 200), (3, STATUS_TOO_FEW_POINTS, 'too_few_points', False, 200), (4, STATUS_OK, 'ok', True, 200)]
    cam1 = odom.pose @ OPTICAL_TO_BODY
    for o, want in zip(got.objects, res.objects):
        if not want.ok:
            assert o.world_motion_covariance is None and o.twist_covariance is None
            np.testing.assert_array_equal(o.world_motion, np.eye(4))
            continue
        np.testing.assert_allclose(o.pose[:3, 3], cam1[:3, :3] @ want.centroid + cam1[:3, 3], atol=1e-9)
        # The covariance is of a motion in odom: its trace (rotation invariant) is the solve's plus the ego's ...
        rot_trace = np.trace(o.world_motion_covariance[3:, 3:])
        assert rot_trace == pytest.approx(np.trace(np.eye(6)[3:, 3:] + res.ego.covariance[3:, 3:]), rel=1e-9)
        # ... and the twist is the cam1 one in odom axes.
        np.testing.assert_allclose(o.twist[:3], cam1[:3, :3] @ want.linear, atol=1e-12)
        np.testing.assert_allclose(o.twist[3:], cam1[:3, :3] @ want.angular, atol=1e-12)
    # A failed ego solve: no odometry, no object motion; 'ok' objects say the ego failed.
    res.ego = _ego(np.eye(4), ok=False)
    assert [(o.status, o.reason, o.world_motion_covariance) for o in array(res, None).objects] == [
        (STATUS_FAILED, 'ego_failed', None), (STATUS_TOO_FEW_POINTS, 'too_few_points', None), (STATUS_FAILED, 'ego_failed', None)]
    # No objects: an empty list, still published.
    assert array(_result(objects_ok=()), odom).objects == []


def test_static_transform_with_the_first_set_and_again_only_when_the_camera_frame_changes():
    """/tf_static (issue 17 item 1): with camera_frame '' the child is the left image's frame_id,
    sent with the first set and re-sent when that frame changes; a set camera_frame wins."""
    from msg_adapters.tf import read_tf_message

    def edge(msg):
        return [(t.parent, t.child) for t in read_tf_message(msg)]

    proc = StreamProcessor(TrajectoryPipeline())
    assert edge(proc.static_transform('cam_a', 1)) == [('base_link', 'cam_a')]
    assert proc.static_transform('cam_a', 2) is None
    assert edge(proc.static_transform('cam_b', 3)) == [('base_link', 'cam_b')]
    assert proc.static_transform('cam_b', 4) is None
    named = StreamProcessor(TrajectoryPipeline(), StreamConfig(camera_frame='camera_left_optical'))
    assert edge(named.static_transform('cam_a', 1)) == [('base_link', 'camera_left_optical')]
    assert named.static_transform('cam_b', 2) is None  # the image's frame does not matter then
    # Through process(): the first set carries it, the next one (same frame) not.
    proc = StreamProcessor(TrajectoryPipeline())
    first, second = proc.process(tiny_frame(0.0)), proc.process(tiny_frame(0.1))
    assert '/tf_static' in first.messages and '/tf_static' not in second.messages
    assert second.kind == 'processed' and '/tf' in second.messages
