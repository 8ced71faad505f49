"""The compiled per-point layouts (core/fused_layout.c) against the eager torch code they replace:
build_problem's gather of dense pixels, RANSAC's centred point matrix and backproject."""

import numpy as np
import pytest
import torch

from drisf_ros.core import fused
from drisf_ros.core.geometry import MAX_DEPTH, StereoCamera, backproject, pixel_grid
from drisf_ros.core.problem import POINT_FIELDS, build_problem
from drisf_ros.core.ransac import RansacConfig, layout_points, ransac

CAM = StereoCamera(fx=400.0, fy=410.0, cx=159.3, cy=47.8, baseline=0.54, width=320, height=96)
# torch's vectorised grid_sample sums its bilinear products with fused multiply-adds, as the
# kernel does; its scalar fallback (CPUs without AVX2) rounds each product, a last bit apart.
VECTORISED = torch.backends.cpu.get_cpu_capability() in ('AVX2', 'AVX512')


def dense_cues(seed: int, dtype=torch.float32) -> dict:
    """A pair's dense cues with every case the gather tells apart: invalid and non-finite D0, D1
    holes, NaN and infinite D1, depth edges, flows off the image, invalid and non-finite flows."""
    gen = torch.Generator().manual_seed(seed)
    h, w = CAM.height, CAM.width
    u, v = pixel_grid(h, w, dtype)
    smooth = 5 + 50 * v / h + 3 * torch.sin(u / 20)
    d0 = smooth + 0.3 * torch.randn(h, w, generator=gen, dtype=dtype)
    d0[torch.rand(h, w, generator=gen) < 0.05] = float('nan')
    d0[torch.rand(h, w, generator=gen) < 0.02] = 0.0
    d1 = smooth + 0.3 * torch.randn(h, w, generator=gen, dtype=dtype)
    d1[:, 100:104] += 9.0  # a depth edge: blocks spread more than 2 px
    d1[torch.rand(h, w, generator=gen) < 0.03] = float('nan')
    d1[torch.rand(h, w, generator=gen) < 0.01] = float('inf')
    flow = 3 * torch.randn(h, w, 2, generator=gen, dtype=dtype)
    far = torch.rand(h, w, generator=gen) < 0.1
    flow[far] *= 30  # these mostly land outside the image
    flow[torch.rand(h, w, generator=gen) < 0.02] = float('nan')
    ids = torch.zeros(h, w, dtype=torch.long)
    ids[::3] = 2
    ids[40:80, 50:200] = 5
    ids[0, 0] = 9  # an instance of one pixel: a chunk that is mostly padding
    return dict(camera=CAM, instance_map=ids, instance_ids=[0, 2, 5, 9, 11], disparity0=d0,
                valid0=torch.rand(h, w, generator=gen) > 0.1, disparity1=d1,
                valid1=torch.isfinite(d1) & (torch.rand(h, w, generator=gen) > 0.05),
                flow=flow, flow_valid=torch.rand(h, w, generator=gen) > 0.1,
                grey0=torch.rand(h, w, generator=gen, dtype=dtype), grey1=torch.rand(h, w, generator=gen, dtype=dtype))


def assert_same(eager, got, name):
    if VECTORISED or not got.is_floating_point():
        assert torch.equal(eager, got), (name, int((eager != got).sum()))
    else:
        assert torch.allclose(eager, got, rtol=1e-6, atol=1e-6), name


@pytest.mark.parametrize('seed, case', [(0, 'plain'), (1, 'plain'), (2, 'keep'), (3, 'wide ids'), (4, 'negative ids')])
def test_gather_kernel_gives_the_eager_problem(seed, case):
    cues = dense_cues(seed)
    if case == 'keep':  # e.g. the occlusion test's pixels removed
        cues['keep'] = torch.rand(CAM.height, CAM.width, generator=torch.Generator().manual_seed(9)) > 0.3
    elif case == 'wide ids':  # spread too widely for the kernel's id table: the eager selection
        cues['instance_map'] = torch.where(cues['instance_map'] == 5, 100_000, cues['instance_map'])
        cues['instance_ids'] = [0, 2, 100_000, 9, 11]
    elif case == 'negative ids':  # the proposals exclude pixels with -1
        cues['instance_map'] = torch.where(cues['instance_map'] == 2, -1, cues['instance_map'])
    eager = build_problem(kernel='eager', chunk=256, **cues)
    got = build_problem(kernel='fused', chunk=256, **cues)
    assert torch.equal(eager.chunk_instance, got.chunk_instance)
    for name in POINT_FIELDS:
        assert_same(getattr(eager, name), getattr(got, name), name)
    # The cases exist: points without D1 at q, and ones without a usable flow.
    assert 0 < int(got.rigid_valid.sum()) < int(got.flow_valid.sum()) < int(got.valid.sum())
    assert int(got.valid[got.chunk_instance == 3].sum()) <= 1 and int(got.valid[got.chunk_instance == 4].sum()) == 0


