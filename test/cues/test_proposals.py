"""Geometric + motion instance proposals on synthetic scenes with exact instance maps."""

import numpy as np
import pytest

from drisf_ros.cues.base import InstanceContext
from drisf_ros.cues.proposals import MotionProposals
from drisf_ros.synthetic import make_pair


def context_from_pair(pair, external=None) -> InstanceContext:
    """Ground-truth cues: what a perfect stereo and flow network would give."""
    flow = np.nan_to_num(pair.flow).astype(np.float32)
    return InstanceContext(
        left0=pair.frame0.left, left1=pair.frame1.left, camera=pair.camera,
        disparity0=pair.disparity0.astype(np.float32), valid0=np.ones(pair.instances.shape, bool),
        disparity1=pair.disparity1.astype(np.float32), valid1=np.ones(pair.instances.shape, bool),
        flow=flow, flow_valid=np.isfinite(pair.flow).all(-1), external=external,
    )


def best_iou(ids: np.ndarray, truth: np.ndarray) -> tuple[float, int]:
    best, best_id = 0.0, 0
    for i in np.unique(ids):
        if i == 0:
            continue
        iou = ((ids == i) & truth).sum() / ((ids == i) | truth).sum()
        if iou > best:
            best, best_id = float(iou), int(i)
    return best, best_id


@pytest.fixture(scope='module', params=[2, 3])
def pair(request):
    return make_pair(width=640, height=192, seed=request.param, n_cars=4, car_distance=(10.0, 25.0))


def moving_cars(pair, min_pixels=500):
    ids, counts = np.unique(pair.instances, return_counts=True)
    return [int(i) for i, n in zip(ids, counts) if i and i not in pair.parked_ids and n >= min_pixels]


def test_proposals_find_the_moving_cars_and_leave_parked_ones_in_the_background(pair):
    result = MotionProposals().instances(context_from_pair(pair))
    moving = moving_cars(pair)
    assert moving
    for car in moving:
        iou, _ = best_iou(result.ids, pair.instances == car)
        assert iou > 0.5, (car, iou)
    for parked in pair.parked_ids:
        mask = pair.instances == parked
        if mask.sum() >= 500:
            # A parked car moves with the static world: it must not become an object.
            assert (result.ids[mask] > 0).mean() < 0.2, parked
    assert all(result.classes[i] == 'moving' for i in np.unique(result.ids) if i)


def test_a_moving_car_missing_from_the_external_masks_is_still_found(pair):
    moving = moving_cars(pair)
    kept, missed = moving[0], moving[-1]
    if kept == missed:
        pytest.fail('the scene needs two moving cars for this test')
    external = np.where(pair.instances == kept, 40, 0).astype(np.int32)
    result = MotionProposals().instances(context_from_pair(pair, external=external))
    assert (result.ids[pair.instances == kept] == 40).all()
    assert result.classes[40] == 'external'
    iou, found_id = best_iou(result.ids, pair.instances == missed)
    assert iou > 0.5 and found_id not in (0, 40)
    assert result.classes[found_id] == 'moving'


def test_a_car_far_ahead_inside_a_segment_wider_than_any_car_is_found():
    # The bundled sample's scene, pair 15: car 2 drives ahead a little faster than the ego car,
    # ~40 m away; it shares its depth with the facades on both sides, so its above-ground segment
    # spans the image and is too wide to be one object.
    from bags.synthetic import SAMPLE_OPTIONS
    from drisf_ros.synthetic import make_sequence

    keys = ('n_frames', 'width', 'height', 'seed', 'n_cars', 'n_parked')
    pair = make_sequence(**{k: SAMPLE_OPTIONS[k] for k in keys}).pair(15)
    car = pair.instances == 2
    assert 200 < car.sum() < 0.01 * car.size * 1.2
    result = MotionProposals().instances(context_from_pair(pair))
    iou, found = best_iou(result.ids, car)
    assert iou > 0.5, iou
    assert result.classes[found] == 'moving'
    # Nothing static became an object.
    assert (pair.instances[result.ids > 0] > 0).mean() > 0.8


