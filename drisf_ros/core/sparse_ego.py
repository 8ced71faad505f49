"""The ego motion from sparse feature matches and the t0 stereo depth, for pairs the dense solve
cannot bridge.

When t0 -> t1 spans many camera frames (a node slower than its camera pairs t0 with the newest
set), the dense flow finds a few per cent of its pixels (DIS at 100+ px displacements, with or
without a predicted start) and the background's RANSAC settles near standing still: on the shared
odometry sequence, three of five pairs ten frames (12 m) apart failed. Scale-invariant feature
matches still relate the two views there; with the t0 depth under each match, a perspective-n-point
RANSAC (OpenCV's AP3P on four-point samples, then Levenberg-Marquardt on the inliers) recovers the
motion to a few per cent of it. (EPnP's five-point samples, at the 20-25 % inliers of such pairs,
were all-inlier too rarely for 500 iterations: a motion 28 m off won where the true one had 13
inliers.) Where the t1 depth is known too, the reverse problem (t1 points, t0 pixels) is solved
as well and the better-supported of the two kept: a car driving forward sees the world nearer at
t1, where stereo depth is several times more precise, and a far t0 point's depth error moves its
t1 reprojection by many pixels (docs/results.md has the measurement). This is the fallback the pipeline takes for such a pair (pipeline.SceneFlowPipeline):
the motion, with a covariance from the inliers' reprojection geometry, so the odometry keeps the
car's motion instead of a gap.

Conventions as the solver's (docs/conventions.md): the returned motion T is the background's
point motion (X_cam1 = T X_cam0; the ego motion is T^-1) and the covariance is in T's left
tangent [tau, phi], i.e. the ego motion's right tangent. numpy + OpenCV, no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import torch

from drisf_ros.core.geometry import StereoCamera, adjoint

OK = 'ok'
# The ego status reason of a pair whose ego motion is the sparse one (the dense solve failed).
SPARSE_EGO = 'sparse_ego'
TOO_FEW_MATCHES = 'too_few_matches'
PNP_FAILED = 'pnp_failed'
TOO_FEW_INLIERS = 'too_few_inliers'
DEGENERATE = 'degenerate'


@dataclass(frozen=True)
class SparseEgoConfig:
    """``reprojection_px``: RANSAC's inlier threshold at t1, ``iterations`` its most samples (it
    stops once ``confidence`` says an all-inlier sample was drawn). ``min_inliers`` and
    ``min_inlier_share`` (of the matches with a t0 depth): the support a motion needs (a moving
    vehicle that fills the view can hold a few dozen matches of its own; the static world, in the
    majority, wins). ``pixel_sigma_px`` (a keypoint's localisation) and ``disparity_sigma_px``
    (the stereo noise each match's 3D point carries) model one match's reprojection error for the
    covariance; where the inliers' residuals are larger than that model says, the covariance grows
    with them (the variance factor), never shrinks below it.

    Guided matching, where the matches give no motion: a rough motion (one with at least
    ``hypothesis_min_inliers`` of them, any share; or else the pipeline's constant-velocity
    prediction) predicts where each keypoint of the view that sees the scene farther lands in the
    other; those of its 16 nearest descriptors in the other image that lie within
    ``guided_radius_px`` there are its candidates (cues.matches.guided_matches), the nearest of
    them passes the ratio test ``guided_ratio`` against the next (a lone candidate passes), and
    the motion is solved again on those matches with the thresholds above. ``guided_radius_px`` 0 turns it
    off. Far apart views keep few mutual ratio-test matches out of thousands of keypoints (~50
    of 4000, 20 frames apart on the shared sequence), while a rough motion tells which of the
    rest can be right.

    ``feature_scale``: the SIFT keypoints are detected on the images scaled by this (the fast
    profile: 0.5, ~4x cheaper; docs/results.md, "SIFT at half scale in the fast profile"); their
    localisation is then ``pixel_sigma_px / feature_scale`` of the full image's pixels."""

    enabled: bool = True
    reprojection_px: float = 2.0
    iterations: int = 2000
    confidence: float = 0.999
    min_inliers: int = 20
    min_inlier_share: float = 0.2
    pixel_sigma_px: float = 0.5
    disparity_sigma_px: float = 0.5
    hypothesis_min_inliers: int = 8
    guided_radius_px: float = 20.0
    guided_ratio: float = 0.8
    feature_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0 < self.feature_scale <= 1:
            msg = f'feature_scale must be in (0, 1], got {self.feature_scale}'
            raise ValueError(msg)
        if not self.reprojection_px > 0 or not self.pixel_sigma_px > 0 or self.disparity_sigma_px < 0:
            msg = (f'reprojection_px and pixel_sigma_px must be > 0 and disparity_sigma_px >= 0, got '
                   f'{self.reprojection_px}, {self.pixel_sigma_px}, {self.disparity_sigma_px}')
            raise ValueError(msg)
        if self.min_inliers < 4 or self.iterations < 1 or not 0 <= self.min_inlier_share <= 1:
            msg = (f'need min_inliers >= 4, iterations >= 1 and min_inlier_share in [0, 1], got '
                   f'{self.min_inliers}, {self.iterations}, {self.min_inlier_share}')
            raise ValueError(msg)
        if self.hypothesis_min_inliers < 4 or self.guided_radius_px < 0 or not 0 < self.guided_ratio <= 1:
            msg = (f'need hypothesis_min_inliers >= 4, guided_radius_px >= 0 and guided_ratio in (0, 1], got '
                   f'{self.hypothesis_min_inliers}, {self.guided_radius_px}, {self.guided_ratio}')
            raise ValueError(msg)

    def for_hypothesis(self) -> SparseEgoConfig:
        """The thresholds of the guided matching's rough motion (hypothesis_min_inliers, any share)."""
        return replace(self, min_inliers=self.hypothesis_min_inliers, min_inlier_share=0.0)


@dataclass(frozen=True)
class SparseEgo:
    """What :func:`solve_sparse_ego` found: ``motion`` T (4, 4, X_cam1 = T X_cam0) and its (6, 6)
    covariance (left tangent [tau, phi] of T); identity and None where not ``ok``."""

    ok: bool
    reason: str
    motion: np.ndarray = field(default_factory=lambda: np.eye(4))
    covariance: np.ndarray | None = None
    matches: int = 0  # matches with a depth in the view the motion was solved from
    inliers: int = 0
    reverse: bool = False  # solved from the t1 depth (t1 points, t0 pixels)
    guided: bool = False  # solved on guided matches (SparseEgoConfig)


def points_at(camera: StereoCamera, pixels: np.ndarray, disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(N, 2) pixels [u, v] -> (N, 3) camera points from the disparity at each pixel's nearest
    grid pixel (the ray through the pixel itself); NaN rows where there is no valid, positive
    disparity (or the pixel is outside the image or not finite)."""
    return _points_and_disparities(camera, pixels, disparity, valid)[0]


def _points_and_disparities(camera: StereoCamera, pixels: np.ndarray, disparity: np.ndarray,
                            valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """points_at, and the disparity under each pixel (NaN where none)."""
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    h, w = disparity.shape
    finite = np.isfinite(px).all(axis=1)
    col = np.rint(np.where(finite, px[:, 0], -1)).astype(np.int64)
    row = np.rint(np.where(finite, px[:, 1], -1)).astype(np.int64)
    inside = finite & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    d = np.full(len(px), np.nan)
    d[inside] = np.where(valid[row[inside], col[inside]], disparity[row[inside], col[inside]], np.nan)
    d[~(d > 0)] = np.nan
    z = camera.fxb / d
    points = np.stack([(px[:, 0] - camera.cx) * z / camera.fx, (px[:, 1] - camera.cy) * z / camera.fy, z], axis=1)
    return points, d


def predicted_pixels(camera: StereoCamera, motion: np.ndarray, pixels: np.ndarray, disparity: np.ndarray,
                     valid: np.ndarray) -> np.ndarray:
    """Where ``pixels`` (N, 2) of one view land in the other under ``motion`` (X_other = motion X),
    from this view's disparity; NaN rows where there is no depth or the point ends behind the camera."""
    y = points_at(camera, pixels, disparity, valid) @ motion[:3, :3].T + motion[:3, 3]
    with np.errstate(invalid='ignore', divide='ignore'):
        out = _project(camera, y)
        out[~(y[:, 2] > 1e-3)] = np.nan
    return out


def match_points(camera: StereoCamera, matches: np.ndarray, disparity0: np.ndarray,
                 valid0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 4) matches [u0, v0, u1, v1] -> (3D t0 points (M, 3), their t1 pixels (M, 2), their t0
    disparities (M,)) for the matches whose t0 pixel (nearest) has a valid, positive disparity."""
    m = np.asarray(matches, dtype=np.float64).reshape(-1, 4)
    m = m[np.isfinite(m).all(axis=1)]
    points, d = _points_and_disparities(camera, m[:, :2], disparity0, valid0)
    good = np.isfinite(d)
    return points[good], m[good, 2:4].copy(), d[good]


def _projection_jacobian(camera: StereoCamera, y: np.ndarray) -> np.ndarray:
    """(M, 2, 3) d pi / d Y at camera points Y (M, 3)."""
    x, yy, z = y[:, 0], y[:, 1], y[:, 2]
    jac = np.zeros((len(y), 2, 3))
    jac[:, 0, 0] = camera.fx / z
    jac[:, 0, 2] = -camera.fx * x / z**2
    jac[:, 1, 1] = camera.fy / z
    jac[:, 1, 2] = -camera.fy * yy / z**2
    return jac


def _project(camera: StereoCamera, y: np.ndarray) -> np.ndarray:
    return np.stack([camera.fx * y[:, 0] / y[:, 2] + camera.cx, camera.fy * y[:, 1] / y[:, 2] + camera.cy], axis=1)


def reprojection_covariance(camera: StereoCamera, motion: np.ndarray, points: np.ndarray, pixels: np.ndarray,
                            disparities: np.ndarray, config: SparseEgoConfig) -> np.ndarray | None:
    """(6, 6) covariance of T's left tangent from the matches (points (M, 3) at t0, their t1
    pixels, their t0 disparities), for the estimator :func:`solve_sparse_ego` computes (least
    squares on the plain reprojection errors): the sandwich A^-1 (sum_i J_i^T S_i J_i) A^-1 with
    A = sum_i J_i^T J_i, J_i the reprojection's Jacobian in [tau, phi] and S_i = pixel_sigma^2 I
    + disparity_sigma^2 g_i g_i^T the error model of one match (g_i: how its reprojection moves
    with its disparity; a far point's depth noise dominates), times the variance factor
    max(1, chi^2 / (2M - 6)) with chi^2 = sum_i r_i^T S_i^-1 r_i. None when A is singular."""
    rot, t = motion[:3, :3], motion[:3, 3]
    y = points @ rot.T + t
    if len(y) < 4 or not (y[:, 2] > 0).all():
        return None
    p_jac = _projection_jacobian(camera, y)
    skew = np.zeros((len(y), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -y[:, 2], y[:, 1], -y[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = y[:, 2], -y[:, 1], y[:, 0]
    # exp(delta) Y ~ Y + tau + phi x Y = Y + tau - [Y]x phi.
    j_pose = np.concatenate([p_jac, -p_jac @ skew], axis=2)  # (M, 2, 6)
    # X0 = fxb / d * ray: dX0/dd = -X0 / d.
    g = (p_jac @ (rot @ (-points / disparities[:, None]).T).T[:, :, None])[:, :, 0]  # (M, 2)
    pixel_sigma = config.pixel_sigma_px / config.feature_scale
    s = pixel_sigma**2 * np.eye(2)[None] + config.disparity_sigma_px**2 * g[:, :, None] * g[:, None, :]
    bread = np.einsum('mai,maj->ij', j_pose, j_pose)
    if not np.isfinite(bread).all() or np.linalg.cond(bread) > 1e12:
        return None
    bread_inv = np.linalg.inv(bread)
    meat = np.einsum('mai,mab,mbj->ij', j_pose, s, j_pose)
    r = _project(camera, y) - pixels
    chi2 = float(np.einsum('ma,mab,mb->', r, np.linalg.inv(s), r))
    factor = max(1.0, chi2 / max(1, 2 * len(y) - 6))
    cov = bread_inv @ meat @ bread_inv * factor
    return 0.5 * (cov + cov.T)


def solve_sparse_ego(camera: StereoCamera, matches: np.ndarray, disparity0: np.ndarray, valid0: np.ndarray,
                     config: SparseEgoConfig | None = None, disparity1: np.ndarray | None = None,
                     valid1: np.ndarray | None = None) -> SparseEgo:
    """The background's motion T from matches (N, 4) [u0, v0, u1, v1] (left t0 -> left t1) and
    the t0 disparity (H, W) with its validity: PnP RANSAC on the matches with a depth, refined
    on the inliers; ``ok`` when enough of them support it (SparseEgoConfig). With the t1
    disparity and validity too, the reverse problem is solved as well and the result with more
    inliers kept (``reverse`` says which; a failure reports the one that got further)."""
    cfg = config or SparseEgoConfig()
    forward = _pnp_motion(camera, matches, disparity0, valid0, cfg)
    if disparity1 is None or valid1 is None:
        return forward
    m = np.asarray(matches, dtype=np.float64).reshape(-1, 4)
    backward = _pnp_motion(camera, m[:, [2, 3, 0, 1]], disparity1, valid1, cfg)
    if (backward.ok, backward.inliers) > (forward.ok, forward.inliers):
        return _inverted(backward)
    return forward


def _inverted(result: SparseEgo) -> SparseEgo:
    """The reverse problem's result (S = T^-1: t1 points to t0 pixels) as T and its covariance.

    exp(e) S inverted is T exp(-e) = exp(-Ad_T e) T: T's left-tangent covariance is
    Ad_T Sigma_S Ad_T^T."""
    if not result.ok:
        return SparseEgo(False, result.reason, matches=result.matches, inliers=result.inliers, reverse=True)
    motion = np.linalg.inv(result.motion)
    ad = adjoint(torch.from_numpy(motion)).numpy()
    cov = ad @ result.covariance @ ad.T
    return SparseEgo(True, result.reason, motion, 0.5 * (cov + cov.T), result.matches, result.inliers, reverse=True)


def _pnp_motion(camera: StereoCamera, matches: np.ndarray, disparity0: np.ndarray, valid0: np.ndarray,
                cfg: SparseEgoConfig) -> SparseEgo:
    """T from the matches with a t0 depth: PnP RANSAC, refined on its inliers (solve_sparse_ego)."""
    points, pixels, disparities = match_points(camera, matches, disparity0, valid0)
    n = len(points)
    if n < cfg.min_inliers:
        return SparseEgo(False, TOO_FEW_MATCHES, matches=n)
    k = np.array([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]])
    try:
        found, rvec, tvec, inliers = cv2.solvePnPRansac(points, pixels, k, None, iterationsCount=cfg.iterations,
                                                        reprojectionError=cfg.reprojection_px, confidence=cfg.confidence,
                                                        flags=cv2.SOLVEPNP_AP3P)
        if not found or inliers is None or len(inliers) < 4:
            return SparseEgo(False, PNP_FAILED, matches=n)
        first = inliers[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(points[first], pixels[first], k, None, rvec, tvec)
    except cv2.error:
        # A degenerate configuration OpenCV refuses (e.g. every point on one line): no motion
        # from the matches; the dense solve decides the pair alone.
        return SparseEgo(False, PNP_FAILED, matches=n)
    rot, _ = cv2.Rodrigues(rvec)
    motion = np.eye(4)
    motion[:3, :3], motion[:3, 3] = rot, tvec[:, 0]
    # The refined motion's own inliers (in front of the camera, within the threshold).
    y = points @ rot.T + motion[:3, 3]
    front = y[:, 2] > 1e-6
    err = np.full(n, np.inf)
    err[front] = np.linalg.norm(_project(camera, y[front]) - pixels[front], axis=1)
    keep = err <= cfg.reprojection_px
    n_in = int(keep.sum())
    if n_in < max(cfg.min_inliers, cfg.min_inlier_share * n):
        return SparseEgo(False, TOO_FEW_INLIERS, matches=n, inliers=n_in)
    cov = reprojection_covariance(camera, motion, points[keep], pixels[keep], disparities[keep], cfg)
    if cov is None:
        return SparseEgo(False, DEGENERATE, matches=n, inliers=n_in)
    return SparseEgo(True, OK, motion, cov, n, n_in)
