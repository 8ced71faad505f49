"""core.sparse_ego: the background's motion from sparse matches and the t0 depth (PnP), with a
covariance in the solver's convention (left tangent of T, i.e. the ego motion's right tangent)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from drisf_ros.core.geometry import StereoCamera, se3_exp, se3_inverse, se3_log
from drisf_ros.core.sparse_ego import (OK, PNP_FAILED, TOO_FEW_INLIERS, TOO_FEW_MATCHES, SparseEgoConfig,
                                       match_points, points_at, predicted_pixels, solve_sparse_ego)

CAM = StereoCamera(fx=720.0, fy=720.0, cx=620.0, cy=187.0, baseline=0.54, width=1240, height=375)
# A car 12 m forward with a slight turn over the pair (ten KITTI frames): X1 = T X0.
EGO = se3_exp(torch.tensor([0.1, -0.2, 12.0, 0.01, 0.02, -0.005], dtype=torch.float64))
T = se3_inverse(EGO).numpy()


def _scene(rng: np.random.Generator, n: int, *, pixel_noise: float = 0.0, disparity_noise: float = 0.0,
           outliers: float = 0.0, motion: np.ndarray = T) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n matches of static points 15-60 m ahead that stay in view under ``motion``, the first
    view's disparity map under their (integer) pixels there, and its validity; a share of them
    matched to random pixels in the second view."""
    disparity = np.zeros((CAM.height, CAM.width), np.float32)
    rows = []
    while len(rows) < n:
        u0, v0 = rng.integers(100, CAM.width - 100), rng.integers(60, CAM.height - 60)
        z = rng.uniform(15.0, 60.0)
        x0 = np.array([(u0 - CAM.cx) * z / CAM.fx, (v0 - CAM.cy) * z / CAM.fy, z])
        y = motion[:3, :3] @ x0 + motion[:3, 3]
        u1, v1 = CAM.fx * y[0] / y[2] + CAM.cx, CAM.fy * y[1] / y[2] + CAM.cy
        if y[2] <= 1 or not (0 <= u1 < CAM.width and 0 <= v1 < CAM.height) or disparity[v0, u0] > 0:
            continue
        disparity[v0, u0] = CAM.fxb / z + rng.normal(0.0, disparity_noise)
        rows.append([u0, v0, u1 + rng.normal(0.0, pixel_noise), v1 + rng.normal(0.0, pixel_noise)])
    matches = np.array(rows)
    bad = rng.random(n) < outliers
    matches[bad, 2] = rng.uniform(0, CAM.width, bad.sum())
    matches[bad, 3] = rng.uniform(0, CAM.height, bad.sum())
    return matches, disparity, disparity > 0


def test_a_twelve_metre_motion_is_recovered_from_matches_with_a_third_wrong():
    rng = np.random.default_rng(0)
    matches, disparity, valid = _scene(rng, 300, pixel_noise=0.3, disparity_noise=0.1, outliers=0.33)
    result = solve_sparse_ego(CAM, matches, disparity, valid)
    assert result.ok and result.reason == OK
    # The right ones (about two thirds; far points' depth noise puts some over the 2 px threshold).
    assert result.matches == 300 and 120 <= result.inliers <= 215
    np.testing.assert_allclose(result.motion[:3, 3], T[:3, 3], atol=0.1)
    np.testing.assert_allclose(result.motion[:3, :3], T[:3, :3], atol=2e-3)
    assert np.all(np.linalg.eigvalsh(result.covariance) > 0)


def test_the_covariance_describes_the_errors_its_noise_model_makes():
    """Pixel noise 0.5 px and disparity noise 0.5 px (the default model): over 40 draws the
    normalised squared error of the motion averages the tangent's dimension, 6."""
    rng = np.random.default_rng(1)
    nees = []
    for _ in range(40):
        matches, disparity, valid = _scene(rng, 120, pixel_noise=0.5, disparity_noise=0.5)
        result = solve_sparse_ego(CAM, matches, disparity, valid)
        assert result.ok
        # T_true = exp(d) T_est: d in the left tangent of T.
        d = se3_log(torch.as_tensor(T @ np.linalg.inv(result.motion))).numpy()
        nees.append(float(d @ np.linalg.solve(result.covariance, d)))
    assert 3.0 < np.mean(nees) < 9.0, np.mean(nees)


