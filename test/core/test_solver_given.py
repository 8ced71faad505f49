"""solve_frame(given=...): an instance starts from a motion measured another way (the sparse ego
motion) instead of its RANSAC winner (ransac.with_given_motions)."""

from __future__ import annotations

import numpy as np
import torch

from drisf_ros.core.geometry import se3_exp
from drisf_ros.core.solver import RANSAC_FAILED, SolverConfig, solve_frame
from drisf_ros.synthetic import make_pair

from solver_scenes import cues_from_pair, motion_errors


def test_the_background_starts_from_the_given_motion_and_the_others_from_ransac():
    pair = make_pair(width=320, height=128, seed=5, n_cars=2)
    cues = cues_from_pair(pair, flow_sigma=0.3)
    truth = torch.as_tensor(np.linalg.inv(pair.ego_motion))  # the background's point motion
    # A start 5 cm and 0.1 deg off, as a sparse solve gives.
    start = se3_exp(torch.tensor([0.05, 0.0, 0.0, 0.0, 0.0017, 0.0], dtype=torch.float64)) @ truth
    plain = solve_frame(config=SolverConfig(), **cues)
    given = solve_frame(config=SolverConfig(), given={0: start}, **cues)
    bg = given.index_of(0)
    torch.testing.assert_close(given.initial_motions[bg], start)
    assert given.statuses[bg].ok and given.statuses[bg].inliers > 0.9 * plain.statuses[bg].inliers
    for i in given.instance_ids:
        if i != 0:  # the cars' RANSAC ran as before
            torch.testing.assert_close(given.initial_motions[given.index_of(i)], plain.initial_motions[plain.index_of(i)])
    t_err, r_err = motion_errors(given, pair)[0]
    assert t_err < 0.01 and np.degrees(r_err) < 0.02, (t_err, np.degrees(r_err))


def test_a_given_motion_nothing_agrees_with_fails_as_ransac_would():
    pair = make_pair(width=320, height=128, seed=5, n_cars=2)
    cues = cues_from_pair(pair)
    # 3 m sideways: no background point is within its thresholds.
    wrong = se3_exp(torch.tensor([3.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)) @ torch.as_tensor(np.linalg.inv(pair.ego_motion))
    out = solve_frame(config=SolverConfig(), given={0: wrong}, **cues)
    status = out.statuses[out.index_of(0)]
    assert not status.ok and status.reason == RANSAC_FAILED and status.inliers < 10
