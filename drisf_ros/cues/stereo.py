"""Classic stereo: OpenCV semi-global block matching with a left-right consistency check.

The fast CPU disparity cue (paper §3.1 uses PSM-Net; this is the path without a GPU). In its
three-way mode the matching itself runs in a compiled kernel where one serves
(core/fused_sgbm.c: OpenCV's disparities to the bit on wider vectors), and so do OpenCV's speckle
filter and the step to float disparities (each to the bit); the median filter stays OpenCV's.
Disparities are on the left grid, in pixels, corrected by ``camera.doffs``:
``d = x_l - x_r - doffs`` (see ``StereoCamera``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from drisf_ros.core import fused
from drisf_ros.core.geometry import StereoCamera
from drisf_ros.cues.base import CueError
from drisf_ros.core.stereo_set import to_grey, to_uint8

# OpenCV SGBM returns fixed-point disparities with 4 fractional bits.
SGBM_SCALE = 16.0
# A disp12MaxDiff no disparity difference exceeds: turns OpenCV's internal check off.
_DISP12_OFF = 1 << 20

_MODES = {
    'sgbm': cv2.STEREO_SGBM_MODE_SGBM,
    'sgbm_3way': cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    'hh': cv2.STEREO_SGBM_MODE_HH,
    'hh4': cv2.STEREO_SGBM_MODE_HH4,
}


def grey_uint8(image: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, 3) image of any supported dtype -> (H, W) uint8 grey, C-contiguous."""
    if image.ndim == 2 and image.dtype == np.uint8:
        return np.ascontiguousarray(image)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        msg = f'expected an (H, W) grey or (H, W, 3) RGB image, got shape {image.shape}'
        raise CueError(msg)
    return to_uint8(to_grey(image))


def _raw_from_fixed(fixed: np.ndarray, min_disparity: int) -> np.ndarray:
    """OpenCV's fixed-point disparities -> float32 px, NaN where there is none (below
    ``min_disparity * 16``: OpenCV marks those (minDisparity - 1) * 16)."""
    disp = fixed.astype(np.float32)
    disp /= np.float32(SGBM_SCALE)  # in place: a fresh full-size array costs more than the division
    disp[fixed < min_disparity * SGBM_SCALE] = np.nan
    return disp


def left_right_consistent(disp_left: np.ndarray, disp_right: np.ndarray, tolerance: float) -> np.ndarray:
    """Left-right check on raw disparities (x_r = x_l - d).

    ``disp_left``: (H, W) on the left grid, ``disp_right``: (H, W) on the right grid (both raw,
    uncorrected, NaN where invalid). Returns (H, W) bool, True where the right disparity at the
    nearest matched pixel x_l - d_L(x_l) agrees with d_L within ``tolerance`` px.
    """
    h, w = disp_left.shape
    finite = np.isfinite(disp_left)
    xr = np.arange(w, dtype=np.float32)[None, :] - np.where(finite, disp_left, 0.0)
    xr = np.rint(xr).astype(np.int64)
    inside = finite & (xr >= 0) & (xr < w)
    d_r = np.take_along_axis(disp_right, np.clip(xr, 0, w - 1), axis=1)
    with np.errstate(invalid='ignore'):
        return inside & (np.abs(disp_left - d_r) <= tolerance)


