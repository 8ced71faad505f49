"""Input faster than processing: bounded queue, counted drops, continuous odometry, flat memory."""

from __future__ import annotations

import time

import numpy as np
from node_harness import Harness, TrajectoryPipeline, camera_pose, parameters, ros_context, tiny_frame

from drisf_ros.ros.node import DrisfNode
from drisf_ros.core.odometry import OPTICAL_TO_BODY
from msg_adapters.motion import read_odometry

RATE = 30.0  # Hz, input
X = OPTICAL_TO_BODY


def _rss_mb() -> float:
    with open('/proc/self/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024
    raise AssertionError('no VmRSS in /proc/self/status')


def _stream(h: Harness, n: int, *, width: int, height: int, start: float, on_set=None) -> list[float]:
    """Publish n copies of one set at RATE Hz (wall clock and stamps), spinning in between."""
    frame = tiny_frame(0.0, width=width, height=height)
    stamps = [start + k / RATE for k in range(n)]
    h.publish_at_rate([(frame, s) for s in stamps], RATE, on_set=on_set)
    return stamps


def test_overload_keeps_the_newest_and_odometry_continuous():
    n_sets = 210
    pipe = TrajectoryPipeline(delay=0.15)  # ~6.7 sets/s at most, input 30 sets/s
    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=pipe)
        h = Harness(ctx, node, outputs={'odom': 'nav_msgs/msg/Odometry'})
        try:
            h.wait_connected()
            rss = {}

            def sample(k: int) -> None:
                if k in (60, n_sets - 1):
                    rss[k] = _rss_mb()
                assert len(node.queue) <= 1 and node.assembler.sync.pending() <= 4 * 10

            # 640x480 mono8: keeping every set would grow memory by ~90 MB over the run.
            began = time.monotonic()
            stamps = _stream(h, n_sets, width=640, height=480, start=50.0, on_set=sample)
            assert h.spin_until(node.idle, 10.0)
            elapsed = time.monotonic() - began
            n_odom = len(pipe.calls)
            assert h.spin_until(lambda: len(h.received['odom']) == n_odom, 5.0)

            # Bounded: one set waits at most; what could not be processed was dropped and counted.
            # Every set was dispatched, or else one of its messages at least was counted as never
            # joining a set (the synchroniser drops old incomplete sets when one image topic's
            # callbacks lag far behind the other's, as on a loaded machine).
            assert node.queue.max_length == 1
            processed = node.counter('sets/processed') + node.counter('sets/primed')
            dispatched = node.counter('dispatched')
            assert n_sets - node.counter('unmatched') <= dispatched <= n_sets
            assert node.queue.dropped == dispatched - processed
            # At most one 150 ms solve at a time: most of the 30 Hz input was dropped.
            assert 10 < len(pipe.calls) <= elapsed / pipe.delay + 1
            assert node.queue.dropped > n_sets / 2
            values = {kv.key: kv.value for kv in node.node_status().values}
            assert int(values['queue_dropped']) == node.queue.dropped
            assert float(values['input_rate_hz']) > 10

            # t0 is always the last processed set: pairs chain, and odometry is the true motion
            # from the first set to each processed one.
            for (_, b0), (a1, _) in zip(pipe.calls, pipe.calls[1:]):
                assert a1 == b0
            start = camera_pose(stamps[0])
            for msg in h.received['odom']:
                odom = read_odometry(msg)
                t = odom.stamp_ns / 1e9
                truth = X @ np.linalg.inv(start) @ camera_pose(t) @ np.linalg.inv(X)
                np.testing.assert_allclose(odom.pose, truth, atol=1e-6)
            assert read_odometry(h.received['odom'][-1]).pose[0, 3] > 5.0  # ~7 m driven

            # Memory flat while 150 more sets went through.
            assert rss[n_sets - 1] - rss[60] < 25.0, rss
        finally:
            h.close()


def test_rate_cap_limits_processing_by_stamps():
    pipe = TrajectoryPipeline()
    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=pipe, parameter_overrides=parameters(rate_cap=5.0))
        h = Harness(ctx, node, outputs={'odom': 'nav_msgs/msg/Odometry'})
        try:
            h.wait_connected()
            _stream(h, 31, width=64, height=32, start=10.0)
            assert h.spin_until(node.idle, 5.0)
            # 1 s of stamps at 30 Hz, capped at 5 Hz: sets at 10.0, 10.2, ..., 11.0.
            assert node.counter('dispatched') == 6 and node.counter('rate_capped') == 25
            gaps = [b - a for a, b in pipe.calls]
            assert len(gaps) == 5 and min(gaps) >= 0.2 - 1e-6
        finally:
            h.close()
