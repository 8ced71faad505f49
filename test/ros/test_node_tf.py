"""TF from the node as its own process: /tf_static (base_link -> camera, the extrinsic) arrives
before any image is sent, and /tf (odom -> base_link) equals ~/odom's pose, one per odometry
message; subscribed with the real tf2_msgs type and tf2's QoS."""

from __future__ import annotations

import os
import subprocess
import time

import numpy as np
import pytest
import rclpy
from node_harness import domain_id, image_msgs
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from drisf_ros.bench.live import interrupt, node_command
from drisf_ros.synthetic import make_sequence
from msg_adapters.factory import RCLPY_TYPES
from msg_adapters.motion import read_odometry
from msg_adapters.rotation import quaternion_to_matrix
from msg_adapters.stamps import sec_to_ns
from msg_adapters.tf import read_tf_message

CAMERA = 'camera_left_optical'
TRANSLATION = [1.5, 0.0, 1.2]
QUATERNION = [-0.5, 0.5, -0.5, 0.5]
# tf2's own profiles: a static listener is reliable + transient-local (it gets the latched message).
STATIC_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def extrinsic() -> np.ndarray:
    x = np.eye(4)
    x[:3, :3] = quaternion_to_matrix(QUATERNION)
    x[:3, 3] = TRANSLATION
    return x


class NodeProcess:
    """``drisf_node`` as its own process on a private domain, and a tester node beside it."""

    def __init__(self, tmp_path, ros_args: list[str]) -> None:
        self.domain = domain_id()
        self.log_path = tmp_path / 'node.log'
        self._log = self.log_path.open('w')
        cmd = node_command([]) + ros_args
        self.proc = subprocess.Popen(cmd, env={**os.environ, 'ROS_DOMAIN_ID': str(self.domain)}, stdout=self._log,
                                     stderr=subprocess.STDOUT)
        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx, domain_id=self.domain)
        self.tester = rclpy.create_node('drisf_tf_tester', context=self.ctx)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.tester)

    def log(self) -> str:
        return self.log_path.read_text()

    def spin_until(self, pred, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not pred():
            assert self.proc.poll() is None, f'node exited with {self.proc.returncode}:\n{self.log()}'
            self.executor.spin_once(timeout_sec=0.05)
        return pred()

    def close(self) -> int:
        code = interrupt(self.proc, timeout=15.0)
        self._log.close()
        self.executor.shutdown()
        self.tester.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        return code


@pytest.fixture
def node(tmp_path):
    params = ['stereo:=sgbm', 'instances:=none', 'solver.max_iterations:=5', 'solver.ransac_restarts:=1',
              'solver.ransac_hypotheses:=32', f'frames.camera:={CAMERA}',
              f'extrinsic.translation:=[{", ".join(map(str, TRANSLATION))}]']
    proc = NodeProcess(tmp_path, [a for p in params for a in ('-p', p)])
    try:
        yield proc
    finally:
        proc.close()


def stereo_publishers(tester):
    image, info = RCLPY_TYPES['sensor_msgs/msg/Image'], RCLPY_TYPES['sensor_msgs/msg/CameraInfo']
    return [tester.create_publisher(t, name, 10) for t, name in (
        (image, 'left/image_rect'), (image, 'right/image_rect'), (info, 'left/camera_info'), (info, 'right/camera_info'))]


def test_tf_chain_cross_process(node):
    from tf2_msgs.msg import TFMessage

    seq = make_sequence(3, width=320, height=96, seed=3, n_cars=2)
    t = node.tester
    static, dynamic, odoms = [], [], []
    # Subscribed late on purpose for /tf_static: transient-local hands the node's one message over.
    statuses = []  # the node's status of every set it processed
    subs = [t.create_subscription(TFMessage, '/tf', dynamic.append, TF_QOS),
            t.create_subscription(RCLPY_TYPES['nav_msgs/msg/Odometry'], '/drisf_node/odom', odoms.append, 10),
            t.create_subscription(RCLPY_TYPES['diagnostic_msgs/msg/DiagnosticArray'], '/drisf_node/status',
                                  lambda m: statuses.extend(s for s in m.status if s.name.endswith('scene flow pair')), 10)]
    pubs = stereo_publishers(t)
    assert node.spin_until(lambda: all(s.get_publisher_count() for s in subs), 60.0), f'node not discovered:\n{node.log()}'
    t.create_subscription(TFMessage, '/tf_static', static.append, STATIC_QOS)
    # Before any image: the static transform, with the child frame of the parameter.
    assert node.spin_until(lambda: static, 20.0), f'no /tf_static before any image:\n{node.log()}'
    assert node.spin_until(lambda: all(p.get_subscription_count() for p in pubs), 20.0)
    (st,) = read_tf_message(static[0])
    assert (st.parent, st.child) == ('base_link', CAMERA)
    np.testing.assert_allclose(st.matrix, extrinsic(), atol=1e-12)

    stamps = []
    for k, frame in enumerate(seq.frames):
        stamps.append(sec_to_ns(1000.0 + 0.1 * k))
        msgs = image_msgs(frame, stamps[-1])
        for attempt in range(5 if k == 0 else 1):
            # The first set again (same stamp) until the node answers it: a set published while the
            # node is still matching our publishers can be lost (volatile), which is not under test.
            for pub, msg in zip(pubs, msgs):
                pub.publish(msg)
            if node.spin_until(lambda k=k: len(statuses) > k, 90.0 if k else 5.0 * (attempt + 1)):
                break
        assert len(statuses) == k + 1, f'set {k} not answered:\n{node.log()}'
    assert node.spin_until(lambda: len(dynamic) >= 2 and len(odoms) >= 2, 10.0)
    assert node.spin_until(lambda: False, 0.5) is False  # nothing more arrives
    assert len(dynamic) == len(odoms) == 2 and len(static) == 1  # sent once: the frame never changed
    for msg, odom_msg in zip(dynamic, odoms):
        (tf,) = read_tf_message(msg)
        odom = read_odometry(odom_msg)
        assert (tf.parent, tf.child, tf.stamp_ns) == ('odom', 'base_link', odom.stamp_ns)
        np.testing.assert_allclose(tf.matrix, odom.pose, atol=1e-9)
        # The chain odom -> base_link -> camera: the camera's pose in odom; the first set's camera
        # (at odom @ X) is where odometry starts, the later one ~1 m ahead along its optical axis.
        camera = tf.matrix @ st.matrix
        ahead = np.linalg.inv(extrinsic()) @ camera
        assert ahead[2, 3] > 0.5 and abs(ahead[0, 3]) < 0.5
    assert [read_odometry(m).stamp_ns for m in odoms] == stamps[1:]
