"""Classic optical flow: OpenCV DIS (dense inverse search) with a forward-backward check.

The fast CPU flow cue F_L (left t0 -> left t1) of paper §3.1.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any

import cv2
import numpy as np

from drisf_ros.cues.base import CueError
from drisf_ros.cues.stereo import grey_uint8

_PRESETS = {
    'ultrafast': cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    'fast': cv2.DISOPTICAL_FLOW_PRESET_FAST,
    'medium': cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def sample_flow(flow: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear sample of an (H, W, 2) flow at float pixel coordinates (H', W') -> (H', W', 2)."""
    return cv2.remap(flow, u.astype(np.float32, copy=False), v.astype(np.float32, copy=False), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def forward_backward_valid(forward: np.ndarray, backward: np.ndarray, tolerance: float | np.ndarray | None) -> np.ndarray:
    """Validity of a forward flow F given the backward flow B (both (H, W, 2), px).

    True where p + F(p) lies inside the image ([0, W-1] x [0, H-1]) and, unless ``tolerance``
    is None, ``|F(p) + B(p + F(p))| <= tolerance`` with B sampled bilinearly. ``tolerance``: px,
    one value or an (H, W) map (e.g. growing with |F|).

    (A float32 flow with one tolerance goes through the compiled pass of core/fused_flow.c, which
    samples B as OpenCV's remap does: numpy's mask to the bit, without remap's maps and output.)
    """
    if forward.dtype == np.float32 and backward.dtype == np.float32 and (tolerance is None or np.ndim(tolerance) == 0):
        from drisf_ros.core import fused  # torch: only when a flow is checked

        if tolerance is None:
            targets = fused.flow_targets(forward)
            if targets is not None:
                return targets[2]
        else:
            valid = fused.forward_backward(forward, backward, float(tolerance))
            if valid is not None:
                return valid
    return _forward_backward_valid_numpy(forward, backward, tolerance)


def _forward_backward_valid_numpy(forward: np.ndarray, backward: np.ndarray,
                                  tolerance: float | np.ndarray | None) -> np.ndarray:
    h, w = forward.shape[:2]
    u = np.arange(w, dtype=np.float32)[None, :] + forward[..., 0]
    v = np.arange(h, dtype=np.float32)[:, None] + forward[..., 1]
    valid = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    if tolerance is not None:
        round_trip = forward + sample_flow(backward, u, v)
        # np.linalg.norm(round_trip, axis=-1) to the bit, without its slow reduction over a
        # two-element axis (~3 ms of the pair's ~5 here).
        du, dv = round_trip[..., 0], round_trip[..., 1]
        valid &= np.sqrt(du * du + dv * dv) <= tolerance
    return valid


class DISFlow:
    """OpenCV DISOpticalFlow on grey uint8 images.

    ``preset``: 'ultrafast', 'fast' or 'medium' (OpenCV's presets). The optional overrides
    (``None`` keeps the preset's value) map to the DIS setters of the same names.
    ``fb_check``: also compute the backward flow and invalidate pixels whose round trip
    misses by more than ``fb_tolerance`` px; this doubles the CPU time (the backward pass runs
    in a second thread). Pixels that flow
    out of the image are invalid either way.
    """

    name = 'dis'

    def __init__(
        self,
        *,
        preset: str = 'medium',
        fb_check: bool = True,
        fb_tolerance: float = 1.0,
        finest_scale: int | None = None,
        patch_size: int | None = None,
        patch_stride: int | None = None,
        gradient_descent_iterations: int | None = None,
        variational_refinement_iterations: int | None = None,
    ) -> None:
        if preset not in _PRESETS:
            msg = f"unknown DIS preset '{preset}'; choose one of: {', '.join(_PRESETS)}"
            raise ValueError(msg)
        if not fb_tolerance > 0:
            msg = f'fb_tolerance must be > 0 px, got {fb_tolerance}'
            raise ValueError(msg)
        self.preset = preset
        self.fb_check = fb_check
        self.fb_tolerance = float(fb_tolerance)
        overrides = {
            'setFinestScale': finest_scale,
            'setPatchSize': patch_size,
            'setPatchStride': patch_stride,
            'setGradientDescentIterations': gradient_descent_iterations,
            'setVariationalRefinementIterations': variational_refinement_iterations,
        }
        # One DIS object per direction: OpenCV's DIS runs on one core, so the backward pass
        # runs in a second thread (the binding releases the GIL) and the check costs little wall time.
        self._overrides = {k: int(v) for k, v in overrides.items() if v is not None}
        self._dis = [self._new_dis() for _ in range(2)]

    def _new_dis(self) -> Any:
        dis = cv2.DISOpticalFlow_create(_PRESETS[self.preset])
        for setter, value in self._overrides.items():
            getattr(dis, setter)(value)
        return dis

    def _calc(self, direction: int, a: np.ndarray, b: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        try:
            if start is None:
                return self._dis[direction].calc(a, b, None)
            # DIS takes a flow of the image's size as its start (at its coarsest scale) and
            # writes the result into it: a copy, so the caller's prediction stays as it was. A
            # seeded call changes what the same DIS object computes on its next plain call
            # (OpenCV 4.x), so each seeded search gets a fresh one.
            return self._new_dis().calc(a, b, np.array(start, np.float32, order='C'))
        except cv2.error as err:
            msg = f'OpenCV DIS flow failed on a {a.shape[1]}x{a.shape[0]} pair: {err}'
            raise CueError(msg) from err

    def flow(self, left0: np.ndarray, left1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Left t0, left t1 -> (flow (H, W, 2) float32 (du, dv) px on the t0 grid; valid (H, W) bool)."""
        return self._flow(left0, left1, None, None)

    def seeded_flow(self, left0: np.ndarray, left1: np.ndarray, forward: np.ndarray,
                    backward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As ``flow``, each direction's search starting from a predicted flow (H, W, 2) instead of zero."""
        h, w = left0.shape[:2]
        for name, start in (('forward', forward), ('backward', backward)):
            if start.shape != (h, w, 2):
                msg = f'the predicted {name} flow is {start.shape}, the images need ({h}, {w}, 2)'
                raise CueError(msg)
        return self._flow(left0, left1, forward, backward)

    def _flow(self, left0: np.ndarray, left1: np.ndarray, start_forward: np.ndarray | None,
              start_backward: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        if left0.shape[:2] != left1.shape[:2]:
            msg = f'left t0 is {left0.shape[1]}x{left0.shape[0]} but left t1 is {left1.shape[1]}x{left1.shape[0]}'
            raise CueError(msg)
        g0, g1 = grey_uint8(left0), grey_uint8(left1)
        if self.fb_check:
            with ThreadPoolExecutor(max_workers=1) as pool:
                pending = pool.submit(self._calc, 1, g1, g0, start_backward)
                forward = self._calc(0, g0, g1, start_forward)
                backward = pending.result()
        else:
            forward = backward = self._calc(0, g0, g1, start_forward)
        valid = forward_backward_valid(forward, backward, self.fb_tolerance if self.fb_check else None)
        return np.ascontiguousarray(forward, dtype=np.float32), valid
