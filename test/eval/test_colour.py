"""Error maps, colourings and the bar chart: known colours at known pixels."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from drisf_ros.core import fused
from drisf_ros.eval import colour
from drisf_ros.viz import colour as maps

LC0 = (49, 54, 149)     # devkit log scale, n < 0.0625
LC_OUT = (254, 224, 144)  # first bin at or above the outlier threshold n = 1


def test_log_error_colour_bins() -> None:
    n = np.array([0.0, 0.07, 0.99, 1.0, 3.9, 20.0, np.nan])
    expected = [LC0, (69, 117, 180), (224, 243, 248), LC_OUT, (253, 174, 97), (165, 0, 38), (0, 0, 0)]
    np.testing.assert_array_equal(colour.log_error_colours(n), expected)


def test_disparity_error_image_perfect_dilated_and_halved() -> None:
    gt = np.full((5, 6), 40.0, np.float32)
    valid = np.ones((5, 6), bool)
    img = colour.disparity_error_image(gt.copy(), (gt, valid))
    # Interior pixels paint 3x3 blocks, which cover the border too.
    assert img.shape == (5, 6, 3) and img.dtype == np.uint8
    assert (img == LC0).all()
    noc_valid = valid.copy()
    noc_valid[:, 3:] = False
    img = colour.disparity_error_image(gt.copy(), (gt, valid), (gt, noc_valid), dilate=False)
    np.testing.assert_array_equal(img[2, 1], LC0)
    np.testing.assert_array_equal(img[2, 4], (24, 27, 74))  # uint8 * 0.5, truncated


def test_disparity_error_image_outlier_and_invalid() -> None:
    gt = np.full((4, 4), 40.0, np.float32)
    valid = np.ones((4, 4), bool)
    valid[0, 0] = False
    est = gt.copy()
    est[1, 2] = 44.0  # 4 px and 10 %: n = min(4/3, 2) -> [1, 2) bin
    img = colour.disparity_error_image(est, (gt, valid), dilate=False)
    np.testing.assert_array_equal(img[1, 2], LC_OUT)
    np.testing.assert_array_equal(img[0, 0], (0, 0, 0))
    np.testing.assert_array_equal(img[3, 3], LC0)
    grey = colour.disparity_error_image(est, (gt, valid), log_colours=False, dilate=False)
    np.testing.assert_array_equal(grey[1, 2], (204, 204, 204))  # 4 / 5 * 255
    np.testing.assert_array_equal(grey[2, 2], (0, 0, 0))


def test_dilation_follows_the_devkit_raster_order() -> None:
    gt = np.full((4, 5), 40.0, np.float32)
    valid = np.zeros((4, 5), bool)
    valid[1, 1] = valid[1, 2] = True
    est = gt.copy()
    est[1, 2] = 100.0  # the later pixel is an outlier (n = 20 -> last bin)
    img = colour.disparity_error_image(est, (gt, valid))
    np.testing.assert_array_equal(img[0, 0], LC0)         # only (1, 1) reaches it
    np.testing.assert_array_equal(img[1, 1], (165, 0, 38))  # overlap: (1, 2) painted later
    np.testing.assert_array_equal(img[2, 3], (165, 0, 38))
    np.testing.assert_array_equal(img[3, 0], (0, 0, 0))


def test_error_images_interpolate_when_given_validity() -> None:
    gt = np.full((3, 5), 40.0, np.float32)
    valid = np.ones((3, 5), bool)
    est = gt.copy()
    est[:, 2] = 0.0
    est_valid = np.ones((3, 5), bool)
    est_valid[:, 2] = False
    img = colour.disparity_error_image(est, (gt, valid), est_valid=est_valid, dilate=False)
    assert (img == LC0).all()
    flow_gt = np.zeros((3, 5, 2), np.float32)
    flow_gt[..., 0] = 10.0
    f_est = flow_gt.copy()
    f_est[1, 1] = (10.0, 5.0)  # EPE 5 px = 50 % -> n = min(5/3, 10) in [1, 2)
    img = colour.flow_error_image(f_est, (flow_gt, valid), dilate=False)
    np.testing.assert_array_equal(img[1, 1], LC_OUT)
    np.testing.assert_array_equal(img[0, 0], LC0)


def test_scene_flow_error_image_takes_the_worst_of_three() -> None:
    h, w = 4, 4
    valid = np.ones((h, w), bool)
    d0 = np.full((h, w), 40.0, np.float32)
    d1 = np.full((h, w), 30.0, np.float32)
    fl = np.zeros((h, w, 2), np.float32)
    gt = {'disp_occ_0': (d0, valid), 'disp_occ_1': (d1, valid), 'flow_occ': (fl, valid)}
    e1 = d1.copy()
    e1[2, 2] = 60.0  # D2 wrong by 30 px at 30 px: n = min(10, 20) in [8, 16)
    img = colour.scene_flow_error_image(d0.copy(), e1, fl.copy(), gt, dilate=False)
    np.testing.assert_array_equal(img[2, 2], (215, 48, 39))
    np.testing.assert_array_equal(img[1, 1], LC0)
    with pytest.raises(Exception, match='flow_occ'):
        colour.scene_flow_error_image(d0, d1, fl, {'disp_occ_0': (d0, valid), 'disp_occ_1': (d1, valid)})


def test_disparity_colours() -> None:
    d = np.array([[0.0, 114.0, 1000.0, 500.0]], np.float32)
    valid = np.array([[True, True, True, False]])
    img = maps.disparity_to_colour(d, valid, max_disp=1000.0)
    np.testing.assert_array_equal(img[0, 0], (0, 0, 0))      # map knot 0: black
    np.testing.assert_array_equal(img[0, 1], (0, 0, 255))    # knot 1 at 114 / 1000: blue
    np.testing.assert_array_equal(img[0, 2], (255, 255, 255))  # max: white
    np.testing.assert_array_equal(img[0, 3], (0, 0, 0))      # invalid
    # Default scale: the largest valid value.
    np.testing.assert_array_equal(maps.disparity_to_colour(d, valid)[0, 2], (255, 255, 255))


@pytest.fixture(params=['kernel', 'numpy'])
def picture_path(request, monkeypatch) -> str:
    """The wheel pictures by the compiled kernel (core/fused_pictures.c) and by numpy."""
    if request.param == 'numpy':
        monkeypatch.setenv('DRISF_KERNEL', 'eager')
    else:
        monkeypatch.delenv('DRISF_KERNEL', raising=False)
        if shutil.which(os.environ.get('CC', 'cc')) is None:
            pytest.skip('no C compiler on PATH: the pictures use numpy here')
        assert fused.library(False) is not None  # the kernel builds here: the pictures take it
    return request.param


def test_flow_wheel_directions(picture_path) -> None:
    flow = np.array([[[0, 0], [4, 0], [-4, 0], [0, 4], [0, -4], [2, 0], [9, 9]]], np.float32)
    valid = np.ones((1, 7), bool)
    valid[0, 6] = False
    img = maps.flow_to_colour(flow, valid).astype(int)
    np.testing.assert_array_equal(img[0, 0], (255, 255, 255))  # no motion: white
    np.testing.assert_array_equal(img[0, 1], (255, 0, 0))      # right: red
    np.testing.assert_array_equal(img[0, 2], (0, 209, 255))    # left: cyan (wheel entry 27)
    assert np.abs(img[0, 3] - (255, 229, 0)).max() <= 1        # down: yellow-orange
    assert np.abs(img[0, 4] - (88, 0, 255)).max() <= 1         # up: blue-violet
    np.testing.assert_array_equal(img[0, 5], (255, 127, 127))  # half the max: halfway to white
    np.testing.assert_array_equal(img[0, 6], (0, 0, 0))        # invalid
    kitti_img = maps.flow_to_colour_kitti(flow, valid)
    np.testing.assert_array_equal(kitti_img[0, 0], (0, 0, 0))  # the devkit's hsvToRgb: zero saturation is black
    np.testing.assert_array_equal(kitti_img[0, 1], (255, 0, 0))  # hue 0, saturated
    np.testing.assert_array_equal(kitti_img[0, 2], (0, 255, 255))


def test_scene_flow_colours(picture_path) -> None:
    sf = np.array([[[0, 0, 0], [0, 0, 2], [2, 0, 0], [0, 0, -1], [0, 1, 0], [np.nan, 0, 0]]], np.float32)
    img = maps.scene_flow_to_colour(sf).astype(int)
    np.testing.assert_array_equal(img[0, 0], (255, 255, 255))  # still
    assert np.abs(img[0, 1] - (88, 0, 255)).max() <= 1       # forwards: the wheel's "up"
    np.testing.assert_array_equal(img[0, 2], (255, 0, 0))      # right
    assert img[0, 3, 1] > 200 and img[0, 3, 2] < 150           # backwards, half: light yellow-orange
    np.testing.assert_array_equal(img[0, 4], (127, 127, 127))  # purely vertical: grey by magnitude
    np.testing.assert_array_equal(img[0, 5], (0, 0, 0))        # invalid


def test_the_picture_kernel_paints_what_numpy_paints(monkeypatch) -> None:
    """The same colours from both paths, pixel for pixel, on a full-size random field with NaN,
    inf, signed zeros, zero and purely vertical vectors, with and without a validity mask and a
    given maximum (the kernel takes its angles from numpy's arctan2)."""
    if shutil.which(os.environ.get('CC', 'cc')) is None:
        pytest.skip('no C compiler on PATH: nothing to compare')
    rng = np.random.default_rng(3)
    h, w = 370, 1226
    sf = rng.normal(size=(h, w, 3)).astype(np.float32)
    sf[rng.random((h, w)) < 0.2] = np.nan
    sf[:5] = 0.0
    sf[5:8, :, 0] = sf[5:8, :, 2] = 0.0      # purely vertical
    sf[8:10, :, 0], sf[8:10, :, 2] = 1.0, -0.0
    flow = (rng.normal(size=(h, w, 2)) * 10).astype(np.float32)
    flow[:3] = 0.0
    flow[3:6, :, 1] = -0.0
    flow[rng.random((h, w)) < 0.1] = np.inf
    valid = rng.random((h, w)) < 0.9
    for draw, field in ((maps.scene_flow_to_colour, sf), (maps.flow_to_colour, flow)):
        for mask, top in ((None, None), (valid, None), (None, 2.0), (valid, 2.0)):
            monkeypatch.delenv('DRISF_KERNEL', raising=False)
            fast = draw(field, mask, top)
            monkeypatch.setenv('DRISF_KERNEL', 'eager')
            slow = draw(field, mask, top)
            assert fast.dtype == np.uint8 and fast.shape == (h, w, 3)
            np.testing.assert_array_equal(fast, slow, err_msg=draw.__name__)  # the seam's signed zeros included


def test_the_disparity_and_instance_kernels_paint_exactly_what_numpy_paints(monkeypatch) -> None:
    """Every pixel the same from both paths: disparities on every bin edge, past both ends, NaN,
    +-inf, under a validity mask or not, a given or a measured saturation; and instance ids."""
    if shutil.which(os.environ.get('CC', 'cc')) is None:
        pytest.skip('no C compiler on PATH: nothing to compare')
    rng = np.random.default_rng(5)
    h, w = 370, 1226
    d = rng.uniform(-5.0, 200.0, (h, w)).astype(np.float32)
    d[rng.random((h, w)) < 0.05] = np.nan
    d[0, :6] = [np.inf, -np.inf, 0.0, 192.0, 1e30, -0.0]
    edges = maps._DISP_TABLES[0]
    d[1, : len(edges)] = (edges * 192.0).astype(np.float32)            # exactly on the bin edges
    d[2, : len(edges)] = np.nextafter((edges * 192.0).astype(np.float32), np.float32(0.0))
    valid = rng.random((h, w)) < 0.9
    ids = rng.integers(-3, 40, (h, w))

    def both(draw, *args, **kw):
        monkeypatch.delenv('DRISF_KERNEL', raising=False)
        fast = draw(*args, **kw)
        monkeypatch.setenv('DRISF_KERNEL', 'eager')
        return fast, draw(*args, **kw)

    for mask in (None, valid):
        for top in (192.0, 80.0, None):
            fast, slow = both(maps.disparity_to_colour, d, mask, max_disp=top)
            assert fast.dtype == np.uint8 and fast.shape == (h, w, 3)
            np.testing.assert_array_equal(fast, slow)
    fast, slow = both(maps.instance_colours, ids)
    np.testing.assert_array_equal(fast, slow)
    assert tuple(fast[ids <= 0][0]) == maps.BACKGROUND_RGB


def test_write_png_uses_rgb_order(tmp_path: Path) -> None:
    rgb = np.zeros((2, 2, 3), np.uint8)
    rgb[..., 0] = 255
    maps.write_png(tmp_path / 'sub' / 'red.png', rgb)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / 'sub' / 'red.png'))[0, 0], (0, 0, 255))