def test_the_gather_gives_the_same_bits_in_calls_of_any_size():
    """fused_layout.c's gather over every pixel in one call and in calls of a few slots (the
    vector loop's remainders): the same bits, padding slots and every hostile pixel of
    dense_cues included, and no read outside the image."""
    cues = dense_cues(7)
    h, w = CAM.height, CAM.width
    gen = torch.Generator().manual_seed(7)
    index = torch.cat([torch.randperm(h * w, generator=gen), torch.zeros(300, dtype=torch.int64)])
    real = torch.rand(index.shape, generator=gen) > 0.05
    real[-300:] = False  # padding
    args = (cues['disparity0'], cues['grey0'], cues['flow'], cues['flow_valid'], cues['disparity1'], cues['valid1'],
            CAM.fxb / MAX_DEPTH, 2.0)
    whole = fused.gather_pixels(CAM, index, real, *args)
    # Calls of 1, 3, 17 and 101 slots run the loops' short and remainder paths, where a NaN flow
    # once passed as finite (a build with -ffast-math) and sent a read outside the image.
    for piece in (1, 3, 17, 101, 4097):
        m = min(index.numel(), 300 * piece)
        parts = [fused.gather_pixels(CAM, index[k:k + piece], real[k:k + piece], *args) for k in range(0, m, piece)]
        for field, got in zip(whole, zip(*parts)):
            assert torch.equal(field[:m].reshape(-1).view(torch.uint8), torch.cat(got)[:m].reshape(-1).view(torch.uint8)), piece
    assert 0 < int(whole[-1].sum()) < int(whole[-2].sum()) < int(whole[-3].sum())  # rigid < flow < valid


def test_gather_kernel_serves_only_what_it_computes():
    cues = dense_cues(2)
    # A recorded gradient, float64 and sparse matches stay eager (the kernel would cut the graph).
    d0 = cues['disparity0'].nan_to_num(10.0).requires_grad_()
    with_grad = build_problem(kernel='auto', chunk=256, **{**cues, 'disparity0': d0})
    assert with_grad.points0.grad_fn is not None
    as64 = build_problem(kernel='auto', chunk=256, **{**cues, **{k: cues[k].double() for k in
                                                               ('disparity0', 'disparity1', 'flow', 'grey0', 'grey1')}})
    assert as64.points0.dtype == torch.float64
    matches = torch.tensor([[10.0, 10.0, 12.5, 11.0], [200.0, 60.0, 190.0, 61.0]])
    with_matches = build_problem(kernel='auto', chunk=256, matches=matches, **cues)
    eager = build_problem(kernel='eager', chunk=256, matches=matches, **cues)
    for name in POINT_FIELDS:
        assert torch.equal(getattr(eager, name), getattr(with_matches, name)), name


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
def test_ransac_layout_kernel_gives_the_eager_layout(dtype):
    problem = build_problem(kernel='eager', chunk=256, **dense_cues(3, dtype))
    usable = problem.rigid_valid
    ci = problem.chunk_instance
    src, dst = problem.points0.to(torch.float64), problem.points1.to(torch.float64)
    counts = problem.counts(usable).clamp_min(1)[:, None]
    ref0 = torch.zeros(problem.n_instances, 3, dtype=torch.float64).index_add(0, ci, (usable[..., None] * src).sum(1)) / counts
    ref1 = torch.zeros(problem.n_instances, 3, dtype=torch.float64).index_add(0, ci, (usable[..., None] * dst).sum(1)) / counts
    cfg = RansacConfig()
    args = (src, dst, ci, ref0, ref1, CAM, cfg)
    names = ('points', 'flat', 'ray_t', 'ray', 'a', 'b', 'precision')
    # The kernel reads the problem's own points (float32 ones without a float64 copy).
    as_they_are = (problem.points0, problem.points1, ci, ref0, ref1, CAM, cfg)
    for name, want, got in zip(names, layout_points(*args), fused.ransac_layout(*as_they_are)):
        assert want.shape == got.shape and got.dtype == torch.float32, name
        assert torch.equal(want, got), (name, int((want != got).sum()))


