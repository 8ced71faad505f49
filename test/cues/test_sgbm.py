"""SGBMStereo: known disparities on synthetic pairs, doffs correction, left-right check, KITTI sanity."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from drisf_ros.core.geometry import StereoCamera
from drisf_ros.cues.base import CueError
from drisf_ros.cues.stereo import SGBMStereo, left_right_consistent
from drisf_ros.paths import shared_data

H, W = 120, 200
MAX_DISP = 48


def smooth_texture(rng: np.random.Generator, h: int, w: int, sigma: float = 1.5) -> np.ndarray:
    """Random texture with a few pixels of correlation, float32 in [0, 255]."""
    noise = rng.random((h, w), dtype=np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), sigma)
    tex -= tex.min()
    return tex * (255.0 / tex.max())


def sample(tex: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    return cv2.remap(tex, map_x.astype(np.float32), map_y.astype(np.float32), cv2.INTER_LINEAR)


def camera(doffs: float = 0.0) -> StereoCamera:
    return StereoCamera(fx=100.0, fy=100.0, cx=W / 2, cy=H / 2, baseline=0.5, width=W, height=H, doffs=doffs)


def shifted_pair(raw_disparity: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Left L(x) = T(x + m), right R(x) = L(x + d): every left pixel has raw disparity d."""
    rng = np.random.default_rng(seed)
    margin = 80
    tex = smooth_texture(rng, H, W + 2 * margin)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    left = sample(tex, xs + margin, ys)
    right = sample(tex, xs + margin + raw_disparity, ys)
    return np.rint(left).astype(np.uint8), np.rint(right).astype(np.uint8)


@pytest.mark.parametrize('doffs', [0.0, 5.5, -3.5])
def test_constant_disparity_recovered_and_corrected_by_doffs(doffs: float) -> None:
    true_d = 12.25
    left, right = shifted_pair(true_d + doffs)
    disp, valid = SGBMStereo(max_disparity=MAX_DISP).disparity(left, right, camera(doffs))
    assert disp.dtype == np.float32 and valid.dtype == np.bool_ and disp.shape == (H, W)
    # Interior: away from the block border and the left strip that has no match in the right image.
    interior = np.zeros((H, W), dtype=bool)
    interior[5:-5, MAX_DISP + 8 : -5] = True
    good = valid & (np.abs(disp - true_d) < 0.5)
    assert good[interior].mean() > 0.9
    assert np.all(disp[~valid] == 0.0)


def test_padding_matches_the_left_border_strip() -> None:
    true_d = 10.0
    left, right = shifted_pair(true_d, seed=4)
    # Columns with a match in the right image, but inside the strip OpenCV leaves empty.
    strip = np.zeros((H, W), dtype=bool)
    strip[5:-5, int(true_d) + 6 : MAX_DISP] = True
    disp, valid = SGBMStereo(max_disparity=MAX_DISP).disparity(left, right, camera())
    _, valid_unpadded = SGBMStereo(max_disparity=MAX_DISP, pad_border=False).disparity(left, right, camera())
    assert (valid & (np.abs(disp - true_d) < 0.5))[strip].mean() > 0.9
    assert not valid_unpadded[:, :MAX_DISP].any()
    # Left pixels whose match would lie left of the right image stay invalid.
    assert valid[:, : int(true_d) - 2].mean() < 0.1


def test_accepts_rgb_uint16_and_float_inputs() -> None:
    left, right = shifted_pair(10.0, seed=3)
    ref, ref_valid = SGBMStereo(max_disparity=MAX_DISP).disparity(left, right, camera())
    rgb = np.repeat(left[..., None], 3, axis=2), np.repeat(right[..., None], 3, axis=2)
    for l_img, r_img in [rgb, (left.astype(np.uint16) * 257, right.astype(np.uint16) * 257), (left / 255.0, right / 255.0)]:
        disp, valid = SGBMStereo(max_disparity=MAX_DISP).disparity(l_img, r_img, camera())
        np.testing.assert_array_equal(valid, ref_valid)
        np.testing.assert_allclose(disp, ref)