def test_bar_chart_heights_follow_values(tmp_path: Path) -> None:
    groups = {'D1-all': {'raw cues': 14.43, 'DRISF': 2.0}, 'SF-all': {'raw cues': 25.07, 'DRISF': 6.31}}
    rgb = colour.bar_chart(groups, tmp_path / 'bars.png', 'before / after')
    assert rgb.shape == (480, 900, 3)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / 'bars.png'))[..., ::-1], rgb)
    first = np.array([31, 119, 180])   # palette entry 0 (RGB)
    second = np.array([255, 127, 14])  # palette entry 1
    mask_a = (rgb == first).all(-1)
    mask_b = (rgb == second).all(-1)
    # Per-group bar heights: left half is D1-all, right half SF-all (legend rows excluded).
    plot = slice(0, 480 - 70)
    heights = {}
    for name, mask in (('raw', mask_a), ('drisf', mask_b)):
        for g, cols in (('D1', slice(70, 485)), ('SF', slice(485, 880))):
            heights[(name, g)] = mask[plot, cols].any(axis=1).sum()
    assert heights[('raw', 'SF')] / heights[('raw', 'D1')] == pytest.approx(25.07 / 14.43, rel=0.03)
    assert heights[('drisf', 'SF')] / heights[('drisf', 'D1')] == pytest.approx(6.31 / 2.0, rel=0.06)
    with pytest.raises(ValueError, match='at least one'):
        colour.bar_chart({}, None, '')


def test_instance_colours_are_the_palette_per_id_whatever_the_ids() -> None:
    # Few small ids (a table per id in range), ids far apart (sorted), negative ids, no pixels.
    rng = np.random.default_rng(1)
    for ids in (rng.integers(0, 9, (50, 70)), rng.integers(-3, 5, (20, 30)), np.array([[0, 1 << 20, 5]]), np.zeros((0, 4), int)):
        want = np.rint(maps.id_colours(ids) * 255.0).astype(np.uint8)
        np.testing.assert_array_equal(maps.instance_colours(ids), want)
    assert tuple(maps.instance_colours(np.array([[0]]))[0, 0]) == maps.BACKGROUND_RGB
