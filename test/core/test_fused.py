"""The compiled energy kernel (core/fused.py) against the eager torch evaluator it replaces."""

import os
import time
import warnings
from dataclasses import replace

import pytest
import torch

from drisf_ros.bench.solver import random_problem
from drisf_ros.core import fused
from drisf_ros.core.energies import EnergyEvaluator, InstanceSums
from drisf_ros.core.gauss_newton import GaussNewtonConfig, solve
from drisf_ros.core.geometry import se3_exp
from drisf_ros.core.problem import build_problem
from drisf_ros.core.robust import Charbonnier
from drisf_ros.core.solver import SolverConfig
from drisf_ros.synthetic import make_pair

from solver_scenes import cues_from_pair

DT = torch.float64
FIELDS = tuple(InstanceSums.__dataclass_fields__)


def scene_problem(dtype=DT):
    """A rendered scene (background + cars) as a solver problem, with 20 % of the points pruned."""
    pair = make_pair(width=320, height=96, seed=4, n_cars=3, car_distance=(8.0, 20.0))
    cues = cues_from_pair(pair, dtype=dtype, seed=1, flow_sigma=0.5, disparity_sigma=0.3, outlier_fraction=0.1)
    ids = sorted(int(i) for i in torch.unique(cues['instance_map']))
    prob = build_problem(instance_ids=ids, chunk=512, **cues)
    gen = torch.Generator().manual_seed(0)
    alpha = (torch.rand(prob.valid.shape, generator=gen, dtype=torch.float64) > 0.2).to(dtype)
    truth = torch.stack([torch.as_tensor(pair.instance_motions[i], dtype=dtype) for i in ids])
    return prob, alpha, truth


def both(prob, alpha, weights, motion, *, covariance, **kwargs):
    out = {}
    for kernel in ('eager', 'fused'):
        ev = EnergyEvaluator(prob, alpha, weights, Charbonnier(), kernel=kernel, **kwargs)
        out[kernel] = ev.evaluate(motion, covariance=covariance)
        assert (ev._fused is not None) == (kernel == 'fused')
    return out['eager'], out['fused']


def assert_sums_close(eager, got, rtol, fields=FIELDS):
    for name in fields:
        a, b = getattr(eager, name), getattr(got, name)
        if a is None:
            assert b is None, name
            continue
        scale = a.abs().reshape(a.shape[0], -1).amax(1).clamp_min(1e-30).view(-1, *([1] * (a.dim() - 1)))
        err = float(((a - b).abs() / scale).max())
        assert err < rtol, (name, err)


@pytest.mark.parametrize('covariance', [False, True])
@pytest.mark.parametrize('weights_kind', ['paper', 'photometric', 'rigid', 'flow', 'all'])
def test_kernel_matches_eager_in_float64(weights_kind, covariance):
    prob, alpha, truth = scene_problem()
    b = prob.n_instances
    rows = {'photometric': [1.0, 0.0, 0.0], 'rigid': [0.0, 1.0, 0.0], 'flow': [0.0, 0.0, 1.0], 'all': [0.7, 1.3, 0.4]}
    if weights_kind == 'paper':
        weights = torch.tensor([[1.0, 0.0, 0.0]] + [[1.0, 1.0, 1.0]] * (b - 1), dtype=DT)
    else:
        weights = torch.tensor(rows[weights_kind], dtype=DT).expand(b, 3)
    gen = torch.Generator().manual_seed(2)
    near = se3_exp(0.02 * torch.randn(b, 6, generator=gen, dtype=DT)) @ truth
    eager, got = both(prob, alpha, weights, near, covariance=covariance)
    assert_sums_close(eager, got, 1e-9)
    assert float(eager.energy.min()) > 0


def test_kernel_matches_eager_off_the_image_and_behind_the_camera():
    """Motions that push points past the image border (bilinear border padding, masked out of
    the photometric term) and behind the camera (masked out of both image-space terms)."""
    prob, alpha, truth = scene_problem()
    b = prob.n_instances
    weights = torch.tensor([0.5, 1.0, 2.0], dtype=DT).expand(b, 3)
    sideways = se3_exp(torch.tensor([3.0, 0.5, 0.0, 0.0, 0.2, 0.0], dtype=DT)).expand(b, 4, 4) @ truth
    backwards = se3_exp(torch.tensor([0.0, 0.0, -12.0, 0.0, 0.0, 0.0], dtype=DT)).expand(b, 4, 4) @ truth
    for motion in (sideways, backwards):
        for covariance in (False, True):
            eager, got = both(prob, alpha, weights, motion, covariance=covariance)
            assert_sums_close(eager, got, 1e-9)
    # Behind the camera: the photometric and flow terms lose points, the rigid term keeps all.
    counts = {}
    for name, lam in (('photo', [1.0, 0.0, 0.0]), ('rigid', [0.0, 1.0, 0.0])):
        w = torch.tensor(lam, dtype=DT).expand(b, 3)
        counts[name] = both(prob, alpha, w, backwards, covariance=True)[1].residual_count.sum()
    assert counts['photo'] < counts['rigid']


