"""The rigid-instance solver on synthetic scenes with exact ground truth (paper §3.3)."""

import math
from dataclasses import replace

import pytest
import torch

from drisf_ros.core.solver import SolverConfig, _pixel_counts, _pixel_counts_numpy, _pixel_counts_torch, background_grid
from drisf_ros.synthetic import make_pair

from solver_scenes import motion_errors, pixel_counts, solve_pair

RIGID_FLOW = (0.0, 1.0, 1.0)


@pytest.fixture(scope='module')
def scene():
    return make_pair(width=416, height=128, seed=2, n_cars=4, car_distance=(10.0, 22.0))


def test_noise_free_rigid_and_flow_energies_recover_every_motion(scene):
    config = SolverConfig(foreground_weights=RIGID_FLOW, background_weights=RIGID_FLOW)
    sol = solve_pair(scene, config)
    counts = pixel_counts(scene)
    errors = motion_errors(sol, scene)
    checked = [i for i in sol.instance_ids if counts[i] >= 500]
    assert 0 in checked and len(checked) >= 3
    for inst in checked:
        status = sol.statuses[sol.index_of(inst)]
        assert status.ok, status
        t_err, r_err = errors[inst]
        assert t_err < 1e-4 and r_err < 1e-4, (inst, errors[inst], status)


@pytest.mark.parametrize('kernel', ['eager', 'fused'])
def test_paper_default_energies_on_rendered_images(scene, kernel):
    config = SolverConfig()
    sol = solve_pair(scene, replace(config, gauss_newton=replace(config.gauss_newton, kernel=kernel)))
    counts = pixel_counts(scene)
    errors = motion_errors(sol, scene)
    for inst in [i for i in sol.instance_ids if counts[i] >= 500]:
        t_err, r_err = errors[inst]
        assert t_err < 0.01 and r_err < 1e-3, (inst, errors[inst], sol.statuses[sol.index_of(inst)])


def test_background_grid_keeps_objects_whole_and_a_regular_background_subsample():
    background = torch.ones(100, 120, dtype=torch.bool)
    background[40:60, 50:80] = False  # an object
    grid = background_grid(background, background, 1000)
    assert bool(grid[~background].all())  # every object pixel stays
    kept = grid & background
    assert 1000 <= int(kept.sum()) < 4 * 1000
    rows = torch.nonzero(kept.any(1)).flatten()
    assert torch.equal(rows, torch.arange(0, 100, int(rows[1] - rows[0])))  # every s-th row
    assert bool(background_grid(background, background, 10**9).all())  # fewer than asked: all
    with pytest.raises(ValueError, match='background_points must be >= 1'):
        background_grid(background, background, 0)


def test_a_background_subsample_recovers_the_same_motions(scene):
    counts = pixel_counts(scene)
    assert counts[0] > 8 * 2000
    full = motion_errors(solve_pair(scene, SolverConfig()), scene)
    sub_solution = solve_pair(scene, SolverConfig(background_points=2000))
    sub = motion_errors(sub_solution, scene)
    assert sub_solution.statuses[0].points < counts[0] / 4  # the background really was subsampled
    for inst in [i for i in sub_solution.instance_ids if counts[i] >= 500]:
        assert sub[inst][0] < 0.01 and sub[inst][1] < 1e-3, (inst, sub[inst], full[inst])


@pytest.mark.parametrize('kernel', ['eager', 'fused'])
def test_noise_and_gross_outliers(kernel):
    """1 px flow noise, 0.5 px disparity noise, 30 % gross outliers; cars >= 2000 px at 10-30 m."""
    pair = make_pair(width=1242, height=375, seed=1, n_cars=4, car_distance=(10.0, 30.0))
    config = SolverConfig()
    sol = solve_pair(pair, replace(config, gauss_newton=replace(config.gauss_newton, kernel=kernel)), dtype=torch.float32, seed=3, flow_sigma=1.0, disparity_sigma=0.5,
                     outlier_fraction=0.3)
    counts = pixel_counts(pair)
    errors = motion_errors(sol, pair)
    cars = [i for i in sol.instance_ids if i != 0 and counts[i] >= 2000]
    assert len(cars) >= 2
    for inst in cars:
        t_err, r_err = errors[inst]
        assert t_err < 0.05 and math.degrees(r_err) < 0.5, (inst, errors[inst])
    t_err, r_err = errors[0]
    assert t_err < 0.02 and math.degrees(r_err) < 0.1, errors[0]


def test_parked_cars_move_with_the_background_and_moving_cars_keep_their_own_motion(scene):
    sol = solve_pair(scene, SolverConfig(), flow_sigma=0.3, disparity_sigma=0.2, seed=5)
    counts = pixel_counts(scene)
    bg = sol.motions[sol.index_of(0)]
    parked = [i for i in scene.parked_ids if counts.get(i, 0) >= 500]
    moving = [i for i in sol.instance_ids if i != 0 and i not in scene.parked_ids and counts[i] >= 500]
    assert parked and moving
    for inst in parked:
        status = sol.statuses[sol.index_of(inst)]
        assert status.ok and status.reason == 'static', status
        assert torch.equal(sol.motions[sol.index_of(inst)], bg)
    errors = motion_errors(sol, scene)
    for inst in moving:
        status = sol.statuses[sol.index_of(inst)]
        assert status.ok and status.reason == 'ok', status
        assert errors[inst][0] < 0.05, (inst, errors[inst])


@pytest.mark.parametrize('counts', [_pixel_counts, _pixel_counts_numpy, _pixel_counts_torch])
def test_pixel_counts_count_each_wanted_id_where_the_mask_holds(counts):
    gen = torch.Generator().manual_seed(3)
    ids = torch.randint(-2, 6, (40, 50), generator=gen)
    ids[0, :9], ids[1, :9] = 100, -100  # outside the wanted ids' range both ways
    where = torch.rand(40, 50, generator=gen) > 0.3
    wanted = [0, 3, 5, 7, -2, -5]  # 7 and -5 are nowhere
    want = {i: int(((ids == i) & where).sum()) for i in wanted}
    assert counts(ids, wanted, where) == want
    assert want[3] > 0 and want[-2] > 0
    assert counts(ids, wanted, torch.zeros_like(where)) == dict.fromkeys(wanted, 0)
    if counts is _pixel_counts:  # the compiled kernel's counts (the last a bin for the others)
        from drisf_ros.core import fused

        got = fused.id_counts(ids, where, -5, 13)
        assert got == [int(((ids == i) & where).sum()) for i in range(-5, 8)]
