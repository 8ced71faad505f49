"""DISFlow: a known translation, the forward-backward mask, KITTI sanity."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from drisf_ros.cues.base import CueError
from drisf_ros.cues.flow import DISFlow, forward_backward_valid
from drisf_ros.paths import shared_data

H, W = 128, 192


def translated_pair(du: float, dv: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """img1(p + (du, dv)) = img0(p): a smooth random texture moved by a known sub-pixel flow."""
    rng = np.random.default_rng(seed)
    margin = 32
    tex = cv2.GaussianBlur(rng.random((H + 2 * margin, W + 2 * margin), dtype=np.float32), (0, 0), 2.0)
    tex = (tex - tex.min()) * (255.0 / (tex.max() - tex.min()))
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    img0 = cv2.remap(tex, xs + margin, ys + margin, cv2.INTER_LINEAR)
    img1 = cv2.remap(tex, xs + margin - du, ys + margin - dv, cv2.INTER_LINEAR)
    return np.rint(img0).astype(np.uint8), np.rint(img1).astype(np.uint8)


@pytest.mark.parametrize('preset', ['fast', 'medium'])
def test_translation_recovered(preset: str) -> None:
    true = np.array([3.0, -2.0], dtype=np.float32)
    img0, img1 = translated_pair(*true)
    flow, valid = DISFlow(preset=preset).flow(img0, img1)
    assert flow.shape == (H, W, 2) and flow.dtype == np.float32 and valid.dtype == np.bool_
    err = np.linalg.norm(flow - true, axis=-1)
    assert np.median(err[valid]) < 0.2
    assert valid.mean() > 0.8


def test_pixels_leaving_the_image_are_invalid() -> None:
    img0, img1 = translated_pair(3.0, -2.0, seed=1)
    for fb_check in (True, False):
        _, valid = DISFlow(fb_check=fb_check).flow(img0, img1)
        # u + 3 > W - 1 for the last three columns, v - 2 < 0 for the first two rows.
        assert not valid[:, -3:].any()
        assert not valid[:2, :].any()
        assert valid[10:-10, 10:-10].mean() > 0.9


def test_forward_backward_valid_known_answer() -> None:
    forward = np.zeros((6, 8, 2), dtype=np.float32)
    forward[...] = (2.0, 1.0)
    backward = -forward.copy()
    # The backward flow is wrong around t1 pixel (5, 3): t0 pixels landing near it fail the round trip.
    backward[3, 5] = (0.0, 0.0)
    valid = forward_backward_valid(forward, backward, tolerance=1.0)
    expected = np.ones((6, 8), dtype=bool)
    expected[:, 6:] = False  # u + 2 > 7
    expected[5:, :] = False  # v + 1 > 5
    expected[2, 3] = False  # lands exactly on (5, 3): round trip misses by |(2, 1)| > 1
    np.testing.assert_array_equal(valid, expected)
    # Without a tolerance only the image bounds count.
    bounds_only = forward_backward_valid(forward, backward, tolerance=None)
    expected[2, 3] = True
    np.testing.assert_array_equal(bounds_only, expected)


def test_rgb_and_float_inputs_match_grey() -> None:
    img0, img1 = translated_pair(1.5, 0.5, seed=2)
    ref, ref_valid = DISFlow().flow(img0, img1)
    rgb, rgb_valid = DISFlow().flow(np.repeat(img0[..., None], 3, 2), np.repeat(img1[..., None], 3, 2))
    np.testing.assert_array_equal(rgb, ref)
    np.testing.assert_array_equal(rgb_valid, ref_valid)
    flt, _ = DISFlow().flow(img0 / 255.0, img1 / 255.0)
    np.testing.assert_array_equal(flt, ref)


def test_bad_inputs_and_options_raise() -> None:
    img0, img1 = translated_pair(1.0, 1.0)
    with pytest.raises(CueError, match='left t0 is 192x128 but left t1 is 100x128'):
        DISFlow().flow(img0, img1[:, :100])
    with pytest.raises(ValueError, match='unknown DIS preset'):
        DISFlow(preset='slow')
    with pytest.raises(ValueError, match='fb_tolerance'):
        DISFlow(fb_tolerance=0.0)


# ---- real KITTI frames ------------------------------------------------------------------------


def read_kitti_flow(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Devkit flow PNG -> ((H, W, 2) float32 (u, v) px, (H, W) bool valid). OpenCV reads B, G, R = valid, v, u."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32)
    flow = np.stack([(raw[..., 2] - 2.0**15) / 64.0, (raw[..., 1] - 2.0**15) / 64.0], axis=-1)
    return flow, raw[..., 0] > 0


@pytest.mark.parametrize('frame', ['000002', '000003'])
def test_kitti_flow_sanity(frame: str) -> None:
    root = shared_data() / 'kitti_sf15' / 'training'
    if not (root / 'image_2' / f'{frame}_10.png').is_file():
        pytest.skip(f'KITTI frame {frame} not found under {root} (set DRISF_SHARED_DATA)')
    img0 = cv2.cvtColor(cv2.imread(str(root / 'image_2' / f'{frame}_10.png')), cv2.COLOR_BGR2RGB)
    img1 = cv2.cvtColor(cv2.imread(str(root / 'image_2' / f'{frame}_11.png')), cv2.COLOR_BGR2RGB)
    gt, gt_valid = read_kitti_flow(root / 'flow_occ' / f'{frame}_10.png')
    flow, valid = DISFlow().flow(img0, img1)
    both = gt_valid & valid
    err = np.linalg.norm(flow - gt, axis=-1)
    fl = ((err > 3.0) & (err > 0.05 * np.linalg.norm(gt, axis=-1)))[both].mean()
    epe = err[both].mean()
    density = both.sum() / gt_valid.sum()
    assert fl < 0.2, f'Fl (valid only) {fl:.3f}'
    assert epe < 3.0, f'EPE (valid only) {epe:.2f} px'
    assert density > 0.5, f'density {density:.3f}'


def test_a_seeded_search_finds_a_shift_the_plain_search_misses() -> None:
    """DIS starts from zero at its coarsest scale; 40 px is beyond its reach on this image but
    not from a start 20 % short of it (a constant-velocity prediction, core.motion_prior)."""
    du, dv = 40.0, 3.0
    img0, img1 = translated_pair(du, dv)
    dis = DISFlow(preset='medium')
    inner = (slice(16, -16), slice(16 + int(du), -16))
    plain, _ = dis.flow(img0, img1)
    assert float(np.median(np.abs(plain[inner][..., 0] - du))) > 10.0
    start = np.zeros((H, W, 2), np.float32)
    start[..., 0], start[..., 1] = 0.8 * du, 0.0
    kept = start.copy()
    seeded, valid = dis.seeded_flow(img0, img1, start, -start)
    err = np.linalg.norm(seeded[inner] - np.array([du, dv], np.float32), axis=-1)
    assert float(np.median(err)) < 0.1 and float(valid[inner].mean()) > 0.7
    np.testing.assert_array_equal(start, kept)  # the caller's prediction is not overwritten
    np.testing.assert_array_equal(dis.flow(img0, img1)[0], plain)  # nor the plain search changed


def test_a_seed_of_the_wrong_size_is_refused_by_name() -> None:
    img0, img1 = translated_pair(2.0, 0.0)
    with pytest.raises(CueError, match=r'the predicted backward flow is \(4, 4, 2\), the images need \(128, 192, 2\)'):
        DISFlow().seeded_flow(img0, img1, np.zeros((H, W, 2), np.float32), np.zeros((4, 4, 2), np.float32))


@pytest.mark.parametrize('tolerance', [1.0, 0.3, None])
def test_the_compiled_check_is_numpy_s_to_the_bit(tolerance) -> None:
    """core/fused_flow.c's passes give numpy's mask (with cv2.remap's samples): flows leaving the
    image on every side, NaN and infinite ones, round trips on the tolerance (0.3 is no float32:
    numpy compares float32 there), a backward flow sampled off-grid, and targets halfway between
    two of remap's 1/32 px steps (it rounds them half to even)."""
    from drisf_ros.core import fused
    from drisf_ros.cues import flow as flow_module

    rng = np.random.default_rng(3)
    forward = (np.float32([1.5, -0.7]) + rng.normal(0.0, 0.2, (37, 53, 2))).astype(np.float32)
    forward[::6, ::4] *= np.float32(30.0)  # some leave the image on every side
    backward = (np.float32([-1.5, 0.7]) + rng.normal(0.0, 0.25, forward.shape)).astype(np.float32)
    forward[::7, ::5, 0] = np.nan
    forward[::11, ::3, 1] = np.inf
    forward[5, ::4, 1] = -np.inf
    forward[::9, 1, 0] = np.float32(51.0)  # exactly on the right edge: x 1 + 51 = W - 1
    forward[2, :, 0] = np.float32(1.0 + 1 / 64) + np.arange(53, dtype=np.float32) % 4 / np.float32(32.0)  # ties
    forward[4, :, 1] = np.float32(-0.5 - 3 / 64)
    backward[1:4] = (np.arange(53, dtype=np.float32)[:, None] * np.float32([0.37, -0.21]) - 1.0)[None]  # a slope: the tie rounding shows
    assert fused.flow_targets(forward) is not None  # the kernel serves here
    got = forward_backward_valid(forward, backward, tolerance)
    want = flow_module._forward_backward_valid_numpy(forward, backward, tolerance)
    assert got.dtype == np.bool_ and got.shape == (37, 53)
    np.testing.assert_array_equal(got, want)
    assert 0.1 < got.mean() < 0.99
    assert got[::9, 1].any() or tolerance is not None
    # A tolerance map (RAFT's) takes numpy's path.
    per_pixel = np.full((37, 53), 0.5, np.float32)
    np.testing.assert_array_equal(forward_backward_valid(forward, backward, per_pixel),
                                  flow_module._forward_backward_valid_numpy(forward, backward, per_pixel))


def test_the_compiled_check_samples_the_backward_flow_as_remap() -> None:
    """At a tolerance equal to a pixel's own round trip (numpy's, with cv2.remap's sample) the
    pixel passes, and one float32 step below it fails: so the compiled sample is remap's to the
    bit, at targets off remap's 1/32 px grid, on it and halfway between two of its steps."""
    from drisf_ros.core import fused
    from drisf_ros.cues import flow as flow_module

    rng = np.random.default_rng(8)
    h, w = 12, 20
    forward = rng.uniform(-2.0, 2.0, (h, w, 2)).astype(np.float32)
    forward[3, :, 0] = np.float32(1.0 + 1 / 64) + np.arange(w, dtype=np.float32) % 4 / np.float32(32.0)  # halfway
    forward[5, :, 1] = np.float32(0.25)  # on the grid
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    backward = np.stack([0.9 * xx - 0.4 * yy, 0.3 * yy + 0.6 * xx], -1).astype(np.float32) - 5.0  # steep: every 1/32 px shows
    u = xx + forward[..., 0]
    v = yy + forward[..., 1]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    trip = forward + flow_module.sample_flow(backward, u, v)
    norm = np.sqrt(trip[..., 0] * trip[..., 0] + trip[..., 1] * trip[..., 1])
    checked = 0
    for y, x in [(3, k) for k in range(1, 12)] + [(5, k) for k in range(0, 20, 3)] + [(8, 4), (9, 11), (0, 0)]:
        if not inside[y, x]:
            continue
        at = norm[y, x]
        assert fused.forward_backward(forward, backward, float(at))[y, x]
        assert not fused.forward_backward(forward, backward, float(np.nextafter(at, np.float32(0))))[y, x]
        checked += 1
    assert checked >= 15