def test_kernel_matches_eager_with_flow_outliers_kept():
    prob, alpha, truth = scene_problem()
    b = prob.n_instances
    weights = torch.ones(b, 3, dtype=DT)
    eager, got = both(prob, alpha, weights, truth, covariance=True, alpha_on_flow=False)
    assert_sums_close(eager, got, 1e-9)


def relative_errors(ref, got) -> dict[str, float]:
    out = {}
    for name in FIELDS:
        a, b = getattr(ref, name), getattr(got, name)
        if a is not None:
            a, b = a.reshape(a.shape[0], -1), b.to(a.dtype).reshape(a.shape[0], -1)
            out[name] = float(((a - b).abs() / a.abs().amax(1, keepdim=True).clamp_min(1e-30)).max())
    return out


def test_kernel_is_as_accurate_as_eager_in_float32():
    """Against the float64 evaluation of the same points, the float32 kernel's sums are no less
    accurate than eager float32's. (Both lose ~1e-3 of H outside the covariance: float32 puts
    some residuals at exactly zero, where the IRLS weight peaks at eps^(2 (alpha - 1)).)"""
    prob, truth = random_problem(4, 3000, chunk=1024, dtype=torch.float32)
    b = prob.n_instances
    gen = torch.Generator().manual_seed(0)
    prob.points1 = prob.points1 + 0.05 * torch.randn(prob.points1.shape, generator=gen, dtype=torch.float32)
    prob.flow = prob.flow + torch.randn(prob.flow.shape, generator=gen, dtype=torch.float32)
    wide = replace(prob, **{f: getattr(prob, f).double() for f in ('pixels', 'points0', 'points1', 'flow', 'intensity0', 'image1')})
    motion = se3_exp(torch.full((b, 6), 0.01, dtype=torch.float32)) @ truth
    for covariance in (False, True):
        ref = EnergyEvaluator(wide, wide.valid.double(), torch.ones(b, 3, dtype=DT), Charbonnier(), kernel='eager')
        ref = ref.evaluate(motion.double(), covariance=covariance)
        eager, got = both(prob, prob.valid.float(), torch.ones(b, 3, dtype=torch.float32), motion, covariance=covariance)
        err_eager, err_fused = relative_errors(ref, eager), relative_errors(ref, got)
        for name, err in err_fused.items():
            # A pixel's own score is a handful of float32 products (no sum to average the
            # rounding out): its bound is the float32 rounding of one product chain.
            bound = 2e-4 if name == 'pixel_scores' else 1.5 * err_eager[name] + 1e-5
            assert err <= bound and err < 1e-2, (covariance, name, err, err_eager[name])


def test_solve_with_the_kernel_takes_the_same_steps_as_eager():
    """The first steps agree to rounding. (Later ones do not: IRLS with alpha < 1/2 amplifies
    rounding ~100x per step here, near-zero residuals carrying huge weights, and the background's
    photometric energy has many basins; test_solver.py checks both kernels' accuracy instead.)"""
    prob, alpha, truth = scene_problem()
    b = prob.n_instances
    gen = torch.Generator().manual_seed(5)
    init = se3_exp(0.03 * torch.randn(b, 6, generator=gen, dtype=DT)) @ truth
    weights = torch.tensor([[1.0, 0.0, 0.0]] + [[1.0, 1.0, 1.0]] * (b - 1), dtype=DT)
    active = torch.ones(b, dtype=torch.bool)

    def run(kernel, steps):
        return solve(prob, init, alpha, weights, active, GaussNewtonConfig(max_iterations=steps, kernel=kernel))

    eager, got = run('eager', 2), run('fused', 2)
    assert torch.allclose(eager.motion, got.motion, atol=1e-8)
    assert torch.allclose(eager.covariance, got.covariance, rtol=1e-5, atol=1e-14)


def test_recorded_gradients_use_eager_torch():
    """The kernel is not differentiable: with a gradient being recorded, evaluation is eager
    (the unrolled solve stays differentiable); without, the kernel serves the same evaluator."""
    prob, alpha, truth = scene_problem()
    b = prob.n_instances
    prob.flow = prob.flow.clone().requires_grad_(True)
    ev = EnergyEvaluator(prob, alpha, torch.ones(b, 3, dtype=DT), Charbonnier(), kernel='auto')
    sums = ev.evaluate(truth)
    assert sums.energy.requires_grad and ev._fused is None
    sums.energy.sum().backward()
    assert prob.flow.grad is not None and float(prob.flow.grad.abs().sum()) > 0
    with torch.no_grad():
        fast = ev.evaluate(truth)
    assert ev._fused is not None and not fast.energy.requires_grad
    assert torch.allclose(fast.energy, sums.energy.detach(), rtol=1e-10)


def test_kernel_serves_inference_mode_solves():
    """The pipeline solves under torch.inference_mode (tensors without version counters)."""
    with torch.inference_mode():
        prob, alpha, truth = scene_problem()
        b = prob.n_instances
        weights = torch.ones(b, 3, dtype=DT)
        eager, got = both(prob, alpha, weights, truth, covariance=True)
        assert_sums_close(eager, got, 1e-9)
        out = solve(prob, truth, alpha, weights, torch.ones(b, dtype=torch.bool), GaussNewtonConfig(max_iterations=3))
        assert bool(out.ok.all())


