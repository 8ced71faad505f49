"""SQUAREM extrapolation of the IRLS crawl: lands on the limit of straight, shrinking steps,
stays out of the way otherwise, and ends the solve lower in fewer steps."""

from dataclasses import replace

import torch

from drisf_ros.core.gauss_newton import _squarem_jump
from drisf_ros.core.solver import SolverConfig
from drisf_ros.synthetic import make_pair

from solver_scenes import motion_errors, solve_pair

DT = torch.float64


def test_jump_lands_on_the_limit_of_geometrically_shrinking_steps():
    r = torch.tensor([[0.02, -0.01, 0.03, 1e-3, -2e-3, 5e-4]], dtype=DT)
    for q in (0.6, 0.8, 0.9):
        step, worth = _squarem_jump(r, q * r, max_scale=10.0)
        # From the current point (after r and q r) the rest of the sequence is q^2 r / (1 - q).
        assert torch.allclose(step, q * q / (1 - q) * r, rtol=1e-12), q
        assert bool(worth[0])


def test_no_jump_for_fast_turning_or_growing_steps():
    r = torch.tensor([[0.02, -0.01, 0.03, 1e-3, -2e-3, 5e-4]], dtype=DT)
    turned = torch.tensor([[-0.01, 0.02, 0.0, 0.0, 0.0, 0.0]], dtype=DT) * 0.9
    cases = {'fast': 0.3 * r, 'turning': turned, 'growing': 1.1 * r, 'stopped': torch.zeros_like(r)}
    for name, newer in cases.items():
        _, worth = _squarem_jump(r, newer, max_scale=10.0)
        assert not bool(worth[0]), name


def test_a_far_limit_is_clamped():
    r = torch.tensor([[1e-3, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=DT)
    step, worth = _squarem_jump(r, 0.99 * r, max_scale=10.0)
    a = -10.0
    v = -0.01 * r
    assert bool(worth[0]) and torch.allclose(step, (-2 * a - 2) * r + (a * a - 1) * v)


def test_extrapolation_ends_the_background_lower_in_fewer_steps():
    # The photometric-only background converges linearly under IRLS; with noisy cues it crawls.
    pair = make_pair(width=416, height=128, seed=2, n_cars=4, car_distance=(10.0, 22.0))
    base = SolverConfig()
    base = replace(base, gauss_newton=replace(base.gauss_newton, continuation=None))
    plain_config = replace(base, gauss_newton=replace(base.gauss_newton, extrapolate=False))
    noise = dict(flow_sigma=1.0, disparity_sigma=0.5, seed=3)
    plain = solve_pair(pair, plain_config, **noise)
    fast = solve_pair(pair, base, **noise)
    p_bg, f_bg = plain.statuses[plain.index_of(0)], fast.statuses[fast.index_of(0)]
    assert f_bg.ok and f_bg.converged
    assert f_bg.iterations <= 0.75 * p_bg.iterations, (f_bg, p_bg)
    assert f_bg.energy <= p_bg.energy, (f_bg.energy, p_bg.energy)
    t_plain, r_plain = motion_errors(plain, pair)[0]
    t_fast, r_fast = motion_errors(fast, pair)[0]
    assert t_fast < 1e-3 and r_fast < 1e-4, (t_fast, r_fast, t_plain, r_plain)
