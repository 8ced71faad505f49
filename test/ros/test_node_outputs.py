"""The node end to end in one process: content, headers, frames and stamps of every output."""

from __future__ import annotations

import time

import numpy as np
import pytest
import rclpy
from node_harness import (
    CAMERA_FRAME,
    check_object_motion_array,
    FAST_PARAMETERS,
    NODE,
    Harness,
    TrajectoryPipeline,
    image_msgs,
    tiny_frame,
    ground_truth_pipeline,
    parameters,
    ros_context,
    status_values,
)
from rclpy.exceptions import InvalidParameterValueException

from drisf_ros.core.geometry import rotation_angle
from drisf_ros.ros.node import DrisfNode
from drisf_ros.core.odometry import OPTICAL_TO_BODY
from drisf_ros.synthetic import make_sequence
from msg_adapters.disparity import disparity_from_msg
from msg_adapters.image import image_to_array
from msg_adapters.motion import read_multi_dof_trajectory, read_odometry, read_pose_array
from msg_adapters.objects import STATUS_OK, STATUS_STATIC, read_object_motion_array
from msg_adapters.pointcloud2 import read_points
from msg_adapters.stamps import header_stamp_ns, sec_to_ns

X = OPTICAL_TO_BODY
X_INV = np.linalg.inv(OPTICAL_TO_BODY)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    import torch

    return float(rotation_angle(torch.from_numpy(np.linalg.inv(a) @ b))) * 180.0 / np.pi


@pytest.fixture(scope='module')
def sequence():
    # Four frames, 10 m/s ego with yaw, moving and parked cars.
    return make_sequence(4, width=320, height=96, seed=3, n_cars=4, car_distance=(8.0, 20.0))