def test_kernel_setting_is_checked(monkeypatch):
    with pytest.raises(ValueError, match="kernel must be one of auto, fused, eager, not 'gpu'"):
        fused.resolve_kernel('gpu')
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    assert fused.resolve_kernel('auto') == 'eager' and fused.resolve_kernel('fused') == 'fused'
    prob, alpha, truth = scene_problem()
    ev = EnergyEvaluator(prob, alpha, torch.ones(prob.n_instances, 3, dtype=DT), Charbonnier())
    ev.evaluate(truth)
    assert ev._fused is None
    monkeypatch.setenv('DRISF_KERNEL', 'fast')
    with pytest.raises(ValueError, match="DRISF_KERNEL must be one of auto, fused, eager, not 'fast'"):
        fused.resolve_kernel('auto')
    with pytest.raises(fused.KernelUnavailable, match='on the CPU in float32/float64'):
        fused.available('fused', torch.float32, torch.device('meta'))
    assert not fused.available('eager', torch.float32, torch.device('cpu'))


def test_without_a_compiler_auto_falls_back_with_one_warning_and_fused_says_why(monkeypatch, tmp_path):
    monkeypatch.setattr(fused, '_libraries', {})
    monkeypatch.setattr(fused, '_warned', set())
    monkeypatch.setenv('DRISF_KERNEL_CACHE', str(tmp_path))
    monkeypatch.setenv('CC', 'no-such-cc')
    with pytest.warns(RuntimeWarning, match="eager torch energies.*no C compiler 'no-such-cc'"):
        assert not fused.available('auto', torch.float32, torch.device('cpu'))
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        assert not fused.available('auto', torch.float32, torch.device('cpu'))  # warned once
    with pytest.raises(fused.KernelUnavailable, match="no C compiler 'no-such-cc' on PATH"):
        fused.available('fused', torch.float32, torch.device('cpu'))
    # The solve still works, eagerly.
    prob, alpha, truth = scene_problem()
    b = prob.n_instances
    out = solve(prob, truth, alpha, torch.ones(b, 3, dtype=DT), torch.ones(b, dtype=torch.bool),
                GaussNewtonConfig(max_iterations=2))
    assert bool(out.ok.all())


def test_a_compile_error_is_reported_with_the_compiler_output(monkeypatch, tmp_path):
    broken = tmp_path / 'fused_energies.c'
    broken.write_text('int drisf_abi_version(void) { return }\n')
    monkeypatch.setattr(fused, '_libraries', {})
    monkeypatch.setattr(fused, 'SOURCES', [broken])
    monkeypatch.setenv('DRISF_KERNEL_CACHE', str(tmp_path / 'cache'))
    with pytest.raises(fused.KernelUnavailable, match=r'compiling fused_energies.c failed(.|\n)*error'):
        fused.library()
    assert not list((tmp_path / 'cache').glob('*.so')), 'no half-built library is left in the cache'


def test_the_build_is_cached_per_source_and_machine(monkeypatch, tmp_path):
    monkeypatch.setattr(fused, '_libraries', {})
    monkeypatch.setenv('DRISF_KERNEL_CACHE', str(tmp_path))
    fused.library()
    built = list(tmp_path.glob('fused_energies_f32_*.so'))
    assert len(built) == 1
    stamp = built[0].stat().st_mtime_ns
    monkeypatch.setattr(fused, '_libraries', {})
    fused.library()
    assert [p.stat().st_mtime_ns for p in tmp_path.glob('*.so')] == [stamp]


def test_a_new_build_removes_builds_older_than_thirty_days(monkeypatch, tmp_path):
    monkeypatch.setattr(fused, '_libraries', {})
    monkeypatch.setenv('DRISF_KERNEL_CACHE', str(tmp_path))
    old, recent, other = (tmp_path / name for name in ('fused_energies_f64_0123456789abcdef.so',
                                                        'fused_energies_f32_fedcba9876543210.so', 'notes.txt'))
    for path in (old, recent, other):
        path.write_bytes(b'')
    month_ago = time.time() - 31 * 24 * 3600
    for path in (old, other):
        os.utime(path, (month_ago, month_ago))
    fused.library()
    assert not old.exists() and recent.exists() and other.exists()
    assert len(list(tmp_path.glob('fused_energies_f32_*.so'))) == 2  # the new build and the recent one


def test_the_solver_config_carries_the_kernel_to_every_evaluation(monkeypatch):
    """SolverConfig.gauss_newton.kernel reaches the GN evaluators and the static-object check."""
    seen = []
    original = EnergyEvaluator.__init__

    def spy(self, *args, **kwargs):
        seen.append(kwargs.get('kernel'))
        original(self, *args, **kwargs)

    monkeypatch.setattr(EnergyEvaluator, '__init__', spy)
    from solver_scenes import solve_pair

    pair = make_pair(width=256, height=80, seed=2, n_cars=2, car_distance=(8.0, 14.0))
    config = SolverConfig()
    solve_pair(pair, replace(config, gauss_newton=replace(config.gauss_newton, kernel='eager', max_iterations=3)))
    assert seen and set(seen) == {'eager'}


