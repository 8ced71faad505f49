"""SIFT / ORB correspondences on a texture moved by a known shift."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from drisf_ros.cues import matches as matches_module
from drisf_ros.cues.matches import OrbMatches, SiftMatches, guided_matches, nearest_descriptors, ratio_cross_matches, root_sift

H, W = 240, 320
SHIFT = np.array([20.0, 5.0], dtype=np.float32)


def shifted_pair(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """img1(p + SHIFT) = img0(p): a blob texture moved by a known whole-pixel shift."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((H + 40, W + 40), dtype=np.float32), (0, 0), 2.0)
    tex = np.rint((tex - tex.min()) * (255.0 / (tex.max() - tex.min()))).astype(np.uint8)
    du, dv = int(SHIFT[0]), int(SHIFT[1])
    img0 = tex[20 : 20 + H, 20 : 20 + W]
    img1 = tex[20 - dv : 20 - dv + H, 20 - du : 20 - du + W]
    return np.ascontiguousarray(img0), np.ascontiguousarray(img1)


@pytest.mark.parametrize(('provider', 'median_tol'), [(SiftMatches(), 0.5), (SiftMatches(root=False, ratio=0.75), 0.5),
                                                   (OrbMatches(), 1.0)], ids=['rootsift', 'sift', 'orb'])
def test_shift_recovered(provider: SiftMatches | OrbMatches, median_tol: float) -> None:
    img0, img1 = shifted_pair()
    m = provider.matches(img0, img1)
    assert m.dtype == np.float32 and m.ndim == 2 and m.shape[1] == 4
    assert len(m) > 50
    err = np.linalg.norm(m[:, 2:] - m[:, :2] - SHIFT, axis=1)
    assert np.median(err) < median_tol
    assert (err < 2.0).mean() > 0.9


def test_half_scale_detection_gives_keypoints_in_the_full_images_pixels() -> None:
    """SiftMatches(detect_scale=0.5) detects on half-size images and maps the keypoints back: the
    whole-pixel shift comes out (not half of it), the keypoints span the full image, and the
    texture gives fewer of them than at full scale."""
    img0, img1 = shifted_pair(seed=4)
    half, full = SiftMatches(detect_scale=0.5).matches(img0, img1), SiftMatches().matches(img0, img1)
    assert len(half) > 20 and len(half) < len(full)
    err = np.linalg.norm(half[:, 2:] - half[:, :2] - SHIFT, axis=1)
    assert np.median(err) < 1.0 and (err < 3.0).mean() > 0.9
    assert half[:, 0].max() > 0.8 * W and half[:, 1].max() > 0.8 * H and half[:, :2].min() >= -0.5
    with pytest.raises(ValueError, match='detect_scale must be in'):
        SiftMatches(detect_scale=0.0)


def test_root_sift_distances_are_hellinger_distances() -> None:
    """|sqrt(p) - sqrt(q)|^2 = 2 - 2 sum sqrt(p q) for the L1-normalised descriptors p, q; an
    all-zero descriptor stays zero (no NaN)."""
    rng = np.random.default_rng(0)
    desc = rng.integers(0, 256, (3, 128)).astype(np.float32)
    desc[2] = 0.0
    root = root_sift(desc)
    p, q = desc[0] / desc[0].sum(), desc[1] / desc[1].sum()
    np.testing.assert_allclose(np.sum((root[0] - root[1]) ** 2), 2.0 - 2.0 * np.sum(np.sqrt(p * q)), rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(root[:2], axis=1), 1.0, rtol=1e-6)
    assert root.dtype == np.float32 and np.array_equal(root[2], np.zeros(128, np.float32))


def test_root_sift_compares_the_same_keypoints_in_another_geometry() -> None:
    img0, img1 = shifted_pair(seed=2)
    plain, root = SiftMatches(root=False), SiftMatches(root=True)
    (p0, d0), _ = plain._features(img0, img1)
    (r0, e0), _ = root._features(img0, img1)
    np.testing.assert_array_equal(p0, r0)
    np.testing.assert_allclose(e0, root_sift(d0))


def test_cross_check_keeps_only_mutual_matches() -> None:
    img0, img1 = shifted_pair(seed=1)
    both = SiftMatches(cross_check=True).matches(img0, img1)
    one_way = SiftMatches(cross_check=False).matches(img0, img1)
    assert 0 < len(both) <= len(one_way)
    assert {tuple(r) for r in both.tolist()} <= {tuple(r) for r in one_way.tolist()}


def test_ratio_cross_matches_known_answer() -> None:
    desc0 = np.array([[0, 0], [10, 0], [5, 5]], dtype=np.float32)
    # 0 -> 0 (distinct), 1 -> 1 (distinct), 2 is halfway between 2 and 3 (fails the ratio test).
    desc1 = np.array([[0, 1], [10, 1], [4, 5], [6, 5]], dtype=np.float32)
    idx = ratio_cross_matches(desc0, desc1, cv2.NORM_L2, ratio=0.75, cross_check=True)
    np.testing.assert_array_equal(idx, [[0, 0], [1, 1]])
    # Fewer than two candidates: no ratio test is possible, so no matches.
    assert ratio_cross_matches(desc0, desc1[:1], cv2.NORM_L2, 0.75, True).shape == (0, 2)