def test_the_compiled_ego_residuals_match_eager_torch(pair, monkeypatch):
    """core/fused_residuals.c against the eager code: residuals at noisy flow and disparity, points
    the ego motion hides at t1, invalid t1 disparities and targets outside the image; and the
    proposals they give are the same instances."""
    import torch

    from drisf_ros.core.geometry import backproject, from_rotation_translation, pixel_grid, se3_exp

    rng = np.random.default_rng(0)
    h, w = pair.instances.shape
    cam = pair.camera
    d0 = torch.as_tensor(pair.disparity0, dtype=torch.float32)
    u, v = pixel_grid(h, w, torch.float32)
    x0, _ = backproject(cam, u, v, d0)
    flow = torch.as_tensor(np.nan_to_num(pair.flow) + rng.normal(0, 2.0, pair.flow.shape), dtype=torch.float32)
    flow[:20, :40] = 500.0  # targets far outside the image
    d1 = torch.as_tensor(pair.disparity1 + rng.normal(0, 0.5, pair.disparity1.shape), dtype=torch.float32)
    v1 = torch.as_tensor(rng.random((h, w)) > 0.1)
    d1[~v1] = float('nan')
    ego = se3_exp(torch.tensor([[0.02, -0.01, 1.1, 0.002, 0.01, -0.003]], dtype=torch.float64))[0].to(torch.float32)
    ego = from_rotation_translation(ego[:3, :3], ego[:3, 3])
    fast = MotionProposals._ego_residuals(cam, ego, x0, u, v, flow, d1, v1, kernel='fused')
    slow = MotionProposals._ego_residuals(cam, ego, x0, u, v, flow, d1, v1, kernel='eager')
    for a, b in zip(fast, slow):
        assert (b > 0).float().mean() > 0.5  # a real test: most pixels have residuals
        close = torch.isclose(a, b, rtol=1e-4, atol=1e-3)
        assert close.float().mean() > 0.9999, (~close).sum()  # rounding at a pixel boundary aside
    wanted = torch.as_tensor(rng.random((h, w)) > 0.5)
    for kernel, full in (('fused', fast), ('eager', slow)):
        masked = MotionProposals._ego_residuals(cam, ego, x0, u, v, flow, d1, v1, wanted=wanted, kernel=kernel)
        for a, b in zip(masked, full):
            assert torch.equal(a[wanted], b[wanted]) and not bool(a[~wanted].any())
    monkeypatch.delenv('DRISF_KERNEL', raising=False)
    compiled = MotionProposals().instances(context_from_pair(pair)).ids
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    eager = MotionProposals().instances(context_from_pair(pair)).ids
    np.testing.assert_array_equal(compiled, eager)


def _hostile_residual_inputs(pair):
    """Noisy flow and t1 disparity, targets far outside the image, NaN and infinite flows, targets
    in the image's last pixels (the vector code leaves those to the scalar one)."""
    import torch

    from drisf_ros.core.geometry import backproject, from_rotation_translation, pixel_grid, se3_exp

    rng = np.random.default_rng(4)
    h, w = pair.instances.shape
    d0 = torch.as_tensor(pair.disparity0, dtype=torch.float32)
    u, v = pixel_grid(h, w, torch.float32)
    x0, _ = backproject(pair.camera, u, v, d0)
    flow = torch.as_tensor(np.nan_to_num(pair.flow) + rng.normal(0, 2.0, pair.flow.shape), dtype=torch.float32)
    flow[:20, :40] = 500.0
    flow[30:40, ::7, 0] = float('nan')
    flow[45, ::3, 1] = float('inf')
    flow[46, ::5, 0] = -float('inf')
    flow[50, ::4, 0], flow[50, ::4, 1] = float('inf'), float('nan')  # hypotf(inf, NaN) is inf
    flow[-1, -20:] = torch.tensor([0.4, 0.2])
    d1 = torch.as_tensor(pair.disparity1 + rng.normal(0, 0.5, pair.disparity1.shape), dtype=torch.float32)
    v1 = torch.as_tensor(rng.random((h, w)) > 0.1)
    d1[~v1] = float('nan')
    ego = se3_exp(torch.tensor([[0.02, -0.01, 1.1, 0.002, 0.01, -0.003]], dtype=torch.float64))[0].to(torch.float32)
    return x0, flow, d1, v1, from_rotation_translation(ego[:3, :3], ego[:3, 3])