class SGBMStereo:
    """OpenCV StereoSGBM on grey images, sub-pixel output, left-right consistency check.

    ``max_disparity``: size of the search range (multiple of 16). The range starts at
    ``floor(camera.doffs)`` raw, so corrected disparities span about [0, max_disparity).
    ``mode``: one of 'sgbm', 'sgbm_3way', 'hh', 'hh4'; 'sgbm_3way' was the most accurate per
    millisecond when measured on KITTI (see the cue report), and the fastest.
    ``p1``/``p2``: smoothness penalties; default 8 * bs^2 and 32 * bs^2 (one channel).
    ``lr_check``: invalidate pixels whose right-image disparity disagrees by more than
    ``lr_tolerance`` px (the right disparity is matched on horizontally flipped images).
    ``opencv_disp12_max_diff``: OpenCV's own one-sided check (winner-take-all right disparities,
    integer px) that runs inside the matcher; None turns it off. It is cheap and stays on when
    ``lr_check`` is off.
    ``pad_border``: match the image borders that OpenCV leaves empty (the left strip as wide as
    the search range, and the right-image strip the left-right check needs).
    Invalid pixels hold 0.0 and ``valid`` False; corrected disparities <= 0 (no finite depth)
    are invalid too.
    """

    name = 'sgbm'

    def __init__(
        self,
        *,
        max_disparity: int = 128,
        block_size: int = 5,
        lr_check: bool = True,
        lr_tolerance: float = 1.0,
        uniqueness: int = 10,
        speckle_window: int = 100,
        speckle_range: int = 2,
        pre_filter_cap: int = 63,
        mode: str = 'sgbm_3way',
        p1: int | None = None,
        p2: int | None = None,
        pad_border: bool = True,
        opencv_disp12_max_diff: int | None = 1,
    ) -> None:
        if max_disparity <= 0 or max_disparity % 16 != 0:
            msg = f'max_disparity must be a positive multiple of 16, got {max_disparity}'
            raise ValueError(msg)
        if block_size < 1 or block_size % 2 == 0:
            msg = f'block_size must be odd and >= 1, got {block_size}'
            raise ValueError(msg)
        if not lr_tolerance >= 0:
            msg = f'lr_tolerance must be >= 0 px, got {lr_tolerance}'
            raise ValueError(msg)
        if opencv_disp12_max_diff is not None and opencv_disp12_max_diff < 1:
            msg = f'opencv_disp12_max_diff must be >= 1 px or None (off), got {opencv_disp12_max_diff}'
            raise ValueError(msg)
        if mode not in _MODES:
            msg = f"unknown SGBM mode '{mode}'; choose one of: {', '.join(sorted(_MODES))}"
            raise ValueError(msg)
        p1 = 8 * block_size * block_size if p1 is None else p1
        p2 = 32 * block_size * block_size if p2 is None else p2
        if not 0 <= p1 < p2:
            msg = f'SGBM penalties need 0 <= p1 < p2, got p1={p1}, p2={p2}'
            raise ValueError(msg)
        self.max_disparity = max_disparity
        self.block_size = block_size
        self.lr_check = lr_check
        self.lr_tolerance = float(lr_tolerance)
        self.mode = mode
        self.pad_border = pad_border
        # Resolution of the output, for stereo_msgs/DisparityImage.delta_d.
        self.delta_d = 1.0 / SGBM_SCALE
        # What the compiled three-way kernel (core/fused_sgbm.c) needs besides the min disparity.
        self._kernel_args = dict(num_disparities=max_disparity, block_size=block_size, p1=p1, p2=p2,
                                 pre_filter_cap=pre_filter_cap, uniqueness=uniqueness,
                                 disp12_max_diff=_DISP12_OFF if opencv_disp12_max_diff is None else opencv_disp12_max_diff)
        self._speckle = (speckle_window, speckle_range)
        self._matcher = cv2.StereoSGBM_create(
            minDisparity=0,
            numDisparities=max_disparity,
            blockSize=block_size,
            P1=p1,
            P2=p2,
            # OpenCV 5 treats disp12MaxDiff <= 0 as 1 px, so "off" needs a value wider than any disparity.
            disp12MaxDiff=_DISP12_OFF if opencv_disp12_max_diff is None else opencv_disp12_max_diff,
            preFilterCap=pre_filter_cap,
            uniquenessRatio=uniqueness,
            speckleWindowSize=speckle_window,
            speckleRange=speckle_range,
            mode=_MODES[mode],
        )

    def _fixed(self, left: np.ndarray, right: np.ndarray, min_disparity: int) -> np.ndarray:
        """The matcher's (H, W) int16 disparities on the left grid (1/16 px; below
        ``min_disparity * 16`` where it has none)."""
        # OpenCV leaves a border of min + num disparities (left) and -min (right) unmatched, even
        # where the true disparity is small. Pad it away; the padded columns are replicated edge
        # pixels, and matches that land in them are left to the uniqueness and left-right checks.
        w = left.shape[1]
        pad_l = max(min_disparity + self.max_disparity, 0)
        pad_r = max(-min_disparity, 0)
        if self.pad_border and (pad_l or pad_r):
            left = cv2.copyMakeBorder(left, 0, 0, pad_l, pad_r, cv2.BORDER_REPLICATE)
            right = cv2.copyMakeBorder(right, 0, 0, pad_l, pad_r, cv2.BORDER_REPLICATE)
            return self._compute(left, right, min_disparity)[:, pad_l : pad_l + w]
        return self._compute(left, right, min_disparity)

    def _raw(self, left: np.ndarray, right: np.ndarray, min_disparity: int) -> np.ndarray:
        """Raw disparity (H, W) float32 on the left grid, NaN where the matcher has none."""
        return _raw_from_fixed(self._fixed(left, right, min_disparity), min_disparity)

    def _compute(self, left: np.ndarray, right: np.ndarray, min_disparity: int) -> np.ndarray:
        """``StereoSGBM.compute``: OpenCV's fixed-point disparities. In the three-way mode the
        matching runs in the compiled kernel where it serves (the same disparities to the bit in
        ~60 % of the time: OpenCV's wheels build it for 128-bit vectors only), then OpenCV's
        median filter and the speckle filter (compiled: OpenCV's pixels in ~2/3 of its time), as
        compute applies them."""
        if self.mode == 'sgbm_3way':
            fixed = fused.sgbm_3way(left, right, min_disparity=min_disparity, threads=cv2.getNumThreads(),
                                    **self._kernel_args)
            if fixed is not None:
                fixed = cv2.medianBlur(fixed, 3)
                window, spread = self._speckle
                if window > 0:
                    new_val, max_diff = (min_disparity - 1) * int(SGBM_SCALE), int(SGBM_SCALE) * spread
                    if not fused.filter_speckles(fixed, new_val, window, max_diff):
                        fixed, _ = cv2.filterSpeckles(fixed, new_val, window, max_diff)
                return fixed
        return self._matcher.compute(left, right)

    def disparity(self, left: np.ndarray, right: np.ndarray, camera: StereoCamera) -> tuple[np.ndarray, np.ndarray]:
        """Rectified pair -> (disparity (H, W) float32 px corrected by doffs, 0 where invalid; valid (H, W) bool)."""
        if left.shape[:2] != right.shape[:2]:
            msg = f'left image is {left.shape[1]}x{left.shape[0]} but right is {right.shape[1]}x{right.shape[0]}'
            raise CueError(msg)
        h, w = left.shape[:2]
        if (w, h) != (camera.width, camera.height):
            msg = f'images are {w}x{h} but the camera model is {camera.width}x{camera.height}'
            raise CueError(msg)
        grey_l, grey_r = grey_uint8(left), grey_uint8(right)
        min_disparity = math.floor(camera.doffs)
        self._matcher.setMinDisparity(min_disparity)
        try:
            fixed = self._fixed(grey_l, grey_r, min_disparity)
            keep = None
            if self.lr_check:
                # Right-grid disparity: matching the mirrored pair (right as reference) and
                # mirroring back gives d_R(x_r) with x_l = x_r + d_R, same sign as d_L.
                raw_r = self._raw(grey_r[:, ::-1].copy(), grey_l[:, ::-1].copy(), min_disparity)[:, ::-1]
                keep = left_right_consistent(_raw_from_fixed(fixed, min_disparity), np.ascontiguousarray(raw_r),
                                             self.lr_tolerance)
        except cv2.error as err:
            msg = f'OpenCV SGBM failed on a {w}x{h} pair: {err}'
            raise CueError(msg) from err
        # Matched (and consistent), corrected by doffs and above 0, else 0.0 and not valid.
        done = fused.sgbm_disparity(fixed, min_disparity * int(SGBM_SCALE), camera.doffs, keep)
        if done is not None:
            return done
        raw = _raw_from_fixed(fixed, min_disparity)
        valid = np.isfinite(raw) if keep is None else keep
        disp = np.where(valid, raw - np.float32(camera.doffs), np.float32(0.0)).astype(np.float32, copy=False)
        valid &= disp > 0
        disp[~valid] = 0.0
        return disp, valid
