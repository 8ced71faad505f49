"""drisf_lifecycle_node: configure -> activate -> deactivate -> cleanup, outputs only while active."""

from __future__ import annotations

import time

from node_harness import Harness, TrajectoryPipeline, image_msgs, parameters, ros_context, tiny_frame
from rclpy.lifecycle import TransitionCallbackReturn
from tf2_msgs.msg import TFMessage

from drisf_ros.ros.lifecycle import DrisfLifecycleNode
from drisf_ros.ros.qos import TF_STATIC_QOS
from msg_adapters.motion import read_odometry
from msg_adapters.stamps import sec_to_ns

SUCCESS = TransitionCallbackReturn.SUCCESS


def _spin(h: Harness, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        h.executor.spin_once(timeout_sec=0.02)


def _send(h: Harness, t: float) -> None:
    h.publish(image_msgs(tiny_frame(t), sec_to_ns(t), encoding='mono8'))


def _state(node) -> str:
    return node._state_machine.current_state[1]


def test_configure_activate_deactivate_cleanup_with_outputs_only_while_active():
    pipe = TrajectoryPipeline()
    with ros_context() as ctx:
        node = DrisfLifecycleNode(context=ctx, pipeline=pipe, parameter_overrides=parameters(frames__camera='camera_left_optical'))
        h = Harness(ctx, node)
        static = []
        h.tester.create_subscription(TFMessage, '/tf_static', static.append, TF_STATIC_QOS)
        try:
            # Unconfigured: parameters only; nothing built, nothing published or subscribed.
            assert _state(node) == 'unconfigured'
            assert node.processor is None and not node.publishers_by_topic and not node.subscriptions_by_input
            assert node.get_parameter('frames.camera').value == 'camera_left_optical'

            assert node.trigger_configure() == SUCCESS and _state(node) == 'inactive'
            assert node.processor is not None and node.pipeline is pipe
            assert '~/odom' in node.publishers_by_topic and not node.subscriptions_by_input
            # Inactive: the input is not subscribed, so sets published now are never processed.
            _send(h, 1.0)
            _send(h, 1.1)
            _spin(h, 1.0)
            assert node.counter('dispatched') == 0 and not pipe.calls and not h.received['odom'] and not static

            assert node.trigger_activate() == SUCCESS and _state(node) == 'active'
            h.wait_connected()
            assert h.spin_until(lambda: static, 5.0)  # frames.camera is set: /tf_static on activate
            stamps = [2.0, 2.1, 2.2]
            for k, t in enumerate(stamps):
                _send(h, t)
                assert h.wait_sets(k + 1, timeout=20.0), f'set {k} not answered while active'
            assert h.spin_until(lambda: len(h.received['odom']) == 2, 5.0)
            assert [read_odometry(m).stamp_ns for m in h.received['odom']] == [sec_to_ns(t) for t in stamps[1:]]

            assert node.trigger_deactivate() == SUCCESS and _state(node) == 'inactive'
            assert not node.subscriptions_by_input and node._worker is None
            seen = {name: len(msgs) for name, msgs in h.received.items()}
            calls = len(pipe.calls)
            for t in (3.0, 3.1, 3.2):
                _send(h, t)
            _spin(h, 1.0)
            assert len(pipe.calls) == calls and {name: len(msgs) for name, msgs in h.received.items()} == seen

            assert node.trigger_cleanup() == SUCCESS and _state(node) == 'unconfigured'
            assert node.processor is None and node.pipeline is None and not node.publishers_by_topic
            assert node.reset_service is None and node.count_publishers('/drisf_node/odom') == 0

            # And again: a configure after cleanup gives a working node.
            assert node.trigger_configure() == SUCCESS and node.trigger_activate() == SUCCESS
            h.wait_connected()
            before = len(h.received['odom'])
            # The first messages after a fresh discovery can be lost while the reliable
            # connection settles (the cross-process TF test sees the same): send pairs until one
            # is answered, at most five times.
            for k in range(5):
                for t in (10.0 + k, 10.1 + k):
                    _send(h, t)
                if h.spin_until(lambda: len(h.received['odom']) > before, 4.0):
                    break
            assert len(h.received['odom']) > before, 'no odometry after configure -> activate again'
        finally:
            h.close()




def test_a_configure_that_cannot_build_the_pipeline_fails_and_leaves_the_node_unconfigured():
    with ros_context() as ctx:
        node = DrisfLifecycleNode(context=ctx)

        def cannot_build():
            raise RuntimeError("device 'cuda' was asked for but torch sees no CUDA device")

        node._build_pipeline = cannot_build  # what a model that cannot load does, on any machine
        try:
            assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
            assert _state(node) == 'unconfigured' and node.processor is None and not node.publishers_by_topic
        finally:
            node.destroy_node()
