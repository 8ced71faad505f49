"""The analytic Jacobians of the three energies against autograd of independent residual code,
for both evaluators: eager torch and the compiled kernel (core/fused.py)."""

import pytest
import torch

from drisf_ros.core.energies import EnergyEvaluator
from drisf_ros.core.geometry import StereoCamera, pixel_grid, se3_exp, transform_points
from drisf_ros.core.problem import build_problem, sample_image, segment_sum
from drisf_ros.core.robust import Charbonnier

DT = torch.float64


@pytest.fixture(params=['eager', 'fused'])
def kernel(request):
    return request.param


def small_problem(seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    cam = StereoCamera(fx=200.0, fy=200.0, cx=40.0, cy=20.0, baseline=0.5, width=80, height=40)
    u, v = pixel_grid(40, 80, DT)
    d0 = 8.0 + 2.0 * torch.sin(u / 9.0) + torch.cos(v / 7.0)
    flow = torch.stack([1.5 + 0.3 * torch.sin(v / 5.0), -0.7 + 0.2 * torch.cos(u / 6.0)], dim=-1)
    d1 = 8.5 + 2.0 * torch.sin(u / 8.0) + 0.5 * torch.cos(v / 6.0)
    # A smooth image so its central-difference gradient matches the bilinear derivative well.
    grey = 0.5 + 0.2 * torch.sin(u / 4.0 + 0.3 * v) * torch.cos(v / 5.0)
    inst = torch.zeros(40, 80, dtype=torch.long)
    inst[10:30, 20:50] = 3
    ones = torch.ones(40, 80, dtype=torch.bool)
    prob = build_problem(
        camera=cam, instance_map=inst, instance_ids=[0, 3], disparity0=d0, valid0=ones, disparity1=d1, valid1=ones,
        flow=flow, flow_valid=ones, grey0=grey * 0.9, grey1=grey, chunk=256,
    )
    return prob, cam, gen


def evaluate(prob, motion, alpha, lam_row, robust, **kwargs):
    """Sums of every instance, all at the same ``motion`` (4, 4) and term weights."""
    b = prob.n_instances
    weights = torch.tensor(lam_row, dtype=DT).expand(b, 3)
    return EnergyEvaluator(prob, alpha, weights, robust, **kwargs).evaluate(motion.expand(b, 4, 4))


def reference_energy(prob, cam, motion, lam_row, robust, delta):
    """Energy of every instance at exp(delta) T, written directly from the paper's definitions."""
    k = prob.points0.shape[0]
    lam = torch.tensor(lam_row, dtype=DT).expand(k, 3)
    t = se3_exp(delta) @ motion
    xp = transform_points(t, prob.points0)
    z = xp[..., 2]
    uv = torch.stack([cam.fx * xp[..., 0] / z + cam.cx, cam.fy * xp[..., 1] / z + cam.cy], dim=-1)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= cam.width - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= cam.height - 1)
    photo = prob.intensity0 - sample_image(prob.image1[:, :1], uv)[..., 0]
    e_photo = torch.where(prob.valid & inside, robust.rho(photo**2), torch.zeros_like(photo)).sum(1)
    r_rigid = xp - prob.points1
    e_rigid = torch.where(prob.rigid_valid, robust.rho((r_rigid**2).sum(-1)), torch.zeros_like(z)).sum(1)
    r_flow = uv - prob.pixels - prob.flow
    e_flow = torch.where(prob.flow_valid, robust.rho((r_flow**2).sum(-1)), torch.zeros_like(z)).sum(1)
    per_chunk = lam[:, 0] * e_photo + lam[:, 1] * e_rigid + lam[:, 2] * e_flow
    return segment_sum(per_chunk, prob.chunk_instance, prob.n_instances)