def test_the_avx2_build_of_the_ego_residuals_gives_the_same_bits(pair, tmp_path):
    """core/fused_residuals.c's sixteen-lane code (AVX-512) against its scalar code, compiled here
    without AVX-512 (what an AVX2-only CPU runs): the same residuals to the bit, everywhere and
    where a mask wants them (blocks of sixteen unwanted pixels skipped, partly wanted ones)."""
    import ctypes
    import os
    import shutil
    import subprocess

    import torch

    from drisf_ros.core import fused

    if not fused.available('auto', torch.float32, torch.device('cpu')):
        pytest.skip('no compiled kernel here')
    if 'avx512f' not in open('/proc/cpuinfo').read():
        pytest.skip('this CPU has no AVX-512: the library is the scalar build already')
    compiler = os.environ.get('CC', 'cc')
    if shutil.which(compiler) is None:
        pytest.skip(f'no C compiler {compiler!r}')
    target = tmp_path / 'residuals_scalar.so'
    source = fused.SOURCES[0].with_name('fused_residuals.c')
    flags = [f for f in fused.flags_for(source) if f != '-shared'] + ['-shared', '-mno-avx512f']
    subprocess.run([compiler, *flags, '-o', str(target), str(source), '-lm'], check=True, capture_output=True, timeout=300)
    scalar = ctypes.CDLL(str(target)).drisf_ego_residuals
    scalar.argtypes = fused.library(False).drisf_ego_residuals.argtypes
    x0, flow, d1, v1, ego = _hostile_residual_inputs(pair)
    cam = pair.camera
    h, w = d1.shape
    v1_bytes = v1.to(torch.uint8).contiguous()
    ego_rows = ego[:3, :4].contiguous()
    wanted = torch.rand(h, w, generator=torch.Generator().manual_seed(5)) > 0.3
    wanted[:, 32:64] = False  # two whole blocks of every row
    wanted[10:20] = False
    for mask in (None, wanted):
        vector = fused.ego_residuals(cam, ego, x0, flow, d1, v1, 2.0, mask)
        out = [torch.empty(h, w), torch.empty(h, w)]
        mask_bytes = mask.to(torch.uint8).contiguous() if mask is not None else None
        scalar(h, w, x0.contiguous().data_ptr(), flow.contiguous().data_ptr(), d1.contiguous().data_ptr(),
               v1_bytes.data_ptr(), mask_bytes.data_ptr() if mask is not None else None, ego_rows.data_ptr(), cam.fx,
               cam.fy, cam.cx, cam.cy, cam.fxb, 2.0, out[0].data_ptr(), out[1].data_ptr(), 1)
        assert bool((out[0] == torch.finfo(torch.float32).max).any())  # the infinite flows
        for a, b in zip(vector, out):
            assert (b > 0).float().mean() > 0.4
            assert torch.equal(a.view(torch.int32), b.view(torch.int32))
            if mask is not None:
                assert not bool(a[~mask].any())
    everywhere = fused.ego_residuals(cam, ego, x0, flow, d1, v1, 2.0)
    for a, b in zip(vector, everywhere):
        assert torch.equal(a[wanted].view(torch.int32), b[wanted].view(torch.int32))


def _eager_disagreement(cam, points, motion_a, motion_b):
    """_same_as_ego_eager's per-point values, written out here."""
    import torch

    def image(t):
        xp = points @ t[:3, :3].T + t[:3, 3]
        z = xp[:, 2].clamp_min(0.1)
        return torch.stack([cam.fx * xp[:, 0] / z, cam.fy * xp[:, 1] / z, cam.fxb / z], dim=-1)

    return (image(motion_a) - image(motion_b)).norm(dim=-1)