def _eager_centres(points0, points1, usable, chunk_instance, n_instances):
    """ransac's centre sums as the eager code forms them."""
    mask = usable.to(torch.float64)
    return tuple(torch.zeros(n_instances, 3, dtype=torch.float64).index_add(
        0, chunk_instance, (mask[..., None] * p.to(torch.float64)).sum(1)) for p in (points0, points1))


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
def test_ransac_centre_kernel_gives_the_eager_sums(dtype):
    """Per-instance sums over chunks of 256, to the bit, and a NaN point outside the usable mask
    makes its instance's sum NaN in both (0 * NaN)."""
    problem = build_problem(kernel='eager', chunk=256, **dense_cues(3, dtype))
    usable = problem.rigid_valid
    assert problem.n_instances > 1 and int(usable.sum()) > 1000
    args = (problem.points0, problem.points1, usable, problem.chunk_instance, problem.n_instances)
    for want, got in zip(_eager_centres(*args), fused.ransac_centres(*args)):
        assert got.dtype == torch.float64 and torch.equal(want, got)
    points0 = problem.points0.clone()
    k, j = map(int, torch.nonzero(~usable)[0])
    points0[k, j, 1] = float('nan')
    args = (points0, problem.points1, usable, problem.chunk_instance, problem.n_instances)
    want, got = _eager_centres(*args)[0], fused.ransac_centres(*args)[0]
    assert bool(torch.isnan(want[problem.chunk_instance[k], 1])) and torch.equal(want.isnan(), got.isnan())
    assert torch.equal(want.nan_to_num(), got.nan_to_num())


def test_ransac_finds_the_same_motion_with_either_layout(monkeypatch):
    """A whole RANSAC run: the compiled centres and layout change nothing (the scoring kernels stay on)."""
    problem = build_problem(kernel='eager', chunk=256, **dense_cues(4))
    cfg = RansacConfig(seed=2)
    compiled = ransac(problem, problem.rigid_valid, cfg)
    monkeypatch.setattr(fused, 'ransac_layout', layout_points)
    monkeypatch.setattr(fused, 'ransac_centres', _eager_centres)
    eager = ransac(problem, problem.rigid_valid, cfg)
    for name in ('rotation', 'translation', 'inliers', 'inlier_count', 'cost', 'ok'):
        assert torch.equal(getattr(compiled, name), getattr(eager, name)), name


def test_backproject_kernel_gives_the_eager_points(monkeypatch):
    u, v = pixel_grid(CAM.height, CAM.width)
    d = dense_cues(5)['disparity0']
    d[0, :5] = torch.tensor([float('inf'), -1.0, CAM.fxb / MAX_DEPTH, np.nextafter(np.float32(CAM.fxb / MAX_DEPTH), 1e9), 1e-30])
    calls = []
    compiled = fused.backproject
    monkeypatch.setattr(fused, 'backproject', lambda *a: calls.append(1) or compiled(*a))
    got_points, got_ok = backproject(CAM, u, v, d)
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    want_points, want_ok = backproject(CAM, u, v, d)
    assert len(calls) == 1  # the first call only
    assert torch.equal(want_ok, got_ok) and torch.equal(want_points, got_points)
    # A few points, or a recorded gradient, stay eager.
    monkeypatch.delenv('DRISF_KERNEL')
    backproject(CAM, u[:2], v[:2], d[:2])
    backproject(CAM, u, v, d.nan_to_num(1.0).requires_grad_())
    assert len(calls) == 1
    assert got_ok[0, :5].tolist() == [False, False, False, True, False]


def test_interleaved_image_kernel_gives_the_eager_rows(monkeypatch):
    from drisf_ros.core import energy_rows
    from drisf_ros.core.problem import photometric_image

    image1 = photometric_image(dense_cues(6)['grey1'])
    got = energy_rows.scaled_image(image1, CAM.fx, CAM.fy, interleaved=True)
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    energy_rows._image_cache.clear()
    want = energy_rows.scaled_image(image1, CAM.fx, CAM.fy, interleaved=True)
    assert got.shape == (CAM.height, CAM.width, 4) and got is not want
    assert torch.equal(got, want) and float(got[..., 1].abs().max()) > 0