def test_outputs_with_ground_truth_cues(sequence):
    seq = sequence
    pipeline = ground_truth_pipeline(seq)
    results = []  # what the pipeline returned, pair by pair
    step = pipeline.step
    pipeline.step = lambda f0, f1: results.append(step(f0, f1)) or results[-1]
    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=pipeline, parameter_overrides=parameters(instances='external'))
        h = Harness(ctx, node)
        try:
            assert node.use_instances
            h.wait_connected()
            stamps = []
            for k, frame in enumerate(seq.frames):
                if k == 2:
                    # From now on someone watches the cloud and the colour image.
                    h.subscribe('points', 'sensor_msgs/msg/PointCloud2')
                    h.subscribe('scene_flow_colour', 'sensor_msgs/msg/Image')
                    h.wait_connected()
                stamps.append(h.publish_frame(frame, instances=seq.instances[k]))
                assert h.wait_sets(k + 1, timeout=60.0), f'set {k} not answered'
            r = h.received
            counts = {'points': 2, 'scene_flow_colour': 2, **{name: 3 for name in Harness.OUTPUTS}}
            assert h.spin_until(lambda: all(len(r[n]) >= c for n, c in counts.items()), 5.0)
            assert {n: len(r[n]) for n in counts} == counts
            assert node.counter('instances_missing') == 0 and node.processor.counters['sets_without_instances'] == 0

            # Odometry: t1 stamps, REP-105 frames, each pair's ego motion within 0.2 deg / 2 cm.
            prev = np.eye(4)
            for k, msg in enumerate(r['odom']):
                odom = read_odometry(msg)
                assert (odom.frame_id, odom.child_frame_id, odom.stamp_ns) == ('odom', 'base_link', stamps[k + 1])
                e_est = X_INV @ np.linalg.inv(prev) @ odom.pose @ X
                e_gt = seq.ego_motions[k]
                assert _angle_deg(e_est, e_gt) < 0.2
                assert np.linalg.norm(e_est[:3, 3] - e_gt[:3, 3]) < 0.02
                # Twist in base_link: forward (x) at about the ego speed, 10 m/s.
                assert odom.twist[0] == pytest.approx(10.0, rel=0.05)
                assert 0 < odom.pose_covariance[0, 0] < 1.0 and odom.twist_covariance[0, 0] > 0
                prev = odom.pose

            for k in range(3):
                t0, t1 = stamps[k], stamps[k + 1]
                # Dense outputs: the t0 stamp and the camera frame; on the t0 grid.
                for name in ('scene_flow', 'disparity_warped', 'flow', 'instances'):
                    msg = r[name][k]
                    assert (header_stamp_ns(msg), msg.header.frame_id) == (t0, CAMERA_FRAME), name
                    assert (msg.width, msg.height) == (320, 96)
                disp = disparity_from_msg(r['disparity'][k])
                assert (header_stamp_ns(r['disparity'][k]), disp.header.frame_id) == (t0, CAMERA_FRAME)
                assert disp.f == pytest.approx(seq.camera.fx) and disp.t == pytest.approx(seq.camera.baseline)
                ok = disp.valid
                np.testing.assert_allclose(disp.image[ok], seq.disparities[k][ok], rtol=1e-5)
                # External masks are refined by the solved motions (core.assign), never trusted
                # blindly; exact ones stay close, car by car (at 320x96 the smallest car here,
                # 567 px, claims ~80 background pixels beside it: IoU 0.88, a known imperfection).
                published = image_to_array(r['instances'][k])
                for car in np.unique(seq.instances[k][seq.instances[k] > 0]):
                    a, b = published == car, seq.instances[k] == car
                    assert (a & b).sum() / (a | b).sum() > 0.85, (k, car)
                sf = image_to_array(r['scene_flow'][k])
                pair = seq.pair(k)
                good = np.isfinite(sf).all(-1)
                assert good.mean() > 0.9
                err = np.linalg.norm(sf[good] - pair.scene_flow[good], axis=-1)
                assert np.median(err) < 0.02

                # Motions: t1 stamp; PoseArray and MultiDOF index-aligned with the ids.
                poses = read_pose_array(r['objects'][k])
                motions = read_multi_dof_trajectory(r['objects/motions'][k])
                assert header_stamp_ns(r['objects'][k]) == t1 == header_stamp_ns(r['objects/motions'][k])
                assert r['objects'][k].header.frame_id == CAMERA_FRAME
                assert len(poses) == len(motions.ids) == len(motions.twists)
                gt_ids = sorted(pair.object_world_motions)
                assert motions.ids == gt_ids and len(gt_ids) >= 2
                e_gt = pair.ego_motion
                for i, oid in enumerate(motions.ids):
                    t_est, t_gt = motions.transforms[i], pair.object_world_motions[oid]
                    assert _angle_deg(t_est, t_gt) < 0.5, oid
                    # Translation at the object: its t1 centroid (cam1) taken into cam0 axes.
                    c = (e_gt @ np.append(poses[i][:3, 3], 1.0))
                    assert np.linalg.norm((t_est @ c)[:3] - (t_gt @ c)[:3]) < 0.05, oid
                    # The centroid lies on the object: it projects into the object's t1 pixels.
                    x, y, z = poses[i][:3, 3]
                    u, v = seq.camera.fx * x / z + seq.camera.cx, seq.camera.fy * y / z + seq.camera.cy
                    assert 0 <= u < 320 and 0 <= v < 96
                markers = r['objects/markers'][k].markers
                assert sorted(m.id for m in markers if m.ns.endswith('/velocity')) == gt_ids
                # The one object message: every object of the result (ids, status, covariances), in odom.
                odom_pose = read_odometry(r['odom'][k]).pose
                check_object_motion_array(r['objects/motion_array'][k], results[k], odom_pose, t1)
                arr = read_object_motion_array(r['objects/motion_array'][k])
                solved = [o for o in arr.objects if o.status in (STATUS_OK, STATUS_STATIC)]
                assert [o.id for o in solved] == gt_ids
                assert {o.id for o in solved if o.moving} == {o.id for o in solved if o.status == STATUS_OK} != set()
                for o in solved:
                    # Ground truth, in odom (C0 = O1 X E^-1 the camera at t0): the motion at the object's centroid.
                    cam0 = odom_pose @ X @ np.linalg.inv(e_gt)
                    want = cam0 @ pair.object_world_motions[o.id] @ np.linalg.inv(cam0)
                    assert _angle_deg(o.world_motion, want) < 0.5, o.id
                    assert np.linalg.norm((o.world_motion @ o.pose)[:3, 3] - (want @ o.pose)[:3, 3]) < 0.05, o.id
                    assert np.all(np.diag(o.world_motion_covariance) > 0) and np.all(np.diag(o.twist_covariance) > 0)
            # The cloud while subscribed: t0 header, one point per valid pixel, ids of the instance map.
            # (subscribed before set 2 arrived: the pairs 1 -> 2 and 2 -> 3.)
            cloud = read_points(r['points'][0])
            assert header_stamp_ns(r['points'][0]) == stamps[1]
            sf = image_to_array(r['scene_flow'][1])
            assert len(cloud) == int(np.isfinite(sf).all(-1).sum())
            assert set(np.unique(cloud['instance'])) == set(np.unique(seq.instances[1]))
            colour = r['scene_flow_colour'][0]
            assert (colour.encoding, header_stamp_ns(colour)) == ('rgb8', stamps[1])
            # Diagnostics: one pair status per set on ~/status, named after the node; the node's
            # own status at ~1 Hz on /diagnostics, with the latest pair status beside it.
            statuses = h.pair_statuses()
            assert [status_values(s).get('ego_ok') for s in statuses] == [None, 'True', 'True', 'True']

            def node_statuses():
                return [s for a in h.diagnostics for s in a.status if s.name == 'drisf_node: node']

            assert h.spin_until(lambda: any(status_values(s)['pairs'] == '3' for s in node_statuses()), 3.0)
            assert [s.name for s in h.diagnostics[-1].status] == ['drisf_node: node', 'drisf_node: scene flow pair']
            node_status = node_statuses()[-1]
            values = status_values(node_status)
            assert values['provider.stereo'] == 'ground_truth' and values['pairs'] == '3'
            assert float(values['latency_ms_last']) > 0
        finally:
            h.close()


