"""The compiled three-way SGBM (core/fused_sgbm.c) against OpenCV's StereoSGBM: the same
disparities to the bit, for every parameter the stereo cue passes, on textured, real-looking
and flat (all ties) images, in both of its vector widths, and the cases where it hands the work
back to OpenCV."""

import ctypes
import os
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from drisf_ros.core import fused
from drisf_ros.core.geometry import StereoCamera
from drisf_ros.cues.stereo import SGBMStereo

LANES = fused.sgbm_lanes()
needs_kernel = pytest.mark.skipif(LANES == 0, reason='the SGBM kernel needs a C compiler and an AVX2 CPU')


def scene(seed: int, h: int, w: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """A rectified grey pair: 'texture' (noise seen at a few depths), 'blocks' (smooth shapes
    with edges, like a street) or 'flat' (one grey with sparse stripes: ties everywhere)."""
    rng = np.random.default_rng(seed)
    if kind == 'flat':
        left = np.full((h, w), int(rng.integers(0, 256)), np.uint8)
        left[:, ::7] = 255
        return left, left.copy()
    if kind == 'texture':
        base = rng.integers(0, 256, (h, w + 64), dtype=np.uint8)
    else:
        yy, xx = np.mgrid[0:h, 0 : w + 64]
        base = (120 + 60 * np.sin(xx / 9.0) * np.cos(yy / 7.0) + 40 * ((xx // 23 + yy // 11) % 2)).astype(np.uint8)
        base = cv2.GaussianBlur(base, (3, 3), 0)
    left = base[:, 32 : 32 + w].copy()
    shift = np.where(np.arange(h)[:, None] < h // 2, 5, 17)  # two depths: an edge across the image
    cols = np.clip(np.arange(w)[None, :] + 32 + shift, 0, w + 63)
    right = np.take_along_axis(base, cols, axis=1).astype(np.int16)
    right = np.clip(right + rng.integers(-6, 7, right.shape), 0, 255).astype(np.uint8)
    return left, right


def opencv(left, right, min_d, num_d, block, p1, p2, cap, uniqueness, disp12):
    matcher = cv2.StereoSGBM_create(minDisparity=min_d, numDisparities=num_d, blockSize=block, P1=p1, P2=p2,
                                    disp12MaxDiff=disp12, preFilterCap=cap, uniquenessRatio=uniqueness,
                                    speckleWindowSize=0, speckleRange=0, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    return matcher.compute(left, right)  # the 3x3 median is part of compute


def kernel(left, right, min_d, num_d, block, p1, p2, cap, uniqueness, disp12, threads=1):
    got = fused.sgbm_3way(left, right, min_disparity=min_d, num_disparities=num_d, block_size=block, p1=p1, p2=p2,
                          pre_filter_cap=cap, uniqueness=uniqueness, disp12_max_diff=disp12, threads=threads)
    return None if got is None else cv2.medianBlur(got, 3)


def kernel_of(lib):
    """``kernel`` on another build of fused_sgbm.c (a ctypes library)."""

    def run(left, right, min_d, num_d, block, p1, p2, cap, uniqueness, disp12):
        out = np.empty(left.shape, np.int16)
        code = lib.drisf_sgbm_3way(left.shape[0], left.shape[1], left.ctypes.data, right.ctypes.data, min_d, num_d,
                                   block, p1, p2, cap, uniqueness, disp12, out.ctypes.data, 1)
        assert code == 0
        return cv2.medianBlur(out, 3)

    return run


# (h, w, kind, min_d, num_d, block, p1, p2, pre-filter cap, uniqueness, disp12 max diff)
CASES = [
    (60, 200, 'texture', 0, 64, 5, 200, 800, 63, 10, 1),  # the stereo cue's settings, smaller
    (60, 200, 'blocks', 0, 64, 5, 200, 800, 63, 10, 1 << 20),  # disp12 "off", as stereo.py writes it
    (41, 180, 'blocks', -3, 96, 3, 72, 288, 31, 15, 2),  # negative min disparity
    (33, 150, 'texture', 4, 32, 7, 8, 32, 5, 0, 1),  # uniqueness off, a low cap
    (47, 220, 'blocks', 0, 128, 9, 8, 3000, 63, 5, 1),  # P2 large
    (50, 170, 'blocks', 0, 32, 1, 0, 0, 63, 10, 1),  # block 1, OpenCV's default penalties
    (9, 120, 'texture', 0, 32, 5, 200, 800, 63, 10, 1),  # so short that the stripes' warm-up rows wrap
    (40, 160, 'flat', 0, 32, 5, 200, 800, 63, 10, 1),  # ties: OpenCV's 8-lane choice among them
    (40, 160, 'flat', 2, 64, 3, 8, 32, 63, 0, 1 << 20),
]


@needs_kernel
@pytest.mark.parametrize('case', CASES, ids=[f'{c[2]}-{c[0]}x{c[1]}-d{c[4]}-b{c[5]}' for c in CASES])
def test_kernel_gives_opencvs_disparities(case):
    h, w, kind, *params = case
    left, right = scene(h * 1000 + w, h, w, kind)
    want = opencv(left, right, *params)
    got = kernel(left, right, *params)
    assert got is not None
    assert (want != (params[0] - 1) * 16).mean() > 0.2, 'the case should have many valid disparities'
    np.testing.assert_array_equal(got, want)


@needs_kernel
def test_threads_give_the_same_disparities():
    left, right = scene(3, 90, 240, 'blocks')
    params = (0, 64, 5, 200, 800, 63, 10, 1)
    np.testing.assert_array_equal(kernel(left, right, *params, threads=1), kernel(left, right, *params, threads=3))


@needs_kernel
@pytest.mark.parametrize('lr_check', [False, True])
def test_stereo_cue_is_unchanged_by_the_kernel(monkeypatch, lr_check):
    """SGBMStereo with the kernels (OpenCV's median filter, then the compiled speckle filter and
    disparity step) against the same cue with DRISF_KERNEL=eager, which leaves all of it to
    OpenCV and numpy."""
    left, right = scene(11, 96, 320, 'blocks')
    camera = StereoCamera(fx=300.0, fy=300.0, cx=160.0, cy=48.0, baseline=0.5, width=320, height=96)
    stereo = SGBMStereo(max_disparity=64, lr_check=lr_check)
    got = stereo.disparity(left, right, camera)
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    assert fused.sgbm_3way(left, right, min_disparity=0, num_disparities=64, block_size=5, p1=200, p2=800,
                           pre_filter_cap=63, uniqueness=10, disp12_max_diff=1, threads=1) is None
    want = stereo.disparity(left, right, camera)
    assert want[1].mean() > 0.3
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


@needs_kernel
@pytest.mark.parametrize('change', [dict(num_disparities=LANES * 3 // 2), dict(p2=40_000), dict(block_size=9)],
                         ids=['disparities-not-in-lanes', 'p2-past-int16', 'no-wider-than-range-and-half-block'])
def test_kernel_hands_back_what_it_cannot_match(change):
    """None (stereo.py then calls OpenCV) where the vectors cannot hold the search range, P2
    overflows int16, or OpenCV's own first block sum reads past a row this narrow."""
    left, right = scene(5, 20, 36 if 'block_size' in change else 200, 'texture')  # 36 = 32 disparities + 9 // 2
    args = dict(min_disparity=0, num_disparities=32, block_size=5, p1=8, p2=32, pre_filter_cap=63, uniqueness=10,
                disp12_max_diff=1, threads=1) | change
    assert fused.sgbm_3way(left, right, **args) is None


@pytest.mark.skipif(LANES != 32, reason='the kernel here is already the AVX2 build (or there is none)')
def test_avx2_build_gives_opencvs_disparities(tmp_path):
    """The 16-lane build that AVX2-only CPUs get, compiled here without AVX-512, on every case."""
    compiler = os.environ.get('CC', 'cc')
    if shutil.which(compiler) is None:
        pytest.skip(f'no C compiler {compiler!r}')
    source = fused.SOURCES[0].with_name('fused_sgbm.c')
    target = tmp_path / 'sgbm_avx2.so'
    flags = [f for f in fused.flags_for(fused.SOURCES[0].with_name('fused_sgbm.c')) if f != '-shared'] + ['-shared', '-mno-avx512f']
    subprocess.run([compiler, *flags, '-o', str(target), str(source)], check=True, capture_output=True, timeout=300)
    lib = ctypes.CDLL(str(target))
    lib.drisf_sgbm_3way.argtypes = [ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p,
                                    *[ctypes.c_int] * 8, ctypes.c_void_p, ctypes.c_int]
    assert lib.drisf_sgbm_lanes() == 16
    run = kernel_of(lib)
    for h, w, kind, *params in CASES + [(30, 150, 'blocks', 0, 48, 5, 200, 800, 63, 10, 1)]:
        left, right = scene(h * 1000 + w, h, w, kind)
        np.testing.assert_array_equal(run(left, right, *params), opencv(left, right, *params), err_msg=f'{kind} {params}')


def test_kernel_refuses_images_of_two_sizes():
    with pytest.raises(ValueError, match='two grey images of one size'):
        fused.sgbm_3way(np.zeros((8, 64), np.uint8), np.zeros((8, 60), np.uint8), min_disparity=0, num_disparities=16,
                        block_size=3, p1=8, p2=32, pre_filter_cap=63, uniqueness=10, disp12_max_diff=1, threads=1)


needs_library = pytest.mark.skipif(fused.sgbm_disparity(np.zeros((1, 1), np.int16), 0, 0.0) is None,
                                   reason='the compiled kernels need a C compiler')


def speckle_case(seed: int) -> tuple[np.ndarray, int, int, int]:
    """A small int16 image of few levels (so regions join and split), some pixels already
    new_val, and the filter's three parameters."""
    rng = np.random.default_rng(seed)
    h, w = (int(n) for n in rng.integers(1, 40, 2))
    step = int(rng.integers(1, 4))
    image = np.ascontiguousarray((rng.integers(-3, 4, (h, w)) * step).astype(np.int16))
    return image, int(rng.integers(-3, 3)) * step, int(rng.integers(0, 30)), int(rng.integers(0, 2 * step + 1))


@needs_library
@pytest.mark.parametrize('seed', range(60))
def test_speckle_filter_gives_opencvs_pixels(seed):
    """fused.filter_speckles against cv2.filterSpeckles: the regions of 4-neighbours within
    max_diff, up to max_size pixels, become new_val (one row, one column and U-shaped regions
    that join late among them)."""
    image, new_val, max_size, max_diff = speckle_case(seed)
    want = image.copy()
    cv2.filterSpeckles(want, new_val, max_size, max_diff)
    got = image.copy()
    assert fused.filter_speckles(got, new_val, max_size, max_diff)
    np.testing.assert_array_equal(got, want)


@needs_kernel
@pytest.mark.parametrize('kind', ['texture', 'blocks'])
def test_speckle_filter_on_matched_disparities(kind):
    """On the matcher's own output, with the stereo cue's window and range: the same pixels, and
    the filter does remove some (the comparison is not of an image it leaves alone)."""
    left, right = scene(21, 120, 360, kind)
    fixed = kernel(left, right, 0, 64, 5, 200, 800, 63, 10, 1)
    want = fixed.copy()
    cv2.filterSpeckles(want, -16, 100, 32)
    got = fixed.copy()
    assert fused.filter_speckles(got, -16, 100, 32)
    assert (want != fixed).sum() > 10
    np.testing.assert_array_equal(got, want)


def test_speckle_filter_refuses_what_it_cannot_change_in_place():
    with pytest.raises(ValueError, match='writable C-contiguous'):
        fused.filter_speckles(np.zeros((8, 16), np.int16)[:, ::2], 0, 10, 1)
    with pytest.raises(ValueError, match='int16'):
        fused.filter_speckles(np.zeros((8, 16), np.float32), 0, 10, 1)


@needs_library
@pytest.mark.parametrize('with_keep', [False, True])
def test_disparity_step_gives_numpys(with_keep):
    """fused.sgbm_disparity on a padded image's columns (a row stride wider than the rows)
    against stereo.py's numpy steps: fixed / 16 - float32(doffs) where matched, kept and above 0."""
    rng = np.random.default_rng(4)
    padded = rng.integers(-80, 400, (30, 90)).astype(np.int16)
    fixed = padded[:, 17:77]
    min_fixed, doffs = 16 * -1, 3.3
    keep = rng.random(fixed.shape) > 0.3 if with_keep else None
    disp, valid = fused.sgbm_disparity(fixed, min_fixed, doffs, keep)
    raw = fixed.astype(np.float32) / np.float32(16.0)
    want_valid = (fixed >= min_fixed) & (True if keep is None else keep)
    want = np.where(want_valid, raw - np.float32(doffs), np.float32(0.0)).astype(np.float32)
    want_valid &= want > 0
    want[~want_valid] = 0.0
    assert 0.2 < want_valid.mean() < 0.9 and (fixed < min_fixed).any() and ((raw - np.float32(doffs) <= 0) & (fixed >= min_fixed)).any()
    np.testing.assert_array_equal(valid, want_valid)
    np.testing.assert_array_equal(disp, want)