def test_the_compiled_motion_disagreement_gives_the_eager_values_and_decisions():
    """core/fused_layout.c's disagreement of a candidate's motion with the ego motion, to the bit:
    point counts that fill no vector and several, points the motions move behind the camera (the
    0.1 m depth floor), invalid slots skipped in order; and _same_as_ego's decision by it equals
    the eager one, NaN motions included (torch's median is NaN: not the same as the ego)."""
    import torch

    from drisf_ros.core import fused
    from drisf_ros.core.geometry import StereoCamera, from_rotation_translation, se3_exp
    from drisf_ros.cues.proposals import ProposalConfig

    cam = StereoCamera(fx=721.5, fy=721.5, cx=609.6, cy=172.9, baseline=0.54, width=1242, height=375)
    gen = torch.Generator().manual_seed(3)
    ego = se3_exp(torch.tensor([[0.02, -0.01, 1.1, 0.002, 0.01, -0.003]], dtype=torch.float64))[0].to(torch.float32)
    car = se3_exp(torch.tensor([[0.3, 0.0, 0.4, 0.0, 0.05, 0.0]], dtype=torch.float64))[0].to(torch.float32)
    ego, car = (from_rotation_translation(m[:3, :3], m[:3, 3]) for m in (ego, car))
    cfg = ProposalConfig()
    for n in (*range(1, 40), 933, 4097):
        points = torch.randn(n, 3, generator=gen) * torch.tensor([8.0, 2.0, 1.0]) + torch.tensor([0.0, 1.0, 12.0])
        points[::7, 2] = -1.5 - torch.rand(points[::7].shape[0], generator=gen)  # moved behind the camera
        valid = torch.rand(n, generator=gen) > 0.2
        points[~valid] = float('nan')  # padding slots hold anything
        got = fused.motion_disagreement(cam, points, valid, car, ego)
        want = _eager_disagreement(cam, points[valid], car, ego)
        assert torch.equal(got.view(torch.int32), want.view(torch.int32)), n
        for motion in (car, ego, ego + 1e-4):
            assert (MotionProposals._same_as_ego(cam, motion, ego, points, valid, cfg, kernel='fused')
                    == MotionProposals._same_as_ego_eager(cam, motion, ego, points[valid], cfg))
    assert MotionProposals._same_as_ego(cam, car, ego, points, valid, cfg, kernel='fused') is False
    assert MotionProposals._same_as_ego(cam, ego, ego, points, valid, cfg, kernel='fused') is True
    for row in (0, 2):  # a NaN depth stays NaN through the floor
        broken = car.clone()
        broken[row, 3] = float('nan')
        got = fused.motion_disagreement(cam, points, valid, broken, ego)
        assert bool(torch.isnan(got).all()) and bool(torch.isnan(_eager_disagreement(cam, points[valid], broken, ego)).all())
        assert MotionProposals._same_as_ego(cam, broken, ego, points, valid, cfg, kernel='fused') is False
        assert MotionProposals._same_as_ego_eager(cam, broken, ego, points[valid], cfg) is False
    none = torch.zeros(5, dtype=torch.bool)
    assert MotionProposals._same_as_ego(cam, car, ego, points[:5], none, cfg, kernel='fused') is True


def test_a_measured_static_motion_replaces_the_proposals_own_ego_ransac(pair, monkeypatch):
    """A pair that skipped sets brings its sparse ego motion: the proposals take the static world's
    motion from it (one RANSAC fewer, the candidates' own) and find the same moving cars; a
    wrong one (the camera 1 m further) makes the whole static world move."""
    import drisf_ros.cues.proposals as proposals

    calls: list[int] = []
    real = proposals.ransac
    monkeypatch.setattr(proposals, 'ransac', lambda problem, *a, **k: calls.append(problem.n_instances) or real(problem, *a, **k))
    static = np.asarray(pair.instance_motions[0])
    context = context_from_pair(pair)
    context.static_motion = static
    result = MotionProposals().instances(context)
    measured_calls, calls[:] = list(calls), []
    own = MotionProposals().instances(context_from_pair(pair))
    # Without it: the ego RANSAC (one instance), then the candidates'; with it: the candidates' only.
    assert len(calls) == 2 and calls[0] == 1, calls
    assert measured_calls == calls[1:], (measured_calls, calls)
    for car in moving_cars(pair):
        iou, _ = best_iou(result.ids, pair.instances == car)
        assert iou > 0.5, (car, iou)
    np.testing.assert_array_equal(result.ids > 0, own.ids > 0)

    wrong = static.copy()
    wrong[2, 3] -= 1.0
    context.static_motion = wrong
    moved = MotionProposals().instances(context)
    assert (moved.ids > 0).mean() > 3 * (own.ids > 0).mean()