def test_default_cpu_providers_and_reset(sequence):
    """The node built from its parameters (SGBM + DIS, no instances), and ~/reset."""
    from std_srvs.srv import Trigger

    seq = sequence
    with ros_context() as ctx:
        node = DrisfNode(context=ctx, parameter_overrides=parameters(**FAST_PARAMETERS, instances='none',
                                                                     **{'solver.extrapolate': False, 'solver.continuation': 0.01,
                                                                        'solver.max_rotation_sigma_deg': 0.0}))
        h = Harness(ctx, node, outputs={'odom': 'nav_msgs/msg/Odometry'})
        try:
            assert node.pipeline.providers['stereo'] == 'sgbm' and node.pipeline.providers['flow'] == 'dis'
            gn = node.pipeline.config.solver.gauss_newton
            assert (gn.extrapolate, gn.continuation, gn.max_iterations) == (False, 0.01, FAST_PARAMETERS['solver.max_iterations'])
            assert gn.max_rotation_sigma_deg is None  # 0 switches the test off
            h.wait_connected()
            for k in range(3):
                h.publish_frame(seq.frames[k])
                assert h.wait_sets(k + 1, timeout=60.0)
            assert h.spin_until(lambda: len(h.received['odom']) == 2, 5.0)
            odoms = [read_odometry(m) for m in h.received['odom']]
            assert len(odoms) == 2
            for odom in odoms:
                # Forward at 10 m/s in base_link, within 10 %.
                assert odom.twist[0] == pytest.approx(10.0, rel=0.1)
            assert odoms[1].pose[0, 3] == pytest.approx(2.0, rel=0.1)

            client = h.tester.create_client(Trigger, f'{NODE}/reset')
            assert client.wait_for_service(timeout_sec=5.0)
            future = client.call_async(Trigger.Request())
            assert h.spin_until(future.done, 10.0) and future.result().success
            assert h.spin_until(node.idle, 5.0)
            # After the reset the next set only primes; the one after starts odometry anew.
            h.publish_frame(seq.frames[2], stamp_ns=sec_to_ns(5.0))
            assert h.wait_sets(4, timeout=60.0)
            assert h.pair_statuses()[-1].message.startswith('first set')
            h.publish_frame(seq.frames[3], stamp_ns=sec_to_ns(5.1))
            assert h.wait_sets(5, timeout=60.0)
            assert h.spin_until(lambda: len(h.received['odom']) == 3, 5.0)
            odom = read_odometry(h.received['odom'][-1])
            assert odom.stamp_ns == sec_to_ns(5.1)
            assert odom.pose[0, 3] == pytest.approx(1.0, rel=0.1)  # one pair: 1 m
            assert node.processor.counters['service_resets'] == 1
        finally:
            h.close()