def test_occlusion_mask_kernel_gives_the_eager_mask(monkeypatch):
    from drisf_ros.core.ransac import occlusion_mask

    cues = dense_cues(7)
    flow = cues['flow'].clone()
    flow[0, :3] = torch.tensor([[float('inf'), 0.0], [0.5, 2.5], [-float('inf'), float('nan')]])  # and rounding halves
    d0, d1 = cues['disparity0'], cues['disparity1']
    got = occlusion_mask(d0, d1, flow, 2.0)
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    want = occlusion_mask(d0, d1, flow, 2.0)
    assert torch.equal(got, want) and 0 < int(want.sum()) < want.numel()


def test_sample_disparity_kernel_gives_the_eager_values(monkeypatch):
    """compose.sample_disparity compiled (core/fused_layout.c) against its eager code: points
    inside, on the last row and column exactly, outside on every side, NaN and infinite, and
    neighbours that are invalid, NaN or infinite."""
    from drisf_ros.core import compose

    cues = dense_cues(6)
    d1, v1 = cues['disparity1'], cues['valid1']
    h, w = d1.shape
    gen = torch.Generator().manual_seed(6)
    x = torch.rand(5000, generator=gen) * (w + 20) - 10
    y = torch.rand(5000, generator=gen) * (h + 20) - 10
    x[:50], y[:50] = float(w - 1), torch.rand(50, generator=gen) * (h - 1)
    x[50:100], y[50:100] = torch.rand(50, generator=gen) * (w - 1), float(h - 1)
    x[100:120] = float('nan')
    y[120:140] = float('inf')
    x[140:160] = -float('inf')
    calls = []
    compiled = fused.sample_disparity
    monkeypatch.setattr(fused, 'sample_disparity', lambda *a: calls.append(1) or compiled(*a))
    got = compose.sample_disparity(d1, v1, x, y)
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    want = compose.sample_disparity(d1, v1, x, y)
    assert calls == [1]
    assert 0.2 < float(torch.isnan(want).float().mean()) < 0.9
    assert torch.equal(torch.isnan(want), torch.isnan(got))
    assert torch.equal(want.nan_to_num(), got.nan_to_num())


def test_the_ground_plane_kernels_count_and_mark_the_eager_points(monkeypatch):
    """geometry's ground-plane support counts and band (core/fused_layout.c) against the eager
    code: tolerances taken from the eager distances themselves, so that a point sits exactly on
    the bound (strictly inside is counted), where a product summed in another order would land
    a last bit across; and the same plane and ground pixels from the whole fit."""
    from drisf_ros.core import geometry

    gen = torch.Generator().manual_seed(9)
    points = torch.randn(4000, 3, generator=gen) * torch.tensor([10.0, 1.0, 20.0]) + torch.tensor([0.0, 1.6, 25.0])
    normals = torch.nn.functional.normalize(torch.randn(200, 3, generator=gen) + torch.tensor([0.0, 3.0, 0.0]), dim=1)
    offsets = (normals * points[:200]).sum(-1)
    distance = (points @ normals.T - offsets).abs()  # what the eager count compares
    picks = torch.randint(0, 4000 * 200, (40,), generator=gen)
    for tol in [float(distance.reshape(-1)[i]) for i in picks] + [0.05, 0.15]:
        want = (distance < tol).sum(0)
        assert torch.equal(fused.plane_counts(points, normals, offsets, tol), want), tol
    assert 0 < int(want.min()) and int(want.max()) < 4000
    band = points.reshape(40, 100, 3)
    ok = torch.rand(40, 100, generator=gen) > 0.1
    band_distance = (band @ normals[0] - offsets[0]).abs()
    for tol in [float(band_distance.reshape(-1)[i]) for i in torch.randint(0, 4000, (40,), generator=gen)] + [0.15]:
        eager = ok & (band_distance < tol)
        assert torch.equal(fused.plane_band(band, ok, normals[0], float(offsets[0]), tol), eager), tol

    h, w = 96, 320
    u, v = pixel_grid(h, w, torch.float32)
    road = CAM.fxb * (v - CAM.cy) / (CAM.fy * 1.6)  # the road 1.6 m below the camera, a wall above it
    d = torch.where(v > CAM.cy + 3, road, torch.full_like(road, 8.0)) + 0.05 * torch.randn(h, w, generator=gen)
    x, valid = backproject(CAM, u, v, d)
    got = geometry.ground_pixels(x, valid, 0.15, 0)
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    want = geometry.ground_pixels(x, valid, 0.15, 0)
    assert torch.equal(got, want) and 0.2 < float(want.float().mean()) < 0.8