def test_gradient_matches_autograd_for_each_term(kernel):
    prob, cam, _ = small_problem()
    robust = Charbonnier()
    motion = se3_exp(torch.tensor([0.05, -0.02, 0.3, 0.01, -0.02, 0.005], dtype=DT))
    alpha = torch.ones_like(prob.intensity0)
    for lam_row in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]):
        ne = evaluate(prob, motion, alpha, lam_row, robust, kernel=kernel)
        ref = reference_energy(prob, cam, motion, lam_row, robust, torch.zeros(6, dtype=DT))
        assert torch.allclose(ne.energy, ref, rtol=1e-10)
        grad = torch.autograd.functional.jacobian(
            lambda d, lam_row=lam_row: reference_energy(prob, cam, motion, lam_row, robust, d).sum(), torch.zeros(6, dtype=DT)
        )
        got = ne.gradient.sum(0)
        # The photometric term uses central-difference image gradients instead of the bilinear
        # derivative, so it agrees to a few per cent; the geometric terms agree exactly.
        tol = 0.05 if lam_row[0] > 0 else 1e-8
        assert torch.allclose(got, grad, rtol=tol, atol=tol * grad.abs().max()), (lam_row, got, grad)


def test_hessian_is_weighted_jtj_of_the_residuals(kernel):
    """With a quadratic penalty (alpha = 1) the GN Hessian is sum w J^T J with w = 2."""
    prob, cam, _ = small_problem(1)
    robust = Charbonnier(alpha=1.0, eps=0.0)
    motion = se3_exp(torch.tensor([0.02, 0.01, 0.2, -0.01, 0.02, 0.0], dtype=DT))
    alpha = torch.ones_like(prob.intensity0)

    def residuals(delta):
        t = se3_exp(delta) @ motion
        xp = transform_points(t, prob.points0)
        z = xp[..., 2]
        uv = torch.stack([cam.fx * xp[..., 0] / z + cam.cx, cam.fy * xp[..., 1] / z + cam.cy], dim=-1)
        r_rigid = torch.where(prob.rigid_valid[..., None], xp - prob.points1, torch.zeros_like(xp))
        r_flow = torch.where(prob.flow_valid[..., None], uv - prob.pixels - prob.flow, torch.zeros_like(uv))
        return torch.cat([r_rigid.reshape(-1), r_flow.reshape(-1)])

    jac = torch.autograd.functional.jacobian(residuals, torch.zeros(6, dtype=DT), vectorize=True, strategy='forward-mode')
    expected = 2.0 * jac.T @ jac
    ne = evaluate(prob, motion, alpha, [0.0, 1.0, 1.0], robust, kernel=kernel)
    assert torch.allclose(ne.hessian.sum(0), expected, rtol=1e-9, atol=1e-9 * expected.abs().max())


def test_alpha_prunes_every_term_unless_flow_is_exempted(kernel):
    """RANSAC outliers (alpha = 0) leave every energy; with alpha_on_flow=False the flow term keeps them."""
    prob, cam, _ = small_problem(2)
    robust = Charbonnier()
    motion = torch.eye(4, dtype=DT)
    zeros = torch.zeros_like(prob.intensity0)
    for lam_row in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]):
        ne = evaluate(prob, motion, zeros, lam_row, robust, kernel=kernel)
        assert float(ne.energy.sum()) == 0.0
        kept = evaluate(prob, motion, zeros, lam_row, robust, alpha_on_flow=False, kernel=kernel)
        assert (float(kept.energy.sum()) > 0.0) == (lam_row[2] > 0)