def test_the_pipeline_builds_the_kernel_at_start_and_reports_which_one_runs(monkeypatch, tmp_path):
    from drisf_ros.pipeline import PipelineConfig, SceneFlowPipeline

    base = SolverConfig()
    for kernel, expected in (('auto', 'fused'), ('eager', 'eager')):
        solver = replace(base, gauss_newton=replace(base.gauss_newton, kernel=kernel))
        pipeline = SceneFlowPipeline(PipelineConfig(solver=solver, instances='none'))
        assert pipeline.providers['solver_kernel'] == expected
    # kernel='fused' where it cannot be built fails at start, saying why.
    monkeypatch.setattr(fused, '_libraries', {})
    monkeypatch.setenv('DRISF_KERNEL_CACHE', str(tmp_path))
    monkeypatch.setenv('CC', 'no-such-cc')
    only_fused = replace(base, gauss_newton=replace(base.gauss_newton, kernel='fused'))
    with pytest.raises(fused.KernelUnavailable, match="no C compiler 'no-such-cc'"):
        SceneFlowPipeline(PipelineConfig(solver=only_fused, instances='none'))


def test_ransac_kernel_scores_and_refines_like_eager_torch():
    """The RANSAC passes: hypothesis scores and per-chunk refinement sums equal eager torch's
    formulas, and a whole RANSAC run finds the same motions and inliers with either."""
    from drisf_ros.core.ransac import RansacConfig, _error, _residuals, ransac

    gen = torch.Generator().manual_seed(3)
    F32 = torch.float32
    g, h, m = 6, 40, 300
    points = torch.randn(g, 7, m, generator=gen, dtype=F32)
    points[:, 3] = 1.0
    a, b = torch.rand(g, m, generator=gen, dtype=F32) * 4, torch.rand(g, m, generator=gen, dtype=F32) - 0.5
    ray = torch.nn.functional.normalize(torch.randn(g, 3, m, generator=gen, dtype=F32), dim=1)
    hyp = torch.cat([se3_exp(0.2 * torch.randn(g, h, 6, generator=gen, dtype=F32))[..., :3, :3],
                     0.3 * torch.randn(g, h, 3, 1, generator=gen, dtype=F32)], dim=-1)
    want = _error(_residuals(hyp, points), a[:, None], b[:, None], ray[:, None]).clamp(max=1.0).mean(-1)
    assert torch.allclose(fused.ransac_score(hyp, points, a, b, ray), want, atol=1e-6)

    k, r, c = 5, 3, 256
    points = torch.randn(k, 7, c, generator=gen, dtype=F32)
    points[:, 3] = 1.0
    a, b = torch.rand(k, c, generator=gen, dtype=F32) * 4, torch.rand(k, c, generator=gen, dtype=F32) - 0.5
    ray = torch.nn.functional.normalize(torch.randn(k, 3, c, generator=gen, dtype=F32), dim=1)
    mask = (torch.rand(k, c, generator=gen, dtype=F32) > 0.3).float()
    precision = torch.rand(k, c, generator=gen, dtype=F32)
    motion = hyp[:k, :r]
    sums, _ = fused.ransac_refine(motion, points, a, b, ray, mask, precision)
    rel = _error(_residuals(motion, points), a[:, None], b[:, None], ray[:, None])
    is_in = (rel < 1).float() * mask[:, None]
    assert torch.allclose(sums[..., 0], (rel.clamp(max=1) * mask[:, None]).sum(-1), rtol=1e-5)
    assert torch.equal(sums[..., 1], is_in.sum(-1))
    left, right = points[:, :4], points[:, 3:]
    mom = torch.einsum('kic,krc,kjc->krij', left, is_in * precision[:, None], right)
    assert torch.allclose(sums[..., 2:].view(k, r, 4, 4), mom, rtol=1e-4, atol=1e-4)
    _, flags = fused.ransac_refine(motion[:, :1], points, a, b, ray, mask, precision, inliers=True)
    assert torch.equal(flags, is_in[:, 0] > 0)

    # Minimal fits: Horn's closed form gives Kabsch's rotation, mirrored triples included.
    from drisf_ros.core.ransac import kabsch

    src = 5 * torch.randn(200, 3, 3, generator=gen, dtype=DT)
    moved = se3_exp(torch.randn(200, 6, generator=gen, dtype=DT))
    dst = (moved[:, None, :3, :3] @ src[..., None])[..., 0] + moved[:, None, :3, 3]
    noisy = dst + 0.05 * torch.randn(dst.shape, generator=gen, dtype=DT)
    mirrored = src * torch.tensor([1.0, 1.0, -1.0], dtype=DT)
    for target in (dst, noisy, mirrored):
        want_r, want_t = kabsch(src, target)
        got_r, got_t = fused.rigid_fit3(src, target)
        assert torch.allclose(got_r, want_r, atol=1e-9) and torch.allclose(got_t, want_t, atol=1e-8)
    assert torch.allclose(fused.rigid_fit3(src, dst)[0], moved[:, :3, :3], atol=1e-9)

    prob, truth = random_problem(5, 3000, chunk=1024)
    prob.points1 = prob.points1 + 0.02 * torch.randn(prob.points1.shape, generator=gen, dtype=F32)
    bad = torch.rand(prob.valid.shape, generator=gen, dtype=F32) < 0.3
    prob.points1[bad] += 3.0  # gross outliers
    results = {kern: ransac(prob, prob.rigid_valid, RansacConfig(kernel=kern)) for kern in ('eager', 'fused')}
    eager, got = results['eager'], results['fused']
    assert bool(eager.ok.all()) and bool(got.ok.all())
    assert torch.allclose(eager.rotation, got.rotation, atol=1e-4)
    assert torch.allclose(eager.translation, got.translation, atol=1e-3)
    agree = (eager.inliers == got.inliers).float().mean()
    assert float(agree) > 0.999
    assert float((got.inliers & bad).float().sum()) < 0.01 * float(bad.sum())


