"""A node slower than max_gap per pair: its own backlog is never taken for a gap in the input."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
import torch
from node_harness import Harness, TrajectoryPipeline, fast_pipeline, parameters, ros_context, status_values, tiny_frame

from drisf_ros.core.geometry import rotation_angle
from drisf_ros.core.odometry import OPTICAL_TO_BODY
from drisf_ros.core.solver import SolverConfig
from drisf_ros.ros.node import DrisfNode
from msg_adapters.motion import read_odometry
from msg_adapters.stamps import sec_to_ns

RATE = 30.0  # Hz, input (wall clock and stamps)
PAIR_S = 1.5  # each pair takes this long, 1.5 x max_gap
# Per-pair error budget of this pipeline on this sequence at a 1.5 m span (measured: <= 7 mm,
# <= 0.03 deg a pair); the end pose must be within it times the number of pairs.
BUDGET_M, BUDGET_DEG = 0.02, 0.2


class Slowed:
    """The real pipeline, every step stretched to ``seconds`` (an injected delay around it)."""

    def __init__(self, pipeline: Any, seconds: float) -> None:
        self._pipeline = pipeline
        self.seconds = seconds

    def step(self, frame0: Any, frame1: Any, next_frame: Any = None) -> Any:
        start = time.monotonic()
        result = self._pipeline.step(frame0, frame1, next_frame)
        time.sleep(max(0.0, self.seconds - (time.monotonic() - start)))
        return result

    def __getattr__(self, name: str) -> Any:
        return getattr(self._pipeline, name)


@pytest.fixture(scope='module')
def slow_street():
    from drisf_ros.synthetic import make_sequence

    # 7.5 s of a 30 Hz camera at 1 m/s: each 1.5 s pair spans 45 sets and 1.5 m.
    return make_sequence(226, width=256, height=96, seed=4, n_cars=0, n_parked=0, dt=1 / RATE, ego_speed=1.0,
                         colour=False)


def test_a_node_slower_than_max_gap_pairs_every_set_and_follows_the_ground_truth(slow_street):
    seq = slow_street
    pipe = Slowed(fast_pipeline(solver=SolverConfig()), PAIR_S)
    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=pipe, parameter_overrides=parameters(max_gap=1.0))
        h = Harness(ctx, node, outputs={'odom': 'nav_msgs/msg/Odometry'})
        try:
            h.wait_connected()
            stamps = [float(s) for s in seq.stamps]
            h.publish_at_rate(list(zip(seq.frames, stamps)), RATE)
            assert h.spin_until(node.idle, 3 * PAIR_S)
            pairs = node.counter('pairs')
            assert h.spin_until(lambda: len(h.received['odom']) == pairs, 5.0)
            # No reset for the node's own slowness; every processed set after the first gave odometry.
            assert node.counter('resets') == 0 and node.counter('odometry_gaps') == 0
            assert pairs >= 4 and node.counter('sets/processed') == pairs and node.counter('sets/primed') == 1
            values = status_values(node.node_status())
            # Nearly every set was received: on this loaded 2-core machine DDS may lose a few
            # messages (a full test run once lost 5 of 226 sets), and a set whose message the
            # synchroniser could not match shows as counted ('unmatched'); a node that stopped
            # taking input would fail this by far.
            received = int(values['sets_received'])
            assert 0.95 * len(stamps) - node.counter('unmatched') <= received <= len(stamps)
            assert int(values['skipped_sets']) == int(values['queue_dropped']) > 30 * pairs
            # The newest set was paired once the input stopped.
            odoms = [read_odometry(m) for m in h.received['odom']]
            assert odoms[-1].stamp_ns >= sec_to_ns(stamps[-3])
            # The integrated pose is the true motion from the first set, within the budget.
            k = int(round(odoms[-1].stamp_ns / 1e9 * RATE))
            truth = OPTICAL_TO_BODY @ seq.poses[k] @ np.linalg.inv(OPTICAL_TO_BODY)
            err = np.linalg.inv(truth) @ odoms[-1].pose
            assert np.linalg.norm(truth[:3, 3]) > 6.0  # the car really drove
            assert np.linalg.norm(err[:3, 3]) < BUDGET_M * pairs
            assert np.degrees(float(rotation_angle(torch.from_numpy(err)))) < BUDGET_DEG * pairs
        finally:
            h.close()


def test_a_real_input_gap_and_a_jump_back_still_reset():
    pipe = TrajectoryPipeline()
    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=pipe, parameter_overrides=parameters(max_gap=0.5))
        h = Harness(ctx, node, outputs={'odom': 'nav_msgs/msg/Odometry'})
        try:
            h.wait_connected()
            frame = tiny_frame(0.0)
            # 10.0 .. 10.3, the client pauses 1 s (stamps too), 11.3 .. 11.5, then the log loops.
            stamps = [10.0, 10.1, 10.2, 10.3, 11.3, 11.4, 11.5, 10.0, 10.1]
            for s in stamps:
                h.publish_at_rate([(frame, s)], RATE)
                assert h.spin_until(node.idle, 5.0)
            assert node.counter('input_gaps') == 1 and node.counter('time_jumps') == 1
            assert node.counter('reset/gap') == 1 and node.counter('reset/stamp_backwards') == 1
            assert node.counter('odometry_gaps') == 2
            values = status_values(node.node_status())
            assert values['reset/gap'] == '1' and values['odometry_gaps'] == '2'
            assert 'gap longer than max_gap' in node.last_warning['reset/gap']
        finally:
            h.close()