def test_larger_residuals_than_the_model_grow_the_covariance():
    """Pixel noise 0.5 px (the model's) and a precise depth: nearly every match is an inlier, and
    most still are after 1 px more noise at t1, so the two covariances differ by the variance
    factor, not by which matches the threshold kept."""
    rng = np.random.default_rng(2)
    matches, disparity, valid = _scene(rng, 150, pixel_noise=0.5, disparity_noise=0.05)
    model = solve_sparse_ego(CAM, matches, disparity, valid)
    noisy = solve_sparse_ego(CAM, matches + np.c_[np.zeros((150, 2)), rng.normal(0, 1.0, (150, 2))], disparity, valid)
    assert model.ok and noisy.ok and model.inliers > 130 and noisy.inliers > 100, (model.inliers, noisy.inliers)
    assert np.trace(noisy.covariance) > 1.5 * np.trace(model.covariance)


def test_keypoints_found_at_half_scale_count_as_twice_as_uncertain():
    """feature_scale 0.5 makes the model's pixel sigma 1 px: with keypoints that good (1 px noise)
    the motion's NEES over 40 draws averages ~6; and on precise matches, whose residuals leave the
    model as it is, the covariance is the larger (its pixel term four times the full scale's, the rest the same)."""
    rng = np.random.default_rng(5)
    half_scale = SparseEgoConfig(feature_scale=0.5, reprojection_px=4.0)
    nees = []
    for _ in range(40):
        matches, disparity, valid = _scene(rng, 120, pixel_noise=1.0, disparity_noise=0.5)
        result = solve_sparse_ego(CAM, matches, disparity, valid, half_scale)
        assert result.ok
        nees.append(_nees(T, result))
    assert 3.0 < np.mean(nees) < 9.0, np.mean(nees)
    matches, disparity, valid = _scene(rng, 150, pixel_noise=0.2, disparity_noise=0.02)
    # (A model of precise depths too, so that the pixel term is most of the covariance.)
    full = solve_sparse_ego(CAM, matches, disparity, valid, SparseEgoConfig(disparity_sigma_px=0.02))
    half = solve_sparse_ego(CAM, matches, disparity, valid, SparseEgoConfig(disparity_sigma_px=0.02, feature_scale=0.5))
    assert full.ok and half.ok and full.inliers == half.inliers
    assert 2.0 * np.trace(full.covariance) < np.trace(half.covariance) < 4.01 * np.trace(full.covariance)
    with pytest.raises(ValueError, match='feature_scale must be in'):
        SparseEgoConfig(feature_scale=1.5)


def _nees(truth: np.ndarray, result) -> float:
    # T_true = exp(d) T_est: d in the left tangent of T.
    d = se3_log(torch.as_tensor(truth @ np.linalg.inv(result.motion))).numpy()
    return float(d @ np.linalg.solve(result.covariance, d))


def test_the_reverse_problem_gives_t_and_its_covariance_where_only_t1_has_a_depth():
    """Matches whose depth is known at t1 only: the t1 points and t0 pixels give T^-1, returned
    as T with its covariance carried over (the same error test as the forward one above)."""
    rng = np.random.default_rng(6)
    no_depth = np.zeros((CAM.height, CAM.width), np.float32)
    nees = []
    for _ in range(40):
        reverse, disparity1, valid1 = _scene(rng, 120, pixel_noise=0.5, disparity_noise=0.5, motion=np.linalg.inv(T))
        matches = reverse[:, [2, 3, 0, 1]]
        assert solve_sparse_ego(CAM, matches, no_depth, no_depth > 0).reason == TOO_FEW_MATCHES
        result = solve_sparse_ego(CAM, matches, no_depth, no_depth > 0, None, disparity1, valid1)
        assert result.ok and result.reverse and result.matches == 120
        nees.append(_nees(T, result))
    np.testing.assert_allclose(result.motion[:3, 3], T[:3, 3], atol=0.2)
    assert 3.0 < np.mean(nees) < 9.0, np.mean(nees)


def test_with_both_depths_the_better_supported_direction_is_kept():
    """Far t0 points with noisy depth (1 px) reproject pixels off at t1 after 12 m forward: too
    few agree for the forward problem. Their t1 depth (nearer, precise here) gives the reverse
    problem the support it needs, and the motion."""
    rng = np.random.default_rng(7)
    matches, clean0, valid0 = _scene(rng, 200, pixel_noise=0.3)
    points0 = match_points(CAM, matches, clean0, valid0)[0]
    z1 = (points0 @ T[:3, :3].T + T[:3, 3])[:, 2]
    disparity1 = np.zeros_like(clean0)
    disparity1[np.rint(matches[:, 3]).astype(int), np.rint(matches[:, 2]).astype(int)] = CAM.fxb / z1
    disparity0 = np.where(valid0, clean0 + rng.normal(0.0, 1.0, clean0.shape), 0.0).astype(np.float32)
    forward = solve_sparse_ego(CAM, matches, disparity0, valid0)
    assert not forward.ok and forward.reason == TOO_FEW_INLIERS and not forward.reverse
    both = solve_sparse_ego(CAM, matches, disparity0, valid0, None, disparity1, disparity1 > 0)
    assert both.ok and both.reverse and both.inliers > 2 * forward.inliers
    np.testing.assert_allclose(both.motion[:3, 3], T[:3, 3], atol=0.05)
    np.testing.assert_allclose(both.motion[:3, :3], T[:3, :3], atol=1e-3)
    # No t1 depth at all: the forward result, unchanged; a clean t0 depth: the forward problem
    # has every match and is kept.
    none = solve_sparse_ego(CAM, matches, disparity0, valid0, None, np.zeros_like(disparity0), np.zeros_like(valid0))
    assert (none.ok, none.reason, none.inliers, none.reverse) == (forward.ok, forward.reason, forward.inliers, False)
    clean = solve_sparse_ego(CAM, matches, clean0, valid0, None, disparity1, disparity1 > 0)
    assert clean.ok and not clean.reverse and clean.inliers == 200


