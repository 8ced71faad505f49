"""The ego prediction for a pair that skipped sets and the static world's flow it predicts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drisf_ros.core.geometry import StereoCamera, se3_exp
from drisf_ros.core.motion_prior import SolvedEgo, extrapolate, predicted_flows, static_flow

CAMERA = StereoCamera(fx=200.0, fy=200.0, cx=79.5, cy=31.5, baseline=0.5, width=160, height=64)


def _ego(xi: list[float]) -> np.ndarray:
    return se3_exp(torch.tensor(xi, dtype=torch.float64)).numpy()


def test_a_constant_twist_is_extrapolated_over_the_new_span() -> None:
    step = _ego([0.1, -0.02, 1.2, 0.003, 0.02, -0.001])  # ~a KITTI frame: 1.2 m forward, turning
    three = extrapolate(SolvedEgo(1.0, 1.1, step), 0.3)
    np.testing.assert_allclose(three, step @ step @ step, atol=1e-12)
    np.testing.assert_allclose(extrapolate(SolvedEgo(1.0, 1.1, step), 0.05) @ extrapolate(SolvedEgo(1.0, 1.1, step), 0.05),
                               step, atol=1e-12)
    with pytest.raises(ValueError, match='failed ego solve'):
        extrapolate(SolvedEgo(1.0, 1.1, None), 0.3)
    with pytest.raises(ValueError, match='positive durations'):
        extrapolate(SolvedEgo(1.0, 1.0, step), 0.3)


def test_the_static_flow_of_a_sideways_motion_is_disparity_times_the_shift_over_the_baseline() -> None:
    disparity = np.full((64, 160), 10.0, np.float32)
    disparity[:, 80:] = 20.0
    valid = np.ones_like(disparity, dtype=bool)
    valid[20:30, 40:50] = False  # a hole inside the 10 px half takes its neighbours' depth
    motion = np.eye(4)
    motion[0, 3] = 0.25  # points move 0.25 m to the right
    flow = static_flow(CAMERA, disparity, valid, motion)
    np.testing.assert_allclose(flow[..., 1], 0.0, atol=1e-4)
    np.testing.assert_allclose(flow[:, :70, 0], 10.0 * 0.25 / 0.5, atol=1e-4)
    np.testing.assert_allclose(flow[:, 90:, 0], 20.0 * 0.25 / 0.5, atol=1e-4)
    np.testing.assert_allclose(flow[20:30, 40:50, 0], 5.0, atol=1e-4)


def test_pixels_with_no_depth_anywhere_near_take_the_median_depth() -> None:
    # 300 px without depth (more than the largest fill window): the far part gets the image's median.
    camera = StereoCamera(fx=200.0, fy=200.0, cx=199.5, cy=31.5, baseline=0.5, width=400, height=64)
    disparity = np.full((64, 400), 10.0, np.float32)
    disparity[:, :30] = 20.0
    disparity[:, 100:] = 50.0  # not valid: never used
    valid = np.zeros_like(disparity, dtype=bool)
    valid[:, :100] = True
    motion = np.eye(4)
    motion[0, 3] = 0.25
    flow = static_flow(camera, disparity, valid, motion)
    np.testing.assert_allclose(flow[:, 380:, 0], 10.0 * 0.25 / 0.5, atol=1e-4)  # the valid pixels' median is 10 px
    np.testing.assert_allclose(flow[:, :20, 0], 20.0 * 0.25 / 0.5, atol=1e-4)


def test_forward_is_the_static_worlds_flow_as_the_camera_moves_and_backward_its_return() -> None:
    ego = np.eye(4)
    ego[2, 3] = 1.0  # the camera moves 1 m forward: the world comes 1 m closer, then goes back
    disparity = np.full((64, 160), 12.0, np.float32)  # z = fx b / d = 100 / 12 m
    valid = np.ones_like(disparity, dtype=bool)
    forward, backward = predicted_flows(CAMERA, ego, disparity, valid, disparity, valid)
    z, x_off = 100.0 / 12.0, 120 - CAMERA.cx
    np.testing.assert_allclose(forward[32, 120, 0], x_off / (z - 1.0), rtol=1e-4)  # expands from the centre
    np.testing.assert_allclose(backward[32, 120, 0], -x_off / (z + 1.0), rtol=1e-4)  # contracts towards it


def test_the_compiled_static_flow_is_numpy_s(monkeypatch) -> None:
    rng = np.random.default_rng(3)
    disparity = (rng.random((64, 160)) * 40 + 0.5).astype(np.float32)
    valid = rng.random((64, 160)) > 0.1
    motion = _ego([0.3, -0.05, 2.5, 0.01, 0.08, -0.02])  # far enough forward that some points pass behind
    disparity[:5, :5] = 1e-6  # depth beyond MAX_DEPTH: clamped
    got = static_flow(CAMERA, disparity, valid, motion)
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    want = static_flow(CAMERA, disparity, valid, motion)
    assert got.dtype == want.dtype == np.float32 and got.shape == (64, 160, 2)
    assert got.tobytes() == want.tobytes()
    behind = _ego([0.0, 0.0, -2e4, 0.0, 0.0, 0.0])  # everything (to MAX_DEPTH) behind the camera: no prediction
    assert not static_flow(CAMERA, disparity, valid, behind).any()