def test_parameters_are_validated():
    with ros_context() as ctx:
        with pytest.raises(InvalidParameterValueException):
            DrisfNode(context=ctx, pipeline=TrajectoryPipeline(), parameter_overrides=parameters(stereo='raft'))
        with pytest.raises(InvalidParameterValueException):
            DrisfNode(context=ctx, pipeline=TrajectoryPipeline(), parameter_overrides=parameters(processing_scale=3.0))
        node = DrisfNode(context=ctx, pipeline=TrajectoryPipeline(),
                         parameter_overrides=parameters(**{'extrinsic.translation': [1.0, 0.0, 1.5], 'frames.odom': 'odom2'}))
        try:
            assert node.processor.config.camera_to_base[:3, 3].tolist() == [1.0, 0.0, 1.5]
            np.testing.assert_allclose(node.processor.config.camera_to_base[:3, :3], OPTICAL_TO_BODY[:3, :3], atol=1e-12)
            P = rclpy.parameter.Parameter
            refused = {
                'rate_cap': -1.0,
                'extrinsic.rotation': [0.0, 0.0, 0.0, 0.0],
                'solver.max_iterations': 5,  # read-only
                'frames.base': '',
                'extrinsic.translation': [1.0, 2.0],
            }
            for name, value in refused.items():
                result = node.set_parameters([P(name, value=value)])[0]
                assert not result.successful and result.reason, name
            for name, text in (('extrinsic.rotation', 'non-zero norm'), ('frames.base', 'must not be empty')):
                assert text in node.set_parameters([P(name, value=refused[name])])[0].reason
            assert node.set_parameters([P('max_gap', value=2.5), P('frames.odom', value='odom3')])[0].successful
            assert node.get_parameter('max_gap').value == 2.5
            # Runtime parameters reach the stream core before the worker's next set.
            deadline = time.monotonic() + 5.0
            while node.processor.config.odom_frame != 'odom3' and time.monotonic() < deadline:
                time.sleep(0.02)
            assert (node.processor.config.odom_frame, node.processor.config.max_gap) == ('odom3', 2.5)
            assert node.processor.pairing.max_gap == 2.5
            descriptor = node.describe_parameter('processing_scale')
            assert descriptor.read_only and descriptor.floating_point_range[0].to_value == 1.0
        finally:
            node.destroy_node()


def test_approximate_sync_and_sim_time():
    """sync.mode:=approximate pairs left/right stamps within the slop; with use_sim_time the
    diagnostics carry the /clock time while the outputs keep the message stamps."""
    from rosgraph_msgs.msg import Clock

    from msg_adapters.stamps import make_header, make_stamp

    pipe = TrajectoryPipeline()
    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=pipe,
                         parameter_overrides=parameters(**{'sync.mode': 'approximate', 'sync.slop': 0.01, 'use_sim_time': True}))
        h = Harness(ctx, node, outputs={'odom': 'nav_msgs/msg/Odometry'})
        clock = h.tester.create_publisher(Clock, '/clock', 10)
        try:
            h.wait_connected()
            assert h.spin_until(lambda: clock.get_subscription_count() > 0, 5.0)
            clock.publish(Clock(clock=make_stamp(sec_to_ns(4242.5))))
            assert h.spin_until(lambda: node.get_clock().now().nanoseconds == sec_to_ns(4242.5), 5.0)
            for k, stamp in enumerate((20.0, 20.1)):
                msgs = list(image_msgs(tiny_frame(stamp), sec_to_ns(stamp), encoding='mono8'))
                msgs[1].header = make_header(sec_to_ns(stamp + 0.004), 'left_camera_optical')  # right 4 ms later
                msgs[3].header = make_header(sec_to_ns(stamp + 0.004), 'left_camera_optical')
                h.publish(tuple(msgs))
                assert h.wait_sets(k + 1, 10.0)
            # A right image 30 ms off (beyond the slop) never pairs: the set after it (20.3, in
            # slop) proves the node had received it, and pairs with 20.1 directly.
            msgs = list(image_msgs(tiny_frame(20.2), sec_to_ns(20.2), encoding='mono8'))
            msgs[1].header = make_header(sec_to_ns(20.23), 'left_camera_optical')
            h.publish(tuple(msgs))
            h.publish(image_msgs(tiny_frame(20.3), sec_to_ns(20.3), encoding='mono8'))
            assert h.wait_sets(3, 10.0)
            assert pipe.calls == [(20.0, 20.1), (20.1, 20.3)]
            assert h.spin_until(lambda: len(h.received['odom']) == 2, 5.0)
            odom = read_odometry(h.received['odom'][0])
            assert odom.stamp_ns == sec_to_ns(20.1)  # the left stamp
            assert header_stamp_ns(h.diagnostics[-1]) == sec_to_ns(4242.5)
        finally:
            h.close()
