"""Sparse feature correspondences (SIFT or ORB), left t0 -> left t1.

They seed the RANSAC initialisation where car motions are too large for small-window dense
flow. Rows are ``[u0, v0, u1, v1]`` in pixels (float32).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable

import cv2
import numpy as np

from drisf_ros.cues.base import CueError, RecentCache
from drisf_ros.cues.stereo import grey_uint8


# Rows of desc0 per distance block: bounds memory at CHUNK x N1 float32.
CHUNK = 2048
# Images whose features are kept: t1, the newest set a prefetch paired it with, and the t0 that a
# failed pair keeps (the pipeline keeps as many stereo maps, RECENT_SETS).
RECENT_IMAGES = 3
# Nearest descriptors kept per keypoint for guided matching (its candidates): every rough motion
# tried on a pair reuses them, and a keypoint farther than these in descriptor space is a stranger.
GUIDED_NEIGHBOURS = 16
# Image pairs whose neighbour tables are kept (each direction of a pair is one).
RECENT_TABLES = 2


def descriptor_vectors(desc: np.ndarray, norm: int) -> np.ndarray:
    """Descriptors as float32 vectors whose Euclidean geometry gives the matcher's distance.

    SIFT (NORM_L2) as they are; binary descriptors (NORM_HAMMING, packed uint8) unpacked to
    0/1 bits, for which the squared Euclidean distance is the Hamming distance.
    """
    if norm == cv2.NORM_HAMMING:
        return np.unpackbits(desc, axis=1).astype(np.float32)
    if norm != cv2.NORM_L2:
        msg = f'descriptor norm must be cv2.NORM_L2 or cv2.NORM_HAMMING, got {norm}'
        raise ValueError(msg)
    return desc.astype(np.float32)


def ratio_cross_matches(desc0: np.ndarray, desc1: np.ndarray, norm: int, ratio: float, cross_check: bool) -> np.ndarray:
    """Brute-force matches passing Lowe's ratio test (and mutual nearest neighbours).

    ``desc0`` (N0, D), ``desc1`` (N1, D), OpenCV descriptors for ``norm`` (NORM_L2 or
    NORM_HAMMING). Match i0 -> i1 when dist(i0, i1) < ratio * dist to the second nearest
    (L2: Euclidean distance; Hamming: bit count), and with ``cross_check`` i0 is also the
    unique nearest row of desc0 to i1 (a tie there is as ambiguous as a failed ratio test).
    Returns (M, 2) int64 index pairs [i0, i1], i0 ascending.
    """
    if len(desc0) < 1 or len(desc1) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    a, b = descriptor_vectors(desc0, norm), descriptor_vectors(desc1, norm)
    # One squared-distance matrix serves both directions.
    b_sq = np.einsum('ij,ij->i', b, b)
    best = np.empty(len(a), dtype=np.int64)
    d_best = np.empty(len(a), dtype=np.float32)
    d_second = np.empty(len(a), dtype=np.float32)
    col_min = np.full(len(b), np.inf, dtype=np.float32)
    col_ties = np.zeros(len(b), dtype=np.int64)
    for start in range(0, len(a), CHUNK):
        block = a[start : start + CHUNK]
        rows = np.arange(len(block))
        dist = _squared_distances(block, b, b_sq)
        # Column minima and how many rows reach them (reductions along axis 0 stay vectorised).
        low = dist.min(axis=0)
        count = (dist == low[None, :]).sum(axis=0)
        col_ties = np.where(low < col_min, count, np.where(low == col_min, col_ties + count, col_ties))
        col_min = np.minimum(col_min, low)
        first = np.argmin(dist, axis=1)
        sl = slice(start, start + len(block))
        best[sl] = first
        d_best[sl] = dist[rows, first]
        dist[rows, first] = np.inf
        d_second[sl] = dist.min(axis=1)
    if norm == cv2.NORM_L2:
        d_best, d_second = np.sqrt(d_best), np.sqrt(d_second)
        col_min = np.sqrt(col_min)
    keep = d_best < ratio * d_second
    if cross_check:
        # d_best[i0] and col_min come from the same matrix entries, so equality is exact.
        keep &= (d_best == col_min[best]) & (col_ties[best] == 1)
    i0 = np.flatnonzero(keep)
    return np.stack([i0, best[i0]], axis=1).astype(np.int64)


def _squared_distances(a: np.ndarray, b: np.ndarray, b_sq: np.ndarray) -> np.ndarray:
    """(Na, Nb) squared Euclidean distances of the rows of a and b (b_sq: b's squared norms)."""
    # |a|^2 + |b|^2 - 2 a.b: one BLAS product (several times faster here than OpenCV's brute-force
    # kNN matcher run both ways).
    dist = np.einsum('ij,ij->i', a, a)[:, None] + b_sq[None, :] - 2.0 * (a @ b.T)
    return np.maximum(dist, 0.0, out=dist)


def nearest_descriptors(desc0: np.ndarray, desc1: np.ndarray, norm: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest rows of ``desc1`` to each row of ``desc0`` (fewer where desc1 has fewer).

    Returns (N0, k') int64 indices into desc1 and (N0, k') float32 distances (L2: Euclidean;
    Hamming: bit count), nearest first; k' = min(k, N1).
    """
    k = min(int(k), len(desc1))
    if len(desc0) == 0 or k < 1:
        return np.zeros((len(desc0), 0), np.int64), np.zeros((len(desc0), 0), np.float32)
    a, b = descriptor_vectors(desc0, norm), descriptor_vectors(desc1, norm)
    b_sq = np.einsum('ij,ij->i', b, b)
    index = np.empty((len(a), k), np.int64)
    distance = np.empty((len(a), k), np.float32)
    for start in range(0, len(a), CHUNK):
        dist = _squared_distances(a[start : start + CHUNK], b, b_sq)
        part = np.argpartition(dist, k - 1, axis=1)[:, :k] if k < dist.shape[1] else np.argsort(dist, axis=1)
        d = np.take_along_axis(dist, part, axis=1)
        order = np.argsort(d, axis=1, kind='stable')
        sl = slice(start, start + len(dist))
        index[sl] = np.take_along_axis(part, order, axis=1)
        distance[sl] = np.take_along_axis(d, order, axis=1)
    if norm == cv2.NORM_L2:
        np.sqrt(distance, out=distance)
    return index, distance


def guided_matches(index: np.ndarray, distance: np.ndarray, predicted: np.ndarray, points1: np.ndarray,
                   radius: float, ratio: float) -> np.ndarray:
    """Matches of the first image's keypoints near where each is predicted in the second.

    ``index``, ``distance`` (N0, k): each keypoint's k nearest descriptors of the second image
    (:func:`nearest_descriptors`); ``predicted`` (N0, 2): where keypoint i0 should be in the
    second image (NaN: unknown, no match); ``points1`` (N1, 2) the second image's keypoints. The
    candidates of i0 are those of its k nearest within ``radius`` px of its prediction; the
    nearest candidate is its match when it passes the ratio test against the next one (a lone
    candidate passes).

    A keypoint farther in descriptor space than the k nearest is no candidate: near a wrong
    prediction it would be a stranger that passes as a lone candidate, and with thousands of
    keypoints a wrong prediction finds enough of those to confirm itself (a prediction 43 m the
    wrong way gave a motion 55 m off). Under a wrong prediction the candidates left are look-alikes
    that agree with no one motion, so the motion solved on them lacks the share of inliers it
    needs (core.sparse_ego). Returns (M, 2) int64 [i0, i1], i0 ascending.
    """
    pred = np.asarray(predicted, dtype=np.float32).reshape(-1, 2)
    k = index.shape[1]
    if k == 0 or len(pred) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    pts = np.asarray(points1, dtype=np.float32)
    near = pts[index]  # (N0, k, 2)
    with np.errstate(invalid='ignore'):
        inside = ((near - pred[:, None, :]) ** 2).sum(axis=2) <= radius * radius  # NaN prediction: False
    first = np.argmax(inside, axis=1)
    rows = np.arange(len(pred))
    found = inside[rows, first]
    later = inside & (np.arange(k)[None, :] > first[:, None])
    bound = np.where(later.any(axis=1), distance[rows, np.argmax(later, axis=1)], np.float32(np.inf))
    keep = found & (distance[rows, first] < ratio * bound)
    i0 = np.flatnonzero(keep)
    return np.stack([i0, index[i0, first[i0]]], axis=1).astype(np.int64)


def _empty() -> np.ndarray:
    return np.zeros((0, 4), dtype=np.float32)


class _FeatureMatches:
    name = ''

    def __init__(self, detector: cv2.Feature2D, norm: int, ratio: float, cross_check: bool) -> None:
        if not 0 < ratio <= 1:
            msg = f'ratio must be in (0, 1], got {ratio}'
            raise ValueError(msg)
        self.ratio = float(ratio)
        self.cross_check = cross_check
        self._detector = detector
        self._norm = norm
        # Features of the last RECENT_IMAGES images by content digest, oldest first: in a stream
        # this pair's t1 image is the next pair's t0 image, so each image is detected once.
        self._cache: RecentCache[tuple[np.ndarray, np.ndarray | None]] = RecentCache(RECENT_IMAGES)
        # Guided matching's nearest-descriptor tables by (t0 digest, t1 digest, from_t1).
        self._tables: RecentCache[tuple[np.ndarray, np.ndarray]] = RecentCache(RECENT_TABLES)

    @staticmethod
    def _key(grey: np.ndarray) -> bytes:
        digest = hashlib.blake2b(np.ascontiguousarray(grey).data, digest_size=16)
        digest.update(repr(grey.shape).encode())
        return digest.digest()

    def _detect(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(H, W) uint8 -> keypoint positions (N, 2) float32 [u, v] and descriptors (N, D) or None."""
        try:
            keypoints, desc = self._detector.detectAndCompute(grey, None)
        except cv2.error as err:
            msg = f'{self.name} feature detection failed on a {grey.shape[1]}x{grey.shape[0]} image: {err}'
            raise CueError(msg) from err
        points = np.array([k.pt for k in keypoints], dtype=np.float32).reshape(-1, 2)
        return points, desc

    def _features(
        self, grey0: np.ndarray, grey1: np.ndarray
    ) -> tuple[tuple[np.ndarray, np.ndarray | None], tuple[np.ndarray, np.ndarray | None]]:
        """Features of both images, each detected only if it is not one of the recent ones."""
        return self._keyed_features(grey0, grey1)[0]

    def _keyed_features(
        self, grey0: np.ndarray, grey1: np.ndarray
    ) -> tuple[tuple[tuple[np.ndarray, np.ndarray | None], tuple[np.ndarray, np.ndarray | None]], tuple[bytes, bytes]]:
        """(:meth:`_features`, the two images' digests)."""
        k0, k1 = self._key(grey0), self._key(grey1)
        features = (self._cache.recall(k0, lambda: self._detect(grey0), trim=False),
                    self._cache.recall(k1, lambda: self._detect(grey1), trim=False))
        self._cache.trim()  # after both: neither of this pair's images is dropped for the other
        return features, (k0, k1)

    def guided(self, left0: np.ndarray, left1: np.ndarray, predict: Callable[[np.ndarray], np.ndarray], radius: float,
               ratio: float, *, from_t1: bool = False) -> np.ndarray:
        """Left t0, left t1 -> (N, 4) float32 rows [u0, v0, u1, v1] guided by a prediction
        (:func:`guided_matches`): ``predict`` maps the (K, 2) keypoints of one image (t0, or t1
        with ``from_t1``) to where they should be in the other (NaN rows: unknown)."""
        ((p0, d0), (p1, d1)), (k0, k1) = self._keyed_features(grey_uint8(left0), grey_uint8(left1))
        if d0 is None or d1 is None:
            return _empty()
        src, src_desc, dst, dst_desc = (p1, d1, p0, d0) if from_t1 else (p0, d0, p1, d1)
        index, distance = self._tables.recall((k0, k1, from_t1),
                                              lambda: nearest_descriptors(src_desc, dst_desc, self._norm, GUIDED_NEIGHBOURS))
        idx = guided_matches(index, distance, predict(src), dst, radius, ratio)
        if len(idx) == 0:
            return _empty()
        found, target = src[idx[:, 0]], dst[idx[:, 1]]
        return np.concatenate([target, found] if from_t1 else [found, target], axis=1).astype(np.float32)

    def matches(self, left0: np.ndarray, left1: np.ndarray) -> np.ndarray:
        """Left t0, left t1 -> (N, 4) float32 rows [u0, v0, u1, v1] (N may be 0)."""
        (p0, d0), (p1, d1) = self._features(grey_uint8(left0), grey_uint8(left1))
        if d0 is None or d1 is None:
            return _empty()
        idx = ratio_cross_matches(d0, d1, self._norm, self.ratio, self.cross_check)
        if len(idx) == 0:
            return _empty()
        return np.concatenate([p0[idx[:, 0]], p1[idx[:, 1]]], axis=1).astype(np.float32)


def root_sift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic & Zisserman, CVPR 2012): the square root of the L1-normalised SIFT
    descriptor, whose Euclidean distance is the Hellinger distance between the originals."""
    d = desc.astype(np.float32)
    return np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), 1e-7)).astype(np.float32)


class SiftMatches(_FeatureMatches):
    """SIFT keypoints, exhaustive L2 nearest neighbours, Lowe ratio test, optional mutual check.

    ``root``: compare RootSIFT descriptors, which keep more right matches across wide baselines
    (a pair many frames apart: docs/results.md, "the sparse ego motion both ways").
    ``detect_scale`` (0, 1]: detect on the image scaled by this (area-averaged), keypoints given
    in the full image's pixels; 0.5 costs about a quarter of full scale.
    """

    name = 'sift'

    def __init__(self, *, max_features: int = 4000, ratio: float = 0.75, cross_check: bool = True, root: bool = True,
                 detect_scale: float = 1.0) -> None:
        if max_features < 1:
            msg = f'max_features must be >= 1, got {max_features}'
            raise ValueError(msg)
        if not 0 < detect_scale <= 1:
            msg = f'detect_scale must be in (0, 1], got {detect_scale}'
            raise ValueError(msg)
        super().__init__(cv2.SIFT_create(nfeatures=max_features), cv2.NORM_L2, ratio, cross_check)
        self.root = root
        self.detect_scale = float(detect_scale)

    def _detect(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        scale = self.detect_scale
        if scale == 1.0:
            points, desc = super()._detect(grey)
        else:
            small = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            points, desc = super()._detect(small)
            points = (points + 0.5) / np.float32(scale) - 0.5  # pixel centres at integers in both images
        return points, (root_sift(desc) if self.root and desc is not None else desc)


class OrbMatches(_FeatureMatches):
    """ORB keypoints, exhaustive Hamming nearest neighbours, ratio test, optional mutual check.

    Faster than SIFT, less distinctive: the default ratio is looser (0.8), as usual for binary
    descriptors.
    """

    name = 'orb'

    def __init__(self, *, max_features: int = 4000, ratio: float = 0.8, cross_check: bool = True) -> None:
        if max_features < 1:
            msg = f'max_features must be >= 1, got {max_features}'
            raise ValueError(msg)
        super().__init__(cv2.ORB_create(nfeatures=max_features), cv2.NORM_HAMMING, ratio, cross_check)