def test_mutual_check_known_answer() -> None:
    # Both rows of desc0 pass the ratio test towards desc1 row 0, whose own nearest is desc0 row 1.
    desc0 = np.array([[0, 0], [0, 3]], dtype=np.float32)
    desc1 = np.array([[0, 2], [100, 100]], dtype=np.float32)
    np.testing.assert_array_equal(ratio_cross_matches(desc0, desc1, cv2.NORM_L2, 0.75, False), [[0, 0], [1, 0]])
    np.testing.assert_array_equal(ratio_cross_matches(desc0, desc1, cv2.NORM_L2, 0.75, True), [[1, 0]])


def reference_matches(desc0: np.ndarray, desc1: np.ndarray, norm: int, ratio: float, cross_check: bool) -> np.ndarray:
    """Direct definition on the full distance matrix (float64, no expansion trick, no chunks)."""
    if norm == cv2.NORM_HAMMING:
        dist = np.unpackbits(desc0[:, None, :] ^ desc1[None, :, :], axis=2).sum(axis=2).astype(np.float64)
    else:
        dist = np.linalg.norm(desc0[:, None, :].astype(np.float64) - desc1[None, :, :], axis=2)
    out = []
    for i0, row in enumerate(dist):
        order = np.argsort(row, kind='stable')
        i1 = order[0]
        if not row[i1] < ratio * row[order[1]]:
            continue
        col = dist[:, i1]
        if cross_check and not (col[i0] == col.min() and (col == col.min()).sum() == 1):
            continue
        out.append((i0, i1))
    return np.array(out, dtype=np.int64).reshape(-1, 2)


@pytest.mark.parametrize('cross_check', [False, True])
@pytest.mark.parametrize('norm', [cv2.NORM_L2, cv2.NORM_HAMMING], ids=['l2', 'hamming'])
def test_ratio_cross_matches_equals_the_definition(monkeypatch: pytest.MonkeyPatch, norm: int, cross_check: bool) -> None:
    rng = np.random.default_rng(5)
    if norm == cv2.NORM_L2:
        desc1 = rng.integers(0, 64, (150, 128)).astype(np.float32)
        desc0 = desc1[rng.permutation(150)[:120]] + rng.normal(0, 4, (120, 128)).astype(np.float32)
    else:
        desc1 = rng.integers(0, 256, (150, 32), dtype=np.uint8)
        desc0 = desc1[rng.permutation(150)[:120]] ^ (rng.random((120, 32)) < 0.05).astype(np.uint8)
        desc0 = np.concatenate([desc0, desc0[:5]])  # duplicates: ties the mutual check must reject
    monkeypatch.setattr(matches_module, 'CHUNK', 7)  # exercise the running column minima
    got = ratio_cross_matches(desc0, desc1, norm, 0.8, cross_check)
    expected = reference_matches(desc0, desc1, norm, 0.8, cross_check)
    assert len(expected) > 50
    np.testing.assert_array_equal(got, expected)


def test_nearest_descriptors_are_sorted_and_exact() -> None:
    rng = np.random.default_rng(4)
    desc0, desc1 = rng.random((300, 8), np.float32), rng.random((50, 8), np.float32)
    index, distance = nearest_descriptors(desc0, desc1, cv2.NORM_L2, 5)
    full = np.linalg.norm(desc0[:, None, :] - desc1[None, :, :], axis=2)
    np.testing.assert_array_equal(index, np.argsort(full, axis=1)[:, :5])
    np.testing.assert_allclose(distance, np.sort(full, axis=1)[:, :5], rtol=1e-4, atol=1e-4)
    assert nearest_descriptors(desc0, desc1[:3], cv2.NORM_L2, 5)[0].shape == (300, 3)  # all there is


def _guided(desc0, desc1, predicted, points1, radius, k=16):
    index, distance = nearest_descriptors(desc0, desc1, cv2.NORM_L2, k)
    return guided_matches(index, distance, predicted, points1, radius, 0.8)