def test_median_above_gives_numpys_median_test_on_every_input():
    # The segment test decides by counts; it must answer as np.median(values[mask]) > t does:
    # odd and even counts, ties at the threshold, a straddling pair whose mean decides, infinities,
    # NaN (np.median is NaN: never above), an empty mask, float32 thresholds that round.
    import warnings

    from drisf_ros.cues.proposals import median_above

    rng = np.random.default_rng(0)
    pools = [np.array([0.3, 1.5, 2.0, np.inf, -np.inf, 3e38], np.float32), np.array([0.1, 0.2, 0.3], np.float64),
             np.array([1.0, 1.5, 2.0, np.nan], np.float32), np.array([0.0, 1.5, 3.0], np.float32)]
    straddled = 0
    for trial in range(4000):
        n = int(rng.integers(1, 30))
        pool = pools[trial % len(pools)]
        values = rng.choice(pool, n) if trial % 5 else rng.normal(size=n).astype(pool.dtype)
        mask = rng.random(n) < 0.7
        t = float(rng.choice([0.3, 1.5, 0.75, 0.15, 1e38, -1.0, float(values[0])]))
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            expected = bool(np.median(values[mask]) > t) if mask.any() else False
        assert median_above(values, mask, t) == expected, (values[mask], t)
        kept = values[mask]
        straddled += kept.size % 2 == 0 and kept.size > 0 and int((kept > t).sum()) == kept.size // 2
    assert straddled > 100  # the mean of the two middle values decided often enough
    # (1.5 + 2) / 2 = 1.75: above 1.7, not above 1.75 or 1.8.
    values, mask = np.array([1.5, 2.0, 9.0, 0.0], np.float32), np.array([True, True, False, False])
    assert median_above(values, mask, 1.7) and not median_above(values, mask, 1.75)


def test_components_give_opencvs_labels_and_statistics(monkeypatch):
    # core/fused_residuals.c's statistics against cv2.connectedComponentsWithStats, on masks with
    # many small labels, one label everywhere, none, one row and one column, and labels whose
    # rows are broken into several runs (a U shape: its box spans both arms).
    import cv2
    import torch

    from drisf_ros.core import fused
    from drisf_ros.cues.proposals import components

    assert fused.available('auto', torch.float32, torch.device('cpu')), 'the compiled kernel must serve here'
    rng = np.random.default_rng(3)
    u_shape = np.zeros((9, 12), np.uint8)
    u_shape[1:8, 2] = u_shape[1:8, 9] = u_shape[7, 2:10] = 1
    masks = [(rng.random((41, 67)) < p).astype(np.uint8) for p in (0.2, 0.45, 0.6, 0.9)]
    masks += [np.ones((5, 7), np.uint8), np.zeros((5, 7), np.uint8), (rng.random((1, 50)) < 0.5).astype(np.uint8),
              (rng.random((50, 1)) < 0.5).astype(np.uint8), u_shape]

    def compare(mask):
        n, labels, stats = components(mask)
        ref_n, ref_labels, ref_stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=4)
        assert n == ref_n and np.array_equal(labels, ref_labels)
        assert stats.shape == ref_stats.shape and np.array_equal(stats[1:], ref_stats[1:])
        return n, stats

    counts = [compare(m)[0] for m in masks]
    assert max(counts) > 100  # many labels
    _, stats = compare(u_shape)
    assert stats[1].tolist() == [2, 1, 8, 7, 20]  # left, top, width, height, area
    # Without the kernel, OpenCV's own statistics serve.
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    assert fused.component_stats(np.zeros((2, 2), np.int32), 1) is None
    for m in masks:
        compare(m)


def test_the_proposals_ransac_restarts_reach_both_ransacs(pair, monkeypatch):
    # The fast profile gives the proposals two restarts (options.PROFILES); both RANSACs (the ego
    # motion's and the candidates') run with what the provider was given.
    import drisf_ros.cues.proposals as proposals

    seen = []
    real = proposals.ransac
    monkeypatch.setattr(proposals, 'ransac', lambda problem, usable, config: seen.append(config.restarts) or real(problem, usable, config))
    found = MotionProposals(ransac_restarts=2).instances(context_from_pair(pair))
    assert seen == [2, 2]
    for car in moving_cars(pair):  # and the moving cars are still found
        assert best_iou(found.ids, pair.instances == car)[0] > 0.5, car
