"""drisf-bench live's pure parts: the playback order and the per-pair error against ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from drisf_ros.bench.live import motion_from_twist, pair_errors, playback_order
from drisf_ros.core.odometry import OPTICAL_TO_BODY


def test_playback_orders():
    assert playback_order(4, 10, 'pingpong') == [0, 1, 2, 3, 2, 1, 0, 1, 2, 3]
    assert playback_order(3, 7, 'loop') == [0, 1, 2, 0, 1, 2, 0]
    with pytest.raises(ValueError, match='at least two frames'):
        playback_order(1, 5, 'loop')
    with pytest.raises(ValueError, match="'pingpong' or 'loop'"):
        playback_order(5, 5, 'shuffle')


def _camera_pose(z: float, yaw_deg: float) -> np.ndarray:
    a = np.radians(yaw_deg)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    pose[2, 3] = z
    return pose


def test_pair_errors_against_the_ground_truth():
    gt = np.stack([_camera_pose(1.2 * k, 0.5 * k) for k in range(6)])
    x, x_inv = OPTICAL_TO_BODY, np.linalg.inv(OPTICAL_TO_BODY)
    pairs = [(0, 2), (2, 5), (5, 3)]  # the last one backwards (pingpong turns back)
    exact = [x @ np.linalg.inv(gt[a]) @ gt[b] @ x_inv for a, b in pairs]
    assert np.allclose(pair_errors(exact, pairs, gt, x), 0.0, atol=1e-9)
    # 5 cm too far along the camera's optical axis on the second pair: only that pair is off by it.
    shift = np.eye(4)
    shift[2, 3] = 0.05
    wrong = [exact[0], x @ np.linalg.inv(gt[2]) @ gt[5] @ shift @ x_inv, exact[2]]
    errors = pair_errors(wrong, pairs, gt, x)
    assert errors[0] == pytest.approx((0.0, 0.0), abs=1e-9) and errors[2] == pytest.approx((0.0, 0.0), abs=1e-9)
    assert errors[1][0] == pytest.approx(0.05, abs=1e-9) and errors[1][1] == pytest.approx(0.0, abs=1e-6)


def test_motion_from_twist_inverts_the_odometry_twist():
    import torch

    from drisf_ros.core.geometry import se3_log

    motion = OPTICAL_TO_BODY @ _camera_pose(1.3, 2.0) @ np.linalg.inv(OPTICAL_TO_BODY)
    twist = se3_log(torch.from_numpy(motion)).numpy() / 0.4
    np.testing.assert_allclose(motion_from_twist(twist, 0.4), motion, atol=1e-12)


def test_outcome_counts_pairs_failures_and_errors_from_the_statuses():
    from types import SimpleNamespace

    import torch

    from drisf_ros.bench.live import _outcome
    from drisf_ros.core.geometry import se3_log

    gt = np.stack([_camera_pose(1.2 * k, 0.0) for k in range(6)])
    x = OPTICAL_TO_BODY
    rate, base = 30.0, 1000.0
    order = [0, 1, 2, 3, 4, 5]

    def frame_of(stamp_s: float) -> int:
        return order[int(round((stamp_s - base) * rate))]

    def stamp(k: int) -> float:
        return base + k / rate

    base_motion = x @ np.linalg.inv(gt[1]) @ gt[3] @ np.linalg.inv(x)  # the pair 1 -> 3, exact
    twist = se3_log(torch.from_numpy(base_motion)).numpy() / (2 / rate)
    statuses = [
        {'stamp1': f'{stamp(1):.9f}'},  # primed
        {'stamp0': f'{stamp(1):.9f}', 'stamp1': f'{stamp(2):.9f}', 'dt': '0.0333', 'ego_ok': 'False',
         'ego_reason': 'ego_inconsistent', 'skipped_sets': '0'},
        {'stamp0': f'{stamp(1):.9f}', 'stamp1': f'{stamp(3):.9f}', 'dt': f'{2 / rate}', 'ego_ok': 'True',
         'ego_reason': 'ok', 'skipped_sets': '1'},
        {'reason': 'gap', 'stamp1': f'{stamp(5):.9f}'},
    ]
    odom = SimpleNamespace(stamp_ns=int(round(stamp(3) * 1e9)), twist=twist)
    out = _outcome(statuses, [(0.0, odom)], {'sets_received': '6', 'queue_dropped': '2', 'odometry_gaps': '1'},
                   frame_of, {odom.stamp_ns: -0.25}, gt)
    assert (out['pairs_processed'], out['odometry_messages'], out['sets_received']) == (2, 1, 6)
    assert out['resets'] == {'gap': 1} and out['ego_failures'] == {'ego_inconsistent': 1}
    assert not out['odometry_for_every_processed_set']
    assert out['error_translation_m']['max'] == pytest.approx(0.0, abs=1e-9)
    assert out['skipped_sets']['max'] == 1.0 and out['latency_ms']['p50'] == pytest.approx(250.0)
    [worst] = out['worst_odometry']  # the one message, with what it spans and how far it moved
    assert worst['frames'] == [1, 3] and worst['stamps'] == pytest.approx([stamp(1), stamp(3)])
    assert worst['moved_m'] == pytest.approx(2.4) and worst['truth_m'] == pytest.approx(2.4)