def test_guided_matches_pick_the_nearest_descriptor_among_the_keypoints_near_the_prediction() -> None:
    desc1 = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0], [5.2, 5.0], [9.0, 9.0]], np.float32)
    points1 = np.array([[10, 10], [100, 100], [200, 50], [205, 50], [300, 10]], np.float32)
    desc0 = np.array([[0.1, 0.0],    # globally nearest: row 0 at (10, 10), but predicted near (100, 100) -> 1
                      [5.1, 5.0],    # near (200, 50): rows 2 and 3 are equally close -> fails the ratio test
                      [9.0, 8.0],    # near (300, 10): one candidate (row 4), its nearest of all -> passes
                      [0.0, 0.0],    # predicted where no keypoint is -> none
                      [0.0, 0.0],    # no prediction (NaN) -> none
                      [0.5, 0.0]],   # near (300, 10): a lone candidate (row 4), the farthest of all
                     np.float32)
    predicted = np.array([[105, 98], [202, 51], [290, 12], [500, 300], [np.nan, np.nan], [300, 12]], np.float32)
    # All five kept: the lone candidate passes, however far.
    np.testing.assert_array_equal(_guided(desc0, desc1, predicted, points1, 15.0), [[0, 1], [2, 4], [5, 4]])
    # Three kept: row 4 is no candidate of the last keypoint (a stranger), still the third's nearest.
    np.testing.assert_array_equal(_guided(desc0, desc1, predicted, points1, 15.0, k=3), [[0, 1], [2, 4]])
    # A wider radius brings row 0 of desc1 into the first keypoint's candidates: it wins there.
    np.testing.assert_array_equal(_guided(desc0[:1], desc1, np.array([[50, 50]], np.float32), points1, 80.0), [[0, 0]])
    assert _guided(desc0, desc1[:0], predicted, points1[:0], 15.0).shape == (0, 2)


@pytest.mark.parametrize('from_t1', [False, True])
def test_guided_matching_under_the_right_motion_recovers_the_shift(from_t1: bool) -> None:
    img0, img1 = shifted_pair(seed=3)
    provider = SiftMatches()
    shift = -SHIFT if from_t1 else SHIFT
    m = provider.guided(img0, img1, lambda px: px + shift, radius=4.0, ratio=0.8, from_t1=from_t1)
    assert m.dtype == np.float32 and m.shape[1] == 4 and len(m) > 50
    err = np.linalg.norm(m[:, 2:] - m[:, :2] - SHIFT, axis=1)
    assert (err < 1.0).mean() > 0.95
    # Under a wrong motion the candidates are whatever look-alikes lie there: fewer matches, and
    # hardly any of them the shift (the motion solved on them must find its support, core.sparse_ego).
    wrong = provider.guided(img0, img1, lambda px: px - 3 * shift, radius=4.0, ratio=0.8, from_t1=from_t1)
    assert len(wrong) < 0.5 * len(m), (len(wrong), len(m))
    assert (np.linalg.norm(wrong[:, 2:] - wrong[:, :2] - SHIFT, axis=1) < 1.0).sum() <= 0.05 * len(m)


def test_guided_matching_reuses_the_pairs_neighbour_table(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every rough motion tried on a pair shares one table of nearest descriptors per direction."""
    img0, img1 = shifted_pair(seed=5)
    provider = SiftMatches(max_features=500)
    calls: list[int] = []
    real = matches_module.nearest_descriptors
    monkeypatch.setattr(matches_module, 'nearest_descriptors', lambda *a: calls.append(1) or real(*a))
    first = provider.guided(img0, img1, lambda px: px + SHIFT, radius=4.0, ratio=0.8)
    provider.guided(img0, img1, lambda px: px + 2 * SHIFT, radius=4.0, ratio=0.8)
    assert len(calls) == 1
    provider.guided(img0, img1, lambda px: px - SHIFT, radius=4.0, ratio=0.8, from_t1=True)
    assert len(calls) == 2  # the other direction
    np.testing.assert_array_equal(provider.guided(img0, img1, lambda px: px + SHIFT, radius=4.0, ratio=0.8), first)
    assert len(calls) == 2


def test_stream_detects_each_image_once(monkeypatch: pytest.MonkeyPatch) -> None:
    img0, img1 = shifted_pair(seed=2)
    img2 = np.ascontiguousarray(np.roll(img1, 3, axis=1))
    provider = SiftMatches(max_features=500)
    calls: list[int] = []
    detect = provider._detect

    def counting(grey: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        calls.append(1)
        return detect(grey)

    monkeypatch.setattr(provider, '_detect', counting)
    first = provider.matches(img0, img1)
    second = provider.matches(img1, img2)
    assert len(calls) == 3  # img1 detected once for both pairs
    np.testing.assert_array_equal(first, SiftMatches(max_features=500).matches(img0, img1))
    np.testing.assert_array_equal(second, SiftMatches(max_features=500).matches(img1, img2))
    # A changed image with the same shape is detected afresh; t0 kept (as after a failed pair)
    # pairs with it from the cache, which holds the last three images (img1, img2 and it).
    img3 = img2[::-1].copy()
    provider.matches(img1, img3)
    assert len(calls) == 4
    provider.matches(img1, img2)
    assert len(calls) == 4
    provider.matches(img0, img3)  # img0 was the fourth most recent: gone
    assert len(calls) == 5


def test_textureless_images_give_no_matches() -> None:
    flat = np.full((H, W), 128, dtype=np.uint8)
    for provider in (SiftMatches(), OrbMatches()):
        m = provider.matches(flat, flat)
        assert m.shape == (0, 4) and m.dtype == np.float32


def test_bad_options_raise() -> None:
    with pytest.raises(ValueError, match='ratio'):
        SiftMatches(ratio=1.5)
    with pytest.raises(ValueError, match='max_features'):
        OrbMatches(max_features=0)