def test_the_minimal_fits_on_lanes_give_the_one_at_a_time_bits():
    """drisf_rigid_fit3_lanes (what fused.rigid_fit3 runs) against the scalar drisf_rigid_fit3, to
    the bit: counts that fill no block of lanes and several, scales from millimetres to hundreds
    of metres, collinear and coincident triples (no rotation axis, a zero matrix: lanes that stop
    sweeping at once or never rotate), mixed in one call."""
    gen = torch.Generator().manual_seed(8)
    lib = fused.library()

    def fit(entry, src, dst):
        n = src.shape[0]
        rot, trans = torch.empty(n, 3, 3, dtype=DT), torch.empty(n, 3, dtype=DT)
        entry(n, src.data_ptr(), dst.data_ptr(), rot.data_ptr(), trans.data_ptr(), 1)
        return rot, trans

    for n in (1, 5, 8, 9, 23, 1000):
        scale = 10.0 ** torch.randint(-3, 3, (n,), generator=gen)
        src = torch.randn(n, 3, 3, generator=gen, dtype=DT) * scale[:, None, None]
        src[::5, 2] = 0.5 * (src[::5, 0] + src[::5, 1])  # collinear
        src[1::7] = src[1::7, :1]  # three times the same point
        moved = se3_exp(torch.randn(n, 6, generator=gen, dtype=DT))
        exact = (moved[:, None, :3, :3] @ src[..., None])[..., 0] + moved[:, None, :3, 3]
        dst = (exact + 0.01 * torch.randn(exact.shape, generator=gen, dtype=DT)).contiguous()
        want = fit(lib.drisf_rigid_fit3, src.contiguous(), dst)
        got = fused.rigid_fit3(src, dst)
        for a, b in zip(got, want):
            assert torch.equal(a.view(torch.int64), b.view(torch.int64)), n
    plain = (scale >= 1) & (torch.arange(n) % 5 != 0) & (torch.arange(n) % 7 != 1)
    assert torch.allclose(fused.rigid_fit3(src[plain], exact[plain])[0], moved[plain, :3, :3], atol=1e-6)  # real fits


def test_the_refit_rotations_are_kabschs():
    """RANSAC's refit rotations by Horn's closed form (the kernel) against Kabsch's SVD with its
    reflection fix: noisy weighted point sets, mirrored ones (the SVD alone would reflect) and a
    count that fills no block of lanes; and NaN covariances give NaN, not an error."""
    from drisf_ros.core.ransac import _rotation_from_covariance

    gen = torch.Generator().manual_seed(11)
    src = 3 * torch.randn(13, 40, 3, generator=gen, dtype=DT)
    moved = se3_exp(torch.randn(13, 6, generator=gen, dtype=DT))
    dst = (moved[:, None, :3, :3] @ src[..., None])[..., 0] + moved[:, None, :3, 3]
    dst = dst + 0.1 * torch.randn(dst.shape, generator=gen, dtype=DT)
    dst[:4] = src[:4] * torch.tensor([1.0, -1.0, 1.0], dtype=DT)  # mirror images
    w = torch.rand(13, 40, generator=gen, dtype=DT)
    cs = (w[..., None] * src).sum(1) / w.sum(1, keepdim=True)
    cd = (w[..., None] * dst).sum(1) / w.sum(1, keepdim=True)
    cov = (w[..., None] * (src - cs[:, None])).transpose(1, 2) @ (dst - cd[:, None])
    want_r, want_t = _rotation_from_covariance(cov, cs, cd)
    got_r, got_t = _rotation_from_covariance(cov, cs, cd, compiled=True)
    assert torch.allclose(got_r, want_r, atol=1e-10) and torch.allclose(got_t, want_t, atol=1e-9)
    assert torch.allclose(torch.det(got_r), torch.ones(13, dtype=DT))
    assert torch.allclose(got_r[4:], moved[4:, :3, :3], atol=0.05)
    assert bool(torch.isnan(fused.rotation_from_covariance(torch.full((2, 3, 3), float('nan'), dtype=DT))).all())


