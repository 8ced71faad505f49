"""The node as its own process with default QoS on both sides, at full KITTI resolution:
every 1242x375 rgb8 stereo set (four ~1.4 MB images) is received and answered."""

from __future__ import annotations

import os
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import cv2

import pytest
import rclpy
from node_harness import domain_id, image_msgs

from drisf_ros.bench.live import interrupt, node_command
from drisf_ros.synthetic import make_sequence
from msg_adapters.factory import RCLPY_TYPES
from msg_adapters.motion import read_odometry
from msg_adapters.stamps import sec_to_ns

N_SETS = 3


def _full_resolution_frames():
    """N_SETS 1242x375 RGB stereo sets: a street rendered at a third of the size and upscaled
    (rendering at full size takes seconds a frame), with the camera scaled to match."""
    seq = make_sequence(N_SETS, width=414, height=125, seed=5, n_cars=2)
    camera = seq.camera.scaled(3.0)
    size = (camera.width, camera.height)
    frames = [replace(f, camera=camera, left=cv2.resize(f.left, size, interpolation=cv2.INTER_CUBIC),
                      right=cv2.resize(f.right, size, interpolation=cv2.INTER_CUBIC)) for f in seq.frames]
    return frames, camera


@pytest.fixture
def node_process(tmp_path):
    domain = domain_id()
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain)}
    log = (tmp_path / 'node.log').open('w')
    # Default parameters, except the fast CPU providers and a short solve.
    cmd = node_command(['stereo:=sgbm', 'instances:=none', 'solver.max_iterations:=5', 'solver.ransac_restarts:=1',
                        'solver.ransac_hypotheses:=32'])
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        yield proc, domain, tmp_path / 'node.log'
    finally:
        interrupt(proc, timeout=15.0)
        log.close()


def test_full_resolution_sets_cross_process(node_process):
    proc, domain, log_path = node_process
    frames, camera = _full_resolution_frames()  # made while the node starts
    # A private context on the node's domain.
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    tester = rclpy.create_node('drisf_cross_process_tester', context=ctx)
    executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
    executor.add_node(tester)
    try:
        image, info = RCLPY_TYPES['sensor_msgs/msg/Image'], RCLPY_TYPES['sensor_msgs/msg/CameraInfo']
        # Default-configured publishers (reliable, depth 10), as a camera driver has them.
        pubs = [tester.create_publisher(t, name, 10) for t, name in (
            (image, 'left/image_rect'), (image, 'right/image_rect'), (info, 'left/camera_info'), (info, 'right/camera_info'))]
        odoms, statuses = [], []
        subs = [
            tester.create_subscription(RCLPY_TYPES['nav_msgs/msg/Odometry'], '/drisf_node/odom', odoms.append, 10),
            tester.create_subscription(
                RCLPY_TYPES['diagnostic_msgs/msg/DiagnosticArray'], '/drisf_node/status',
                lambda m: statuses.extend(s for s in m.status if s.name.endswith('scene flow pair')), 10),
        ]

        def spin_until(pred, timeout):
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and not pred():
                assert proc.poll() is None, f'node exited with {proc.returncode}:\n{log_path.read_text()}'
                executor.spin_once(timeout_sec=0.05)
            return pred()

        connected = spin_until(lambda: all(p.get_subscription_count() for p in pubs) and all(s.get_publisher_count() for s in subs), 60.0)
        assert connected, f'node not discovered:\n{log_path.read_text()}'
        stamps = []
        for k, frame in enumerate(frames):
            stamp = sec_to_ns(1000.0 + 0.1 * k)
            msgs = image_msgs(frame, stamp)
            assert msgs[0].step * msgs[0].height == 1242 * 375 * 3
            for pub, msg in zip(pubs, msgs):
                pub.publish(msg)
            stamps.append(stamp)
            assert spin_until(lambda k=k: len(statuses) == k + 1, 90.0), f'set {k} not answered:\n{log_path.read_text()}'
        assert spin_until(lambda: len(odoms) == N_SETS - 1, 10.0)
        answered = [round(float({kv.key: kv.value for kv in s.values}['stamp1']) * 10) for s in statuses]
        assert answered == [10000 + k for k in range(N_SETS)]  # N of N sets, in order
        assert [read_odometry(m).stamp_ns for m in odoms] == stamps[1:]
        for m in odoms:
            assert read_odometry(m).twist[0] > 5.0  # forward at ~10 m/s
        # Ctrl-C (SIGINT) is a clean stop: exit code 0, no traceback.
        assert interrupt(proc, timeout=15.0) == 0, log_path.read_text()
        assert 'Traceback' not in log_path.read_text()
    finally:
        executor.shutdown()
        tester.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_large_images_dds_profile():
    """The shipped Fast DDS profile: 16 MB SHM segment and 4 MB UDP buffers, default for every
    participant, writer and reader, builtin transports replaced."""
    import xml.etree.ElementTree as ET

    import drisf_ros

    path = Path(drisf_ros.__file__).parent / 'config' / 'large_images_fastdds.xml'
    ns = {'d': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(path).getroot()
    transports = {t.findtext('d:transport_id', namespaces=ns): t for t in root.iterfind('.//d:transport_descriptor', ns)}
    kinds = {t.findtext('d:type', namespaces=ns): t for t in transports.values()}
    assert int(kinds['SHM'].findtext('d:segment_size', namespaces=ns)) == 16 * 1024 * 1024
    assert int(kinds['UDPv4'].findtext('d:sendBufferSize', namespaces=ns)) == 4 * 1024 * 1024
    assert int(kinds['UDPv4'].findtext('d:receiveBufferSize', namespaces=ns)) == 4 * 1024 * 1024
    participant = root.find('.//d:participant', ns)
    assert participant.get('is_default_profile') == 'true'
    assert participant.findtext('.//d:useBuiltinTransports', namespaces=ns) == 'false'
    assert sorted(t.text for t in participant.iterfind('.//d:userTransports/d:transport_id', ns)) == sorted(transports)
    for tag in ('data_writer', 'data_reader'):
        assert root.find(f'.//d:{tag}', ns).get('is_default_profile') == 'true', tag
