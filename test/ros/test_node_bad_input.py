"""Bad input reaching the node: a throttled log line, a counter, and the next good pair still
processed with t0 = the last good set (odometry checked against the known trajectory)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from node_harness import Harness, TrajectoryPipeline, camera_pose, image_msgs, parameters, ros_context, tiny_frame
from rclpy.qos import QoSProfile, ReliabilityPolicy

from drisf_ros.ros.node import DrisfNode
from drisf_ros.core.odometry import OPTICAL_TO_BODY
from msg_adapters.image import array_to_compressed_image, array_to_image
from msg_adapters.motion import read_odometry
from msg_adapters.stamps import make_header, sec_to_ns

T0 = 100.0  # stamps of the good sets: T0, T0 + 0.1, ...


def good(stamp: float, **kw) -> tuple:
    return image_msgs(tiny_frame(stamp, **kw), sec_to_ns(stamp), encoding='mono8')


def _float_set(stamp: float, bad_value: float) -> tuple:
    msgs = list(good(stamp))
    frame = tiny_frame(stamp)
    arr = frame.left.astype(np.float32) / 255
    arr[5, 7] = bad_value
    msgs[0] = array_to_image(arr, '32FC1', msgs[0].header)
    msgs[1] = array_to_image(frame.right.astype(np.float32) / 255, '32FC1', msgs[1].header)
    return tuple(msgs)


def _edit(stamp: float, index: int, **fields) -> tuple:
    msgs = [copy.deepcopy(m) for m in good(stamp)]
    for name, value in fields.items():
        setattr(msgs[index], name, value)
    return tuple(msgs)


def _p(tx: float = None, fx: float = None) -> dict:
    info = good(0.0)[3]
    p = np.array(info.p)
    if tx is not None:
        p[3] = tx
    if fx is not None:
        p[0] = fx
    return {'p': p}


BAD_STAMP = T0 + 0.15
# case -> (what to publish: list of (msgs, order), counter key[, increment: 1 by default])
CASES = {
    'unsupported_encoding': (lambda: [(_edit(BAD_STAMP, 0, encoding='yuv_nonsense'), (0, 1, 2, 3))], 'bad_input/encoding'),
    'left_right_size_mismatch': (lambda: [((good(BAD_STAMP)[0], good(BAD_STAMP, width=48)[1], *good(BAD_STAMP)[2:]), (0, 1, 2, 3))],
                                 'bad_input/size_mismatch'),
    # A valid set of another size resets the pair, and the next one (original size) again.
    'size_change_mid_stream': (lambda: [(good(BAD_STAMP, width=80, height=40), (0, 1, 2, 3))], 'reset/size_change', 2),
    # The set never completes: its three messages are dropped when the next set fires.
    'camera_info_missing': (lambda: [(good(BAD_STAMP), (0, 1, 2))], 'unmatched', 3),
    'zero_focal_length': (lambda: [(_edit(BAD_STAMP, 2, **_p(fx=0.0)), (0, 1, 2, 3))], 'bad_input/camera_info'),
    'right_tx_zero': (lambda: [(_edit(BAD_STAMP, 3, **_p(tx=0.0)), (0, 1, 2, 3))], 'bad_input/camera_info'),
    'right_tx_positive': (lambda: [(_edit(BAD_STAMP, 3, **_p(tx=300.0)), (0, 1, 2, 3))], 'bad_input/camera_info'),
    'data_length': (lambda: [(_edit(BAD_STAMP, 1, data=bytes(64 * 32 - 3)), (0, 1, 2, 3))], 'bad_input/layout'),
    'step_short': (lambda: [(_edit(BAD_STAMP, 0, step=60, data=bytes(60 * 32)), (0, 1, 2, 3))], 'bad_input/layout'),
    'empty_data': (lambda: [(_edit(BAD_STAMP, 0, data=b''), (0, 1, 2, 3))], 'bad_input/empty'),
    'absurd_dimensions': (lambda: [(_edit(BAD_STAMP, 0, width=200_000, height=300_000, step=200_000), (0, 1, 2, 3))], 'bad_input/dimensions'),
    'nan_in_float_image': (lambda: [(_float_set(BAD_STAMP, np.nan), (0, 1, 2, 3))], 'bad_input/non_finite'),
    'inf_in_float_image': (lambda: [(_float_set(BAD_STAMP, np.inf), (0, 1, 2, 3))], 'bad_input/non_finite'),
    # Each of the four messages is refused on arrival.
    'stamp_backwards': (lambda: [(good(T0 + 0.05), (0, 1, 2, 3))], 'bad_input/stamp_backwards', 4),
    'stamp_repeated': (lambda: [(good(T0 + 0.1), (0, 1, 2, 3))], 'bad_input/stamp_repeated', 4),
    'right_without_left': (lambda: [(good(BAD_STAMP), (1,))], 'unmatched'),
    'time_jumps_back': (lambda: [(good(T0 - 30.0), (0, 1, 2, 3))], 'time_jumps'),
}


@pytest.mark.parametrize('case', sorted(CASES))
def test_bad_input_is_counted_and_the_stream_recovers(case):
    make, key, *rest = CASES[case]
    increment = rest[0] if rest else 1
    pipe = TrajectoryPipeline()
    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=pipe, parameter_overrides=parameters(log_throttle=60.0))
        h = Harness(ctx, node, outputs={'odom': 'nav_msgs/msg/Odometry'})
        try:
            h.wait_connected()
            for k, stamp in enumerate((T0, T0 + 0.1)):
                h.publish(good(stamp))
                assert h.wait_sets(k + 1, 10.0)
            before = node.counter(key)
            for msgs, order in make():
                h.publish(msgs, order=order)
            if key != 'unmatched':  # unmatched items are only found out when the next set fires
                assert h.spin_until(lambda: node.counter(key) > before and node.idle(), 5.0), case
            # Good sets again until one is processed (a reset needs two).
            n = len(h.pair_statuses())
            for stamp in (T0 + 0.2, T0 + 0.3, T0 + 0.4):
                h.publish(good(stamp))
                assert h.wait_sets(n + 1, 10.0)
                n += 1
                if h.pair_statuses()[-1].message == 'ok':
                    break
            assert node.counter(key) == before + increment, case
            assert h.spin_until(lambda: len(h.received['odom']) == len(pipe.calls), 5.0)
            # Every processed pair was formed of good sets only, and odometry integrated all of them.
            good_stamps = {round(T0 + 0.1 * i, 6) for i in range(5)}
            assert all(round(a, 6) in good_stamps and round(b, 6) in good_stamps for a, b in pipe.calls), pipe.calls
            # (After a reset odometry carries on from where it was.)
            expected = np.eye(4)
            for a, b in pipe.calls:
                expected = expected @ np.linalg.inv(camera_pose(a)) @ camera_pose(b)
            odom = read_odometry(h.received['odom'][-1])
            x = OPTICAL_TO_BODY
            np.testing.assert_allclose(odom.pose, x @ expected @ np.linalg.inv(x), atol=1e-6)
            assert odom.stamp_ns == sec_to_ns(pipe.calls[-1][1])
            if key.startswith('bad_input/'):
                assert node.warnings_logged.get(key) == 1
                values = {kv.key: kv.value for kv in node.node_status().values}
                assert int(values[key]) == node.counter(key)
        finally:
            h.close()


def test_repeated_bad_input_logs_once_and_counts_all():
    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=TrajectoryPipeline(), parameter_overrides=parameters(log_throttle=60.0))
        h = Harness(ctx, node, outputs={'odom': 'nav_msgs/msg/Odometry'})
        try:
            h.wait_connected()
            for i in range(4):
                h.publish(_edit(T0 + i, 0, encoding='yuv_nonsense'))
            assert h.spin_until(lambda: node.counter('bad_input/encoding') == 4, 5.0)
            assert node.warnings_logged['bad_input/encoding'] == 1
            assert 'unsupported image encoding' in node.last_warning['bad_input/encoding']
            values = {kv.key: kv.value for kv in node.node_status().values}
            assert values['bad_input'] == '4' and values['bad_input/encoding'] == '4'
        finally:
            h.close()


def test_compressed_inputs_and_a_corrupt_one():
    pipe = TrajectoryPipeline()

    def compressed(stamp: float, corrupt: bool = False) -> tuple:
        frame = tiny_frame(stamp)
        header = make_header(sec_to_ns(stamp), 'cam')
        left = array_to_compressed_image(frame.left, header, 'png')
        if corrupt:
            left.data = b'\x89PNG\r\n\x1a\n' + bytes(40)
        right = array_to_compressed_image(frame.right, header, 'jpeg')
        return (left, right, *good(stamp)[2:])

    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=pipe, parameter_overrides=parameters(compressed=True))
        h = Harness(ctx, node, outputs={'odom': 'nav_msgs/msg/Odometry'}, compressed=True)
        try:
            h.wait_connected()
            h.publish(compressed(T0))
            assert h.wait_sets(1, 10.0)
            h.publish(compressed(T0 + 0.1, corrupt=True))
            assert h.spin_until(lambda: node.counter('bad_input') == 1, 5.0)
            h.publish(compressed(T0 + 0.2))
            assert h.wait_sets(2, 10.0)
            assert pipe.calls == [(T0, T0 + 0.2)]
            assert h.spin_until(lambda: len(h.received['odom']) == 1, 5.0)
        finally:
            h.close()


def test_best_effort_publisher_is_reported_with_the_parameter_to_change():
    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=TrajectoryPipeline())
        best_effort = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
        h = Harness(ctx, node, outputs={}, input_qos=best_effort)
        try:
            assert h.spin_until(lambda: node.counter('incompatible_qos') >= 4, 10.0)
            text = node.last_warning['incompatible_qos']
            assert 'RELIABILITY' in text and '.subscription.reliability:=best_effort' in text
            assert any(f'qos_overrides./{t}.subscription.reliability' in text
                       for t in ('left/image_rect', 'right/image_rect', 'left/camera_info', 'right/camera_info'))
        finally:
            h.close()
    # With the override the node takes best-effort input.
    with ros_context() as ctx:
        override = {f'qos_overrides./{t}.subscription.reliability': 'best_effort'
                    for t in ('left/image_rect', 'right/image_rect', 'left/camera_info', 'right/camera_info')}
        node = DrisfNode(context=ctx, pipeline=TrajectoryPipeline(), parameter_overrides=parameters(**override))
        h = Harness(ctx, node, outputs={'odom': 'nav_msgs/msg/Odometry'}, input_qos=best_effort)
        try:
            h.wait_connected()
            h.publish(good(T0))
            assert h.wait_sets(1, 10.0)
            assert node.counter('incompatible_qos') == 0
        finally:
            h.close()


def test_external_instances_late_missing_and_joined():
    """instances:=external: a mask that comes after its images still joins the set; a set whose
    mask never comes is processed without one after instances_timeout, and counted."""
    pipe = TrajectoryPipeline(instances='external')
    seen = []
    step = pipe.step
    pipe.step = lambda f0, f1: (seen.append((f0.stamp, f1.stamp, f1.instances)), step(f0, f1))[1]
    ids = np.zeros((32, 64), np.uint16)
    ids[10:20, 20:40] = 7
    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=pipe, parameter_overrides=parameters(instances_timeout=0.3))
        h = Harness(ctx, node, outputs={'odom': 'nav_msgs/msg/Odometry'})
        try:
            assert node.use_instances
            h.wait_connected()
            mask = lambda stamp: array_to_image(ids, '16UC1', make_header(sec_to_ns(stamp), 'cam'))  # noqa: E731
            h.publish(good(T0), mask(T0))  # mask first
            assert h.wait_sets(1, 10.0)
            h.publish(good(T0 + 0.1))  # mask late
            h.spin_until(lambda: False, 0.1)
            assert node.counter('dispatched') == 1
            h.instances_pub.publish(mask(T0 + 0.1))
            assert h.wait_sets(2, 10.0)
            h.publish(good(T0 + 0.2))  # no mask at all
            assert h.wait_sets(3, 10.0)
            assert node.counter('instances_missing') == 1
            assert [(a, b) for a, b, _ in seen] == [(T0, T0 + 0.1), (T0 + 0.1, T0 + 0.2)]
            np.testing.assert_array_equal(seen[0][2], ids)
            assert seen[1][2] is None
        finally:
            h.close()
