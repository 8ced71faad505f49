"""ransac.with_unturned_objects: each object also tests the hypothesis that it does not turn in
the world, which rescues a small far object whose minimal samples confuse a turn with a shift."""

from __future__ import annotations

import numpy as np
import torch

from drisf_ros.core.geometry import rotation_angle, se3_exp
from drisf_ros.core.ransac import RansacConfig, RansacResult, ransac, with_unturned_objects
from drisf_ros.core.solver import SolverConfig, solve_frame
from drisf_ros.synthetic import make_pair

from solver_scenes import cues_from_pair, motion_errors, object_centroid


def _moving_car(pair) -> int:
    moved = {i: float(np.linalg.norm((m - pair.instance_motions[0])[:3, 3]))
             for i, m in pair.instance_motions.items() if i != 0}
    return max(moved, key=moved.get)


def _ransac(pair, **config):
    problem = solve_frame(config=SolverConfig(), **cues_from_pair(pair, flow_sigma=0.3)).problem
    cfg = RansacConfig(**config)
    return problem, cfg, ransac(problem, problem.rigid_valid, cfg)


def test_a_winner_turned_by_thirty_degrees_loses_to_the_unturned_hypothesis():
    pair = make_pair(width=320, height=128, seed=5, n_cars=2, car_yaw_rate=0.0)
    car = _moving_car(pair)
    problem, cfg, rs = _ransac(pair)
    index = int(torch.nonzero(problem.instance_ids == car)[0, 0])
    truth = torch.as_tensor(pair.instance_motions[car])
    # The true motion turned 30 degrees about the vertical through the car's centroid: its centre
    # lands where it should, its sides do not.
    centre = torch.as_tensor(object_centroid(pair, car))
    about = torch.eye(4, dtype=torch.float64)
    about[:3, 3] = centre
    turn = about @ se3_exp(torch.tensor([0.0, 0.0, 0.0, 0.0, np.radians(30.0), 0.0], dtype=torch.float64)) @ torch.linalg.inv(about)
    wrong_motion = truth @ turn
    wrong = RansacResult(rs.rotation.clone(), rs.translation.clone(), rs.inliers.clone(), rs.inlier_count.clone(),
                         rs.cost.clone(), rs.ok.clone())
    wrong.rotation[index], wrong.translation[index] = wrong_motion[:3, :3], wrong_motion[:3, 3]
    wrong.cost[index] = 0.9  # whatever it scored, the unturned hypothesis scores far less here

    out = with_unturned_objects(problem, problem.rigid_valid, wrong, cfg)
    torch.testing.assert_close(out.rotation[index], rs.rotation[int(torch.nonzero(problem.instance_ids == 0)[0, 0])])
    start = torch.eye(4, dtype=torch.float64)
    start[:3, :3], start[:3, 3] = out.rotation[index], out.translation[index]
    centre_h = torch.cat([centre, torch.ones(1, dtype=torch.float64)])
    assert float((start @ centre_h - truth @ centre_h)[:3].norm()) < 0.05
    assert float(out.cost[index]) < 0.5 and bool(out.ok[index])
    assert int(out.inlier_count[index]) > 0.9 * int(rs.inlier_count[index])
    bg = int(torch.nonzero(problem.instance_ids == 0)[0, 0])  # the background is never challenged
    torch.testing.assert_close(out.translation[bg], wrong.translation[bg])


def test_a_car_that_turns_keeps_its_own_winner_and_its_turn():
    # Yaw rates up to 3 rad/s; this seed's moving car turns 15 degrees between the frames.
    pair = make_pair(width=320, height=128, seed=4, n_cars=2, car_yaw_rate=3.0)
    car = _moving_car(pair)
    problem, cfg, rs = _ransac(pair)
    index = int(torch.nonzero(problem.instance_ids == car)[0, 0])
    own = float(rotation_angle(torch.as_tensor(pair.instance_motions[car] @ np.linalg.inv(pair.instance_motions[0]))))
    assert np.degrees(own) > 10.0, np.degrees(own)
    out = with_unturned_objects(problem, problem.rigid_valid, rs, cfg)
    torch.testing.assert_close(out.rotation[index], rs.rotation[index])
    errors = {}
    for unturned in (True, False):
        config = SolverConfig(ransac=RansacConfig(unturned_objects=unturned))
        errors[unturned] = motion_errors(solve_frame(config=config, **cues_from_pair(pair, flow_sigma=0.3)), pair)[car]
    assert errors[True] == errors[False]
    assert np.degrees(errors[True][1]) < 2.0, errors  # of its 15 degree turn