def _smoothing_case(h: int, w: int, dtype, seed: int = 7):
    """Disparities with a depth edge, NaN where invalid, and three column segments."""
    gen = torch.Generator().manual_seed(seed)
    disparity = (20 + 3 * torch.rand(h, w, generator=gen, dtype=torch.float64)).to(dtype)
    disparity[:, (w * 4) // 7:] += 5.0  # a depth edge: across it the tolerance keeps the sides apart
    valid = torch.rand(h, w, generator=gen, dtype=torch.float64) > 0.2
    disparity[~valid] = float('nan')
    segments = (torch.arange(w)[None, :] // 17).expand(h, w).contiguous()
    return disparity, valid, segments


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
@pytest.mark.parametrize('size', [(37, 53), (1, 40), (40, 1), (9, 20), (6, 100)])
def test_disparity_smoothing_kernel_matches_eager(dtype, size):
    """problem.smooth_disparity: the compiled pass equals the eager one to the bit (same sums, same
    order), with invalid pixels holding NaN, segments, the image border, images narrower than a
    block of 16 and the tolerance test."""
    from drisf_ros.core.problem import smooth_disparity

    disparity, valid, segments = _smoothing_case(*size, dtype)
    for radius, seg in ((2, segments), (1, None), (3, segments), (2, None)):
        want = smooth_disparity(disparity, valid, radius, 2.0, seg, kernel='eager')
        got = smooth_disparity(disparity, valid, radius, 2.0, seg, kernel='fused')
        assert bool(torch.isnan(got[~valid]).all())
        assert torch.equal(got[valid], want[valid]), (radius, float((got - want)[valid].abs().max()))
        if size == (37, 53):
            assert (got[valid] != disparity[valid]).float().mean() > 0.9  # it does smooth
    # Recording a gradient keeps it differentiable (eager).
    d = disparity.nan_to_num(1.0).requires_grad_(True)
    smooth_disparity(d, valid, 2, 2.0, segments).sum().backward()
    assert d.grad is not None


@pytest.mark.skipif('avx512f' not in open('/proc/cpuinfo').read(),
                    reason='needs an AVX-512 CPU (elsewhere the row loop is the only path, tested above)')
def test_disparity_smoothing_row_loop_build_matches_eager(tmp_path):
    """fused_problem.c built without AVX-512 (the row loop alone, as other CPUs and the float64
    build run it) gives the eager sums to the bit too."""
    import ctypes
    import shutil
    import subprocess

    from drisf_ros.core.problem import smooth_disparity

    compiler = os.environ.get('CC', 'cc')
    if shutil.which(compiler) is None:
        pytest.skip(f'no C compiler {compiler!r}')
    source = fused.SOURCES[0].with_name('fused_problem.c')
    target = tmp_path / 'smooth_rows.so'
    flags = [f for f in fused.flags_for(source) if f != '-shared'] + ['-shared', '-mno-avx512f']
    subprocess.run([compiler, *flags, '-o', str(target), str(source), '-lm'], check=True, capture_output=True, timeout=300)
    lib = ctypes.CDLL(str(target))
    disparity, valid, segments = _smoothing_case(37, 53, torch.float32)
    flags8 = valid.to(torch.uint8).contiguous()
    for radius, seg in ((2, segments), (1, None)):
        out = torch.empty_like(disparity)
        code = lib.drisf_smooth_disparity(ctypes.c_int64(37), ctypes.c_int64(53), ctypes.c_void_p(disparity.data_ptr()),
                                          ctypes.c_void_p(flags8.data_ptr()),
                                          ctypes.c_void_p(seg.data_ptr() if seg is not None else None), ctypes.c_int64(radius),
                                          ctypes.c_double(2.0), ctypes.c_void_p(out.data_ptr()), ctypes.c_int(1))
        assert code == 0
        want = smooth_disparity(disparity, valid, radius, 2.0, seg, kernel='eager')
        assert torch.equal(out[valid], want[valid])


def test_non_finite_and_huge_motions_cannot_crash_the_kernel():
    """A NaN motion (a failed step) gets NaN sums for its instance only, as in eager torch; motions
    that throw every point far outside the image or to infinity are evaluated without reading
    outside the image."""
    prob, alpha, truth = scene_problem()
    b = prob.n_instances
    weights = torch.ones(b, 3, dtype=DT)
    motion = truth.clone()
    motion[1] = float('nan')
    motion[2, :3, 3] = torch.tensor([1e30, -1e30, 1e30], dtype=DT)
    motion[3, :3, 3] = torch.tensor([float('inf'), 0.0, 0.0], dtype=DT)
    for covariance in (False, True):
        eager, got = both(prob, alpha, weights, motion, covariance=covariance)
        assert bool(torch.isnan(got.energy[1])) and bool(torch.isnan(got.hessian[1]).all())
        assert torch.isfinite(eager.energy[1]).item() is False
        assert torch.allclose(got.energy[0], eager.energy[0], rtol=1e-9)
        assert torch.allclose(got.hessian[0], eager.hessian[0], rtol=1e-9, atol=1e-9 * float(eager.hessian[0].abs().max()))
        # Thrown 1e30 m away: outside the image (no photometric term), finite flow and rigid terms.
        assert bool(torch.isfinite(got.energy[2])) and torch.allclose(got.energy[2], eager.energy[2], rtol=1e-6)


def test_the_options_offer_exactly_the_kernel_settings():
    """drisf_ros.options spells the choices out (reading the options imports no torch)."""
    from drisf_ros.options import KERNEL_CHOICES
    from drisf_ros.ros.params import _check_value

    assert KERNEL_CHOICES == fused.KERNELS
    assert _check_value('solver.kernel', 'fused') is None
    assert _check_value('solver.kernel', 'gpu') == "solver.kernel must be one of 'auto', 'fused', 'eager'; got 'gpu'"


@pytest.mark.parametrize('dtype', [torch.float32, torch.float64])
def test_dense_composition_kernel_matches_eager(dtype):
    """compose.dense_scene_flow, compiled and eager, on a scene with a failed object (its pixels
    take the background's motion), an id the solution lacks, NaN and negative disparities, invalid
    pixels, and points the motion sends behind the camera."""
    from drisf_ros.core.compose import dense_scene_flow
    from drisf_ros.core.solver import solve_frame

    pair = make_pair(width=320, height=96, seed=4, n_cars=3, car_distance=(8.0, 20.0))
    cues = cues_from_pair(pair, dtype=dtype, seed=1, flow_sigma=0.5, disparity_sigma=0.3, outlier_fraction=0.1)
    sol = solve_frame(config=SolverConfig(), **cues)
    failed, behind = [s.instance_id for s in sol.statuses if s.ok and s.instance_id != 0][:2]
    statuses = [replace(s, ok=False) if s.instance_id == failed else s for s in sol.statuses]
    motions = sol.motions.clone()
    motions[sol.index_of(behind), 2, 3] = -1e4  # its points end up behind the camera
    sol = replace(sol, statuses=statuses, motions=motions)
    ids = cues['instance_map'].clone()
    ids[:10, :40] = 99  # no such instance in the solution: the background's motion
    d0 = cues['disparity0'].clone()
    d0[20:30, 100:140] = float('nan')
    d0[30:35, 100:140] = -3.0
    valid0 = cues['valid0'].clone()
    valid0[60:70, 200:260] = False
    with torch.no_grad():
        got = dense_scene_flow(pair.camera, sol, ids, d0, valid0, kernel='fused')
        want = dense_scene_flow(pair.camera, sol, ids, d0, valid0, kernel='eager')
    assert torch.equal(got.valid, want.valid) and torch.equal(got.motion_source, want.motion_source)
    assert got.valid.float().mean() > 0.5 and not got.valid[20:35, 100:140].any()
    assert (got.motion_source[ids == failed] == 0).all()
    assert (ids == behind).sum() > 50 and (~got.valid[ids == behind]).all()
    tol = dict(rtol=1e-5, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-10)
    for name in ('disparity0', 'disparity_warp', 'flow_rigid', 'scene_flow'):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        torch.testing.assert_close(a, b, equal_nan=True, **tol, msg=name)
    # A failed background: its pixels, a negative id's (read as the background's) and the failed
    # object's (which fall back to it) have no motion; the other objects keep theirs.
    ids[90:, :30] = -1
    no_bg = replace(sol, statuses=[replace(s, ok=False) if s.instance_id == 0 else s for s in sol.statuses])
    with torch.no_grad():
        got = dense_scene_flow(pair.camera, no_bg, ids, d0, valid0, kernel='fused')
        want = dense_scene_flow(pair.camera, no_bg, ids, d0, valid0, kernel='eager')
    assert torch.equal(got.valid, want.valid) and torch.equal(got.motion_source, want.motion_source)
    assert (got.motion_source[(ids <= 0) | (ids == failed)] == -1).all() and (got.motion_source[ids == behind] == behind).all()
    for name in ('disparity0', 'disparity_warp', 'flow_rigid', 'scene_flow'):
        torch.testing.assert_close(getattr(got, name), getattr(want, name), equal_nan=True, **tol, msg=name)
    # With a gradient to record, the eager path runs (and keeps the graph).
    leaf = d0.clone().requires_grad_(True)
    traced = dense_scene_flow(pair.camera, sol, ids, leaf, valid0, kernel='auto')
    assert traced.scene_flow.requires_grad


@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
@pytest.mark.parametrize('fixed', [False, True])
def test_compiled_gauss_newton_control_takes_the_eager_steps(fixed, dtype):
    """fused.GaussNewtonControl against gauss_newton._EagerControl, step by step, on scripted
    sums that exercise every branch: a system that is not positive definite (its step fails), an
    inactive instance, steps that shrink along one line (the SQUAREM jump), a rejected step (the
    damping grows), a plateau, and a non-finite energy."""
    from drisf_ros.core.gauss_newton import _EagerControl

    b = 6
    gen = torch.Generator().manual_seed(3)
    m = torch.randn(b, 6, 6, generator=gen, dtype=dtype)
    hess = m @ m.transpose(1, 2) + 0.5 * torch.eye(6, dtype=dtype)
    hess[2] = -torch.eye(6, dtype=dtype)
    grad = 0.05 * torch.randn(b, 6, generator=gen, dtype=dtype)
    energy = torch.rand(b, generator=gen, dtype=dtype) + 1.0
    init = se3_exp(0.1 * torch.randn(b, 6, generator=gen, dtype=dtype))
    active = torch.tensor([True, True, True, False, True, True])
    config = GaussNewtonConfig(fixed_iterations=fixed)
    # float64: to rounding; float32: the compiled Cholesky and exponential run in double.
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    controls = [cls(init.to(dtype), active, energy, hess, grad, config) for cls in (_EagerControl, fused.GaussNewtonControl)]
    factor = torch.tensor([0.9, 0.9, 0.9, 0.9, 1.5, 1.0 - 1e-9], dtype=dtype)
    jumped = False
    for step in range(6):
        proposed = [c.propose().clone() for c in controls]
        torch.testing.assert_close(proposed[0], proposed[1], rtol=0, atol=tol)
        for name in ('good', 'jump', 'delta'):
            torch.testing.assert_close(getattr(controls[0], name), getattr(controls[1], name), rtol=0, atol=tol)
        jumped |= bool(controls[0].jump.any())
        accepted = []
        for c in controls:
            e_new = c.energy * factor
            if step == 2:
                e_new[1] = float('nan')
            accepted.append(c.update(e_new, c.hess, 0.8 * c.grad).clone())
        assert torch.equal(accepted[0], accepted[1]), step
        if step == 2:
            assert not bool(accepted[0][1])  # the non-finite energy
        for name in ('motion', 'energy', 'hess', 'grad', 'damping', 'iterations', 'running', 'solve_failed', 'older',
                     'newer', 'in_a_row'):
            torch.testing.assert_close(getattr(controls[0], name), getattr(controls[1], name), rtol=0, atol=tol,
                                       msg=lambda text, name=name, step=step: f'{name} after step {step}: {text}')
    eager = controls[0]
    assert bool(eager.solve_failed[2]) and not bool(eager.solve_failed[0])  # not positive definite
    assert int(eager.iterations[3]) == 0  # inactive
    if not fixed:
        assert float(eager.damping[4]) >= 1e3 * config.rejected_damping  # its steps are all rejected
        assert jumped  # the 0.8-shrinking steps along one line
        assert not bool(eager.running[2]) and int(eager.iterations[2]) == 1
        assert not bool(eager.running[5]) and int(eager.iterations[5]) == 1  # the plateau
    else:
        assert eager.iterations.tolist() == [6, 6, 6, 0, 6, 6] and torch.equal(eager.running, active)


@pytest.mark.parametrize('max_pixels', [None, 300, 10**9])
def test_ego_agreement_samples_are_eager_to_the_bit(max_pixels, monkeypatch):
    """scene.ego_samples compiled against the eager path: the same samples to the bit (so the
    same medians and count), with targets leaving the image on every side, NaN flows, targets
    exactly on the last row and column (grid_sample's border) and off-grid ones; a grid of
    about max_pixels."""
    from drisf_ros.core.scene import ego_agreement, ego_samples

    gen = torch.Generator().manual_seed(11)
    h, w = 41, 67
    grey0 = torch.rand(h, w, generator=gen)
    grey1 = torch.rand(h, w, generator=gen)
    flow = (torch.rand(h, w, 2, generator=gen) - 0.5) * 6
    flow[::5, ::3] *= 20  # far outside
    flow[3, ::4, 0] = float('nan')
    xs = torch.arange(w, dtype=torch.float32)
    flow[7, :, 0] = (w - 1) - xs  # onto the last column exactly
    flow[9, :, 1] = float(h - 1 - 9)  # onto the last row exactly
    mask = torch.rand(h, w, generator=gen) > 0.3
    got = ego_agreement(grey0, grey1, flow, mask, max_pixels)
    samples = ego_samples(grey0, grey1, flow, mask, max_pixels)
    assert fused.ego_samples(grey0, grey1, flow, mask, 1) is not None  # the kernel serves here
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    want = ego_agreement(grey0, grey1, flow, mask, max_pixels)
    assert got == want
    for a, b in zip(samples, ego_samples(grey0, grey1, flow, mask, max_pixels)):
        assert torch.equal(a, b)
    assert 100 < got.pixels < mask.sum() or max_pixels == 300
    nothing = ego_agreement(grey0, grey1, flow, torch.zeros_like(mask), max_pixels)
    monkeypatch.delenv('DRISF_KERNEL')
    assert ego_agreement(grey0, grey1, flow, torch.zeros_like(mask), max_pixels).pixels == nothing.pixels == 0
    with pytest.raises(ValueError, match='>= 1'):
        ego_agreement(grey0, grey1, flow, mask, 0)