def test_the_raw_flow_without_depth_kernel_marks_the_eager_pixels():
    """scene.solve_scene's pixels that keep their measured flow for want of depth, compiled
    (core/fused_layout.c) against the eager expression: rigid and measured flows with NaN and
    infinite components, pixels without a motion, pixels already raw."""
    from drisf_ros.core.geometry import finite_vectors

    gen = torch.Generator().manual_seed(13)
    h, w = 37, 53
    source = torch.randint(-1, 3, (h, w), generator=gen)
    flow_rigid, flow = torch.randn(h, w, 2, generator=gen), torch.randn(h, w, 2, generator=gen)
    for f in (flow_rigid, flow):
        f[torch.rand(h, w, generator=gen) < 0.3, 0] = float('nan')
        f[torch.rand(h, w, generator=gen) < 0.1, 1] = float('inf')
    flow_valid = torch.rand(h, w, generator=gen) > 0.2
    raw = torch.rand(h, w, generator=gen) > 0.9
    want = raw | ((source >= 0) & ~finite_vectors(flow_rigid) & flow_valid & finite_vectors(flow))
    got = raw.clone()
    fused.raw_without_depth(got, source, flow_rigid, flow_valid, flow)
    assert torch.equal(got, want) and int(want.sum()) > int(raw.sum()) + 50


def test_the_static_test_kernel_gives_the_eager_disagreement():
    # scene._merge_static's per-pixel disagreement of an object's motion with the background's,
    # to the bit: disparities with NaN, zeros and ones below the depth limit, calls under and over
    # backproject's kernel size, an object motion that puts points behind the camera.
    from drisf_ros.core import scene
    from drisf_ros.core.assign import rigid_flow
    from drisf_ros.core.geometry import MIN_DEPTH, se3_exp

    cam = StereoCamera(721.5377, 721.5377, 609.5593, 172.854, 0.5327, 1242, 375)
    gen = torch.Generator().manual_seed(11)
    f64 = torch.float64
    for trial, n in enumerate((1, 7, 500, 16383, 16384, 30000)):
        u = torch.randint(0, 1242, (n,), generator=gen).float()
        v = torch.randint(0, 375, (n,), generator=gen).float()
        d = torch.rand(n, generator=gen) * 120
        d[torch.rand(n, generator=gen) < 0.05] = float('nan')
        d[torch.rand(n, generator=gen) < 0.02] = 0.0
        d[torch.rand(n, generator=gen) < 0.01] = 1e-4
        car = se3_exp(torch.randn(6, generator=gen, dtype=f64) * torch.tensor([0.5, 0.1, 1.5, 0.01, 0.05, 0.01], dtype=f64))
        ego = se3_exp(torch.randn(6, generator=gen, dtype=f64) * torch.tensor([0.05, 0.01, 1.0, 0.002, 0.01, 0.002], dtype=f64))
        car, ego = car.float(), ego.float()
        if trial % 2:
            car[2, 3] = -30.0  # behind the camera: project() takes such depths as 1
        points, ok = backproject(cam, u, v, d)
        if trial == 2:
            # A car motion that puts the first point exactly at the depth limit (z + t = 0.1 in
            # float32: the subtraction is exact, as z is within a factor 2 of it).
            d[0] = 2500.0
            points, ok = backproject(cam, u, v, d)
            car = torch.eye(4)
            car[2, 3] = torch.tensor(MIN_DEPTH, dtype=torch.float32) - points[0, 2]
            assert float(points[0, 2] + car[2, 3]) == float(torch.tensor(MIN_DEPTH, dtype=torch.float32))
        p, pu, pv = points[ok], u[ok], v[ok]
        f_car, d_car, _ = rigid_flow(cam, car, p, pu, pv)
        f_ego, d_ego, _ = rigid_flow(cam, ego, p, pu, pv)
        eager = torch.maximum((f_car - f_ego).norm(dim=-1), (d_car - d_ego).abs())
        got = fused.static_apart(cam, u, v, d, car, ego, cam.fxb / MAX_DEPTH, MIN_DEPTH)
        assert got.shape == eager.shape and torch.equal(got.view(torch.int32), eager.view(torch.int32))
        # The median the test decides by, either way (torch's lower median).
        compiled = scene._apart(cam, u, v, d, car, ego)
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv('DRISF_KERNEL', 'eager')
            assert scene._apart(cam, u, v, d, car, ego) == compiled == float(eager.median())
    nothing = torch.full((5,), float('nan'))
    assert scene._apart(cam, u[:5], v[:5], nothing, car, ego) is None
    with pytest.raises(ValueError, match='do not match'):
        fused.static_apart(cam, u, v[:3], d, car, ego, 0.05, MIN_DEPTH)