def occlusion_pair(bg_d: float, fg_d: float, box: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Background at ``bg_d``, a fronto-parallel square (rows r0:r1, cols c0:c1 in the left image) at ``fg_d``."""
    rng = np.random.default_rng(7)
    margin = 80
    bg = smooth_texture(rng, H, W + 2 * margin)
    fg = smooth_texture(rng, H, W + 2 * margin)
    r0, r1, c0, c1 = box
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    in_fg_left = (ys >= r0) & (ys < r1) & (xs >= c0) & (xs < c1)
    left = np.where(in_fg_left, sample(fg, xs + margin, ys), sample(bg, xs + margin, ys))
    # A right pixel x shows the square when x + fg_d lands on it in the left image.
    in_fg_right = (ys >= r0) & (ys < r1) & (xs + fg_d >= c0) & (xs + fg_d < c1)
    right = np.where(in_fg_right, sample(fg, xs + margin + fg_d, ys), sample(bg, xs + margin + bg_d, ys))
    return np.rint(left).astype(np.uint8), np.rint(right).astype(np.uint8)


def test_left_right_check_invalidates_the_occluded_strip() -> None:
    bg_d, fg_d = 8.0, 24.0
    r0, r1, c0, c1 = 30, 90, 110, 160
    left, right = occlusion_pair(bg_d, fg_d, (r0, r1, c0, c1))
    # Background left pixels in [c0 - (fg_d - bg_d), c0) project behind the square in the right image.
    strip = np.zeros((H, W), dtype=bool)
    strip[r0 + 4 : r1 - 4, int(c0 - (fg_d - bg_d)) + 2 : c0 - 2] = True
    # Speckle, uniqueness and OpenCV's internal check off: only our left-right check can reject the strip.
    bare = {'max_disparity': MAX_DISP, 'speckle_window': 0, 'uniqueness': 0, 'opencv_disp12_max_diff': None}
    disp, valid = SGBMStereo(**bare).disparity(left, right, camera())
    _, valid_unchecked = SGBMStereo(**bare, lr_check=False).disparity(left, right, camera())
    assert valid_unchecked[strip].mean() > 0.9  # the matcher guesses there
    assert valid[strip].mean() < 0.1
    # With the defaults (all filters on) the strip is invalid too.
    _, valid_default = SGBMStereo(max_disparity=MAX_DISP).disparity(left, right, camera())
    assert valid_default[strip].mean() < 0.1
    # The square and the visible background keep their disparities.
    square = np.zeros((H, W), dtype=bool)
    square[r0 + 4 : r1 - 4, c0 + 4 : c1 - 4] = True
    assert (valid & (np.abs(disp - fg_d) < 0.5))[square].mean() > 0.9
    visible_bg = np.zeros((H, W), dtype=bool)
    visible_bg[5:-5, MAX_DISP + 8 : c0 - 30] = True
    assert (valid & (np.abs(disp - bg_d) < 0.5))[visible_bg].mean() > 0.9


def test_left_right_consistent_known_answer() -> None:
    d_left = np.array([[2.0, 2.0, 2.0, 2.0, np.nan, 1.0]], dtype=np.float32)
    d_right = np.array([[2.0, 2.0, 5.0, 2.0, 2.0, 2.0]], dtype=np.float32)
    # x=0,1: x - d < 0 (no match); x=2 -> xr=0 agrees; x=3 -> xr=1 agrees; x=4: NaN; x=5 -> xr=4: |1-2| = 1.
    np.testing.assert_array_equal(left_right_consistent(d_left, d_right, 1.0), [[False, False, True, True, False, True]])
    np.testing.assert_array_equal(left_right_consistent(d_left, d_right, 0.5), [[False, False, True, True, False, False]])


def test_bad_inputs_and_options_raise() -> None:
    left, right = shifted_pair(10.0)
    with pytest.raises(CueError, match='left image is 200x120 but right is 100x120'):
        SGBMStereo().disparity(left, right[:, :100], camera())
    with pytest.raises(CueError, match='camera model'):
        SGBMStereo().disparity(left[:, :100], right[:, :100], camera())
    with pytest.raises(ValueError, match='multiple of 16'):
        SGBMStereo(max_disparity=100)
    with pytest.raises(ValueError, match='odd'):
        SGBMStereo(block_size=4)
    with pytest.raises(ValueError, match='opencv_disp12_max_diff'):
        SGBMStereo(opencv_disp12_max_diff=-1)
    with pytest.raises(ValueError, match='unknown SGBM mode'):
        SGBMStereo(mode='fast')


# ---- real KITTI frames ------------------------------------------------------------------------


def kitti_camera(calib: Path, width: int, height: int) -> StereoCamera:
    rows = {}
    for line in calib.read_text().splitlines():
        key, _, values = line.partition(':')
        rows[key.strip()] = values
    p2 = np.array(rows['P_rect_02'].split(), dtype=np.float64).reshape(3, 4)
    p3 = np.array(rows['P_rect_03'].split(), dtype=np.float64).reshape(3, 4)
    fx = p2[0, 0]
    return StereoCamera(
        fx=fx, fy=p2[1, 1], cx=p2[0, 2], cy=p2[1, 2], baseline=(p2[0, 3] - p3[0, 3]) / fx,
        width=width, height=height, doffs=p2[0, 2] - p3[0, 2],
    )


@pytest.mark.parametrize('frame', ['000002', '000003'])
def test_kitti_d1_sanity(frame: str) -> None:
    root = shared_data() / 'kitti_sf15' / 'training'
    if not (root / 'image_2' / f'{frame}_10.png').is_file():
        pytest.skip(f'KITTI frame {frame} not found under {root} (set DRISF_SHARED_DATA)')
    left = cv2.cvtColor(cv2.imread(str(root / 'image_2' / f'{frame}_10.png')), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(str(root / 'image_3' / f'{frame}_10.png')), cv2.COLOR_BGR2RGB)
    gt = cv2.imread(str(root / 'disp_occ_0' / f'{frame}_10.png'), cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0
    cam = kitti_camera(root / 'calib_cam_to_cam' / f'{frame}.txt', left.shape[1], left.shape[0])
    disp, valid = SGBMStereo().disparity(left, right, cam)
    has_gt = gt > 0
    both = has_gt & valid
    err = np.abs(disp - gt)
    d1 = ((err > 3.0) & (err > 0.05 * gt))[both].mean()
    density = both.sum() / has_gt.sum()
    assert d1 < 0.15, f'D1 (valid only) {d1:.3f}'
    assert density > 0.5, f'density {density:.3f}'