def test_matches_without_a_t0_depth_are_left_out():
    rng = np.random.default_rng(3)
    matches, disparity, valid = _scene(rng, 60)
    valid[matches[:20, 1].astype(int), matches[:20, 0].astype(int)] = False
    outside = np.array([[-5.0, 10.0, 3.0, 4.0], [np.nan, 1.0, 2.0, 3.0]])
    points, pixels, disparities = match_points(CAM, np.vstack([matches, outside]), disparity, valid)
    assert len(points) == len(pixels) == len(disparities) == 40
    np.testing.assert_allclose(pixels, matches[20:, 2:])
    np.testing.assert_allclose(points[:, 2], CAM.fxb / disparity[matches[20:, 1].astype(int), matches[20:, 0].astype(int)])


def test_predicted_pixels_follow_the_motion_where_there_is_a_depth():
    rng = np.random.default_rng(8)
    matches, disparity, valid = _scene(rng, 30)
    pixels = np.vstack([matches[:, :2], [[5.0, 5.0], [np.nan, 3.0], [-40.0, 10.0]]])  # no depth, NaN, outside
    predicted = predicted_pixels(CAM, T, pixels, disparity, valid)
    np.testing.assert_allclose(predicted[:30], matches[:, 2:], atol=1e-3)  # (the map holds float32)
    assert np.isnan(predicted[30:]).all()
    points = points_at(CAM, pixels, disparity, valid)
    np.testing.assert_allclose(points[:30, 2], CAM.fxb / disparity[matches[:, 1].astype(int), matches[:, 0].astype(int)])
    assert np.isnan(points[30:]).all()
    # A motion that puts the point behind the camera predicts nothing.
    back = np.eye(4)
    back[2, 3] = -100.0
    assert np.isnan(predicted_pixels(CAM, back, pixels[:30], disparity, valid)).all()


def test_too_little_support_is_a_failure_with_its_reason():
    rng = np.random.default_rng(4)
    matches, disparity, valid = _scene(rng, 15)
    few = solve_sparse_ego(CAM, matches, disparity, valid)
    assert not few.ok and few.reason == TOO_FEW_MATCHES and few.matches == 15 and few.covariance is None
    np.testing.assert_array_equal(few.motion, np.eye(4))
    # Every match wrong: nothing agrees with any motion.
    matches, disparity, valid = _scene(rng, 200, outliers=1.0)
    wrong = solve_sparse_ego(CAM, matches, disparity, valid)
    assert not wrong.ok and wrong.reason in (TOO_FEW_INLIERS, PNP_FAILED), wrong


def test_an_opencv_refusal_is_a_failure_not_an_exception(monkeypatch):
    rng = np.random.default_rng(5)
    matches, disparity, valid = _scene(rng, 60)

    def refuse(*args, **kwargs):
        raise cv2.error('degenerate point configuration')

    monkeypatch.setattr(cv2, 'solvePnPRansac', refuse)
    result = solve_sparse_ego(CAM, matches, disparity, valid)
    assert not result.ok and result.reason == PNP_FAILED and result.matches == 60


def test_a_bad_configuration_is_refused_with_what_is_wrong():
    with pytest.raises(ValueError, match='reprojection_px and pixel_sigma_px must be > 0'):
        SparseEgoConfig(reprojection_px=0.0)
    with pytest.raises(ValueError, match='need min_inliers >= 4'):
        SparseEgoConfig(min_inliers=3)
    with pytest.raises(ValueError, match='need hypothesis_min_inliers >= 4, guided_radius_px >= 0 and guided_ratio in'):
        SparseEgoConfig(guided_ratio=1.5)
    rough = SparseEgoConfig().for_hypothesis()
    assert (rough.min_inliers, rough.min_inlier_share) == (8, 0.0)