def test_photometric_hessian_is_weighted_jtj_on_a_linear_image(kernel):
    """On an image that is linear in (u, v) the central-difference gradient is exact, so the
    photometric Gauss-Newton sums equal 2 J^T J and 2 J^T r (alpha = 1) of autograd's Jacobian."""
    prob, cam, _ = small_problem(3)
    u, v = pixel_grid(40, 80, DT)
    grey1 = 0.3 + 0.004 * u - 0.003 * v
    gx = torch.full_like(grey1, 0.004)
    gy = torch.full_like(grey1, -0.003)
    prob.image1 = torch.stack([grey1, gx, gy])[None]
    robust = Charbonnier(alpha=1.0, eps=0.0)
    motion = se3_exp(torch.tensor([0.01, -0.01, 0.1, 0.005, -0.01, 0.002], dtype=DT))
    alpha = torch.ones_like(prob.intensity0)
    object_chunks = prob.chunk_instance == 1  # instance id 3, well inside the image

    def residuals(delta):
        xp = transform_points(se3_exp(delta) @ motion, prob.points0)
        uv = torch.stack([cam.fx * xp[..., 0] / xp[..., 2] + cam.cx, cam.fy * xp[..., 1] / xp[..., 2] + cam.cy], dim=-1)
        r = sample_image(prob.image1[:, :1], uv)[..., 0] - prob.intensity0
        return torch.where(prob.valid & object_chunks[:, None], r, torch.zeros_like(r)).reshape(-1)

    jac = torch.autograd.functional.jacobian(residuals, torch.zeros(6, dtype=DT), vectorize=True)
    res = residuals(torch.zeros(6, dtype=DT))
    b = prob.n_instances
    weights = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=DT)
    assert b == 2
    ne = EnergyEvaluator(prob, alpha, weights, robust, kernel=kernel).evaluate(motion.expand(b, 4, 4))
    expected_h = 2.0 * jac.T @ jac
    assert torch.allclose(ne.hessian[1], expected_h, rtol=1e-9, atol=1e-9 * expected_h.abs().max())
    assert torch.allclose(ne.gradient[1], 2.0 * jac.T @ res, rtol=1e-9, atol=1e-12)
    assert torch.allclose(ne.energy[1], (res * res).sum(), rtol=1e-12)
    assert float(ne.hessian[0].abs().max()) == 0.0


def test_the_t1_disparity_spread_at_points_is_the_2x2_block_range():
    # build_problem's depth-edge test: max - min of the 2x2 block whose top-left pixel is each
    # point's, the border replicated; read at the points (what two whole-image max-pools gave).
    import torch.nn.functional as F

    from drisf_ros.core.problem import _neighbour_spread

    gen = torch.Generator().manual_seed(3)
    img = torch.rand(37, 53, dtype=torch.float64, generator=gen)
    padded = F.pad(img[None, None], (0, 1, 0, 1), mode='replicate')
    pooled = (F.max_pool2d(padded, 2, stride=1) + F.max_pool2d(-padded, 2, stride=1))[0, 0]
    rows, cols = torch.meshgrid(torch.arange(37), torch.arange(53), indexing='ij')
    got = _neighbour_spread(img, rows.reshape(-1), cols.reshape(-1)).reshape(37, 53)
    assert torch.equal(got, pooled)
    assert float(got[-1, -1]) == 0.0 and float(got[0, 0]) == float(img[:2, :2].max() - img[:2, :2].min())


def test_an_evaluator_at_another_epsilon_gives_a_fresh_evaluators_sums(kernel):
    # The continuation stages share one evaluator (at_penalty): its sums, covariance ones too,
    # must be those of an evaluator built at that epsilon, to the bit, and its own must not move.
    prob, _, _ = small_problem(2)
    motion = se3_exp(torch.tensor([0.03, -0.01, 0.25, 0.01, -0.02, 0.005], dtype=DT)).expand(prob.n_instances, 4, 4)
    alpha = torch.ones_like(prob.intensity0)
    weights = torch.tensor([1.0, 1.0, 1.0], dtype=DT).expand(prob.n_instances, 3)
    coarse, fine = Charbonnier(eps=1e-2), Charbonnier(eps=1e-5)
    shared = EnergyEvaluator(prob, alpha, weights, fine, kernel=kernel)
    before = shared.evaluate(motion)
    for robust in (coarse, fine, Charbonnier(eps=1e-3)):
        fresh = EnergyEvaluator(prob, alpha, weights, robust, kernel=kernel)
        staged = shared.at_penalty(robust)
        for covariance in (False, True):
            want, got = fresh.evaluate(motion, covariance=covariance), staged.evaluate(motion, covariance=covariance)
            for name in ('energy', 'hessian', 'gradient'):
                assert torch.equal(getattr(got, name), getattr(want, name)), (robust, covariance, name)
    assert not torch.equal(shared.at_penalty(coarse).evaluate(motion).energy, before.energy)
    after = shared.evaluate(motion)
    assert torch.equal(after.energy, before.energy) and torch.equal(after.hessian, before.hessian)
    with pytest.raises(ValueError, match='keeps alpha'):
        shared.at_penalty(Charbonnier(alpha=0.3, eps=1e-5))
