"""Re-laying out the usable points densely, or taking the covariance sums from the last step,
changes nothing the solver reports."""

import torch

from drisf_ros.bench.solver import random_problem
from drisf_ros.core.energies import EnergyEvaluator
from drisf_ros.core.gauss_newton import block_score_outer, GaussNewtonConfig, _covariance, solve
from drisf_ros.core.geometry import se3_exp
from drisf_ros.core.problem import compact_problem
from drisf_ros.core.robust import Charbonnier

DT = torch.float64


def test_compacted_problem_gives_the_same_sums_and_covariance():
    prob, truth = random_problem(3, 1500, chunk=512, dtype=DT, seed=4)
    gen = torch.Generator().manual_seed(1)
    alpha = (torch.rand(prob.valid.shape, generator=gen, dtype=DT) > 0.3).to(DT) * prob.valid
    weights = torch.tensor([[1.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 1.0, 1.0]], dtype=DT)
    motion = se3_exp(torch.randn(3, 6, generator=gen, dtype=DT) * 0.01) @ truth
    keep = prob.valid & (alpha > 0)
    compact, (alpha_c,) = compact_problem(prob, keep, 256, [alpha])
    assert compact.points0.shape[1] == 256
    assert int(compact.valid.sum()) == int(keep.sum())
    # Every point stays with its instance.
    assert torch.equal(compact.counts(compact.valid), prob.counts(keep))
    robust = Charbonnier()
    for covariance in (False, True):
        full = EnergyEvaluator(prob, alpha, weights, robust).evaluate(motion, covariance=covariance)
        dense = EnergyEvaluator(compact, alpha_c, weights, robust).evaluate(motion, covariance=covariance)
        for name in ('energy', 'hessian', 'gradient', 'residual_count', 'score_outer', 'curvature'):
            a, b = getattr(full, name), getattr(dense, name)
            if a is None:
                assert b is None
                continue
            assert torch.allclose(a, b, rtol=1e-9, atol=1e-9 * float(a.abs().max())), name


def test_compaction_keeps_an_empty_chunk_for_an_instance_with_no_usable_points():
    prob, _ = random_problem(2, 700, chunk=256, dtype=DT)
    keep = prob.valid.clone()
    keep[prob.chunk_instance == 0] = False
    compact, _ = compact_problem(prob, keep, 256)
    assert int((compact.chunk_instance == 0).sum()) == 1
    assert not bool(compact.valid[compact.chunk_instance == 0].any())
    assert int(compact.valid.sum()) == 700


def test_covariance_from_the_last_step_equals_a_fresh_evaluation_at_the_solution():
    # Instance 0 starts at its true motion and stops after one step; 1 and 2 start far off and
    # still run at the last step, whose evaluation then supplies their covariance sums.
    prob, truth = random_problem(3, 1500, chunk=512, dtype=DT, seed=2)
    alpha = prob.valid.to(DT)
    weights = torch.ones(3, 3, dtype=DT)
    active = torch.ones(3, dtype=torch.bool)
    offset = torch.tensor([[0.0] * 6, [0.05, -0.04, 0.1, 0.01, -0.02, 0.01], [-0.08, 0.03, 0.2, -0.01, 0.015, 0.02]], dtype=DT)
    init = se3_exp(offset) @ truth
    # Per-pixel covariance: the last step's sums are reused where that step was accepted.
    config = GaussNewtonConfig(max_iterations=3, continuation=None, covariance_block_px=0.0)
    result = solve(prob, init, alpha, weights, active, config)
    assert int(result.iterations[0]) < 3 and result.iterations[1:].tolist() == [3, 3]
    at_solution = EnergyEvaluator(prob, alpha, weights, config.robust).evaluate(result.motion, covariance=True)
    expected, _ = _covariance(at_solution, config)
    assert torch.allclose(result.covariance, expected, rtol=1e-8, atol=0.0)
    assert torch.allclose(result.energy, at_solution.energy, rtol=1e-10)
    assert torch.equal(result.residual_count, at_solution.residual_count)
    # Block sums (the default): the same motions, the covariance from one fresh evaluation.
    blocked = solve(prob, init, alpha, weights, active, GaussNewtonConfig(max_iterations=3, continuation=None))
    assert torch.equal(blocked.motion, result.motion)
    fresh = EnergyEvaluator(prob, alpha, weights, config.robust).evaluate(blocked.motion, covariance=True)
    want, _ = _covariance(fresh, config, block_score_outer(prob, fresh, GaussNewtonConfig().covariance_block_px))
    assert torch.allclose(blocked.covariance, want, rtol=1e-8, atol=0.0)


def test_covariance_mode_reports_the_same_energy():
    prob, truth = random_problem(2, 900, chunk=256, dtype=DT, seed=3)
    alpha = prob.valid.to(DT)
    weights = torch.tensor([[1.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=DT)
    motion = se3_exp(torch.full((2, 6), 0.01, dtype=DT)) @ truth
    ev = EnergyEvaluator(prob, alpha, weights, Charbonnier())
    plain, with_cov = ev.evaluate(motion), ev.evaluate(motion, covariance=True)
    assert torch.allclose(plain.energy, with_cov.energy, rtol=1e-12)