def test_no_background_winner_no_hypothesis():
    pair = make_pair(width=320, height=128, seed=5, n_cars=2)
    problem, cfg, rs = _ransac(pair)
    bg = int(torch.nonzero(problem.instance_ids == 0)[0, 0])
    failed = RansacResult(rs.rotation, rs.translation, rs.inliers, rs.inlier_count, rs.cost, rs.ok.clone())
    failed.ok[bg] = False
    assert with_unturned_objects(problem, problem.rigid_valid, failed, cfg) is failed


def test_a_re_solve_without_the_background_tests_the_hypothesis_under_the_rotation_it_is_given():
    # A re-solve (objects whose masks changed) has no background in its problem: the solved
    # background's rotation comes from the caller, and the turned winner loses to it as above.
    pair = make_pair(width=320, height=128, seed=5, n_cars=2, car_yaw_rate=0.0)
    car = _moving_car(pair)
    cues = cues_from_pair(pair, flow_sigma=0.3)
    full = solve_frame(config=SolverConfig(), **cues)
    background_rotation = full.motions[full.index_of(0)][:3, :3]
    problem = solve_frame(config=SolverConfig(), instance_ids=[car], **cues).problem
    assert problem.instance_ids.tolist() == [car]
    cfg = RansacConfig()
    rs = ransac(problem, problem.rigid_valid, cfg)
    turn = se3_exp(torch.tensor([0.0, 0.0, 0.0, 0.0, np.radians(30.0), 0.0], dtype=torch.float64))
    wrong = RansacResult(rs.rotation.clone(), rs.translation.clone(), rs.inliers.clone(), rs.inlier_count.clone(),
                         torch.full_like(rs.cost, 0.9), rs.ok.clone())
    wrong.rotation[0] = turn[:3, :3].to(wrong.rotation.dtype) @ wrong.rotation[0]

    assert with_unturned_objects(problem, problem.rigid_valid, wrong, cfg) is wrong  # no background, no rotation
    out = with_unturned_objects(problem, problem.rigid_valid, wrong, cfg, rotation=background_rotation)
    torch.testing.assert_close(out.rotation[0], background_rotation.to(out.rotation.dtype))
    assert float(out.cost[0]) < 0.5 and bool(out.ok[0])
    truth = torch.as_tensor(pair.instance_motions[car])
    centre_h = torch.cat([torch.as_tensor(object_centroid(pair, car)), torch.ones(1, dtype=torch.float64)])
    start = torch.eye(4, dtype=torch.float64)
    start[:3, :3], start[:3, 3] = out.rotation[0], out.translation[0]
    assert float((start @ centre_h - truth @ centre_h)[:3].norm()) < 0.05


def test_the_three_term_sum_is_torchs_own_sum_to_the_bit():
    # The scoring sums (K, C, 3) products by slices for speed; it must stay torch's sum(-1) exactly,
    # signed zeros, infinities and NaN included, so a start scores as it always did.
    from drisf_ros.core.ransac import _sum3

    g = torch.Generator().manual_seed(3)
    for shape in [(1, 1, 3), (2, 5, 3), (3, 1000, 3), (1, 4097, 3)]:
        scale = torch.logspace(-30, 30, shape[1], dtype=torch.float64)[None, :, None]
        x = torch.randn(shape, dtype=torch.float64, generator=g) * scale
        x.view(-1)[::7] = -0.0
        x[:, 0] = -0.0  # a whole row of negative zeros: torch's sum is +0
        x.view(-1)[5::41] = float('inf')
        x.view(-1)[9::53] = float('nan')
        x.view(-1)[11::59] = -float('inf')
        ref, got = x.sum(-1), _sum3(x)
        assert torch.equal(ref.nan_to_num(123.0), got.nan_to_num(123.0))
        assert torch.equal(ref.isnan(), got.isnan())
        assert torch.equal(torch.signbit(ref), torch.signbit(got))
        # A different order of the same three terms is caught by this data.
        other = x[..., 0] + (x[..., 1] + x[..., 2])
        if shape[1] >= 1000:
            assert not torch.equal(ref.nan_to_num(123.0), other.nan_to_num(123.0))
