"""The ego covariance's systematic term (core.compose.systematic_covariance): errors that grow
with the step and that no residual shows, added where the pipeline publishes the ego motion."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from drisf_ros.core.compose import motion_outputs, systematic_covariance
from drisf_ros.core.solver import SolverConfig, solve_frame
from drisf_ros.pipeline import PipelineConfig, SceneFlowPipeline
from drisf_ros.synthetic import make_pair, make_sequence

from solver_scenes import cues_from_pair


def test_the_term_is_a_fraction_of_the_step_and_degrees_per_metre_of_it():
    motion = torch.eye(4, dtype=torch.float64)
    motion[:3, 3] = torch.tensor([0.0, 3.0, 4.0], dtype=torch.float64)  # a 5 m step
    cov = systematic_covariance(motion, 0.01, 0.02)
    np.testing.assert_allclose(np.sqrt(np.diag(cov.numpy())), [0.05] * 3 + [math.radians(0.1)] * 3, rtol=1e-12)
    assert torch.count_nonzero(cov - torch.diag(torch.diagonal(cov))) == 0
    assert torch.count_nonzero(systematic_covariance(torch.eye(4, dtype=torch.float64), 0.01, 0.02)) == 0  # standing still


def test_motion_outputs_add_it_to_the_ego_covariance_and_its_twist():
    pair = make_pair(width=320, height=96, seed=0, n_cars=1, car_distance=(8.0, 14.0))
    sol = solve_frame(config=SolverConfig(), **cues_from_pair(pair, flow_sigma=0.3, disparity_sigma=0.2, seed=1))
    plain, _ = motion_outputs(sol, 0.1)
    with_term, _ = motion_outputs(sol, 0.1, (0.01, 0.01))
    assert plain.ok and with_term.ok
    added = with_term.covariance - plain.covariance
    torch.testing.assert_close(added, systematic_covariance(sol.motions[sol.index_of(0)], 0.01, 0.01).to(added))
    torch.testing.assert_close(with_term.motion, plain.motion)
    # The twist's covariance follows over dt: 1 % of a ~1 m step in 0.1 s is ~0.1 m/s per axis.
    assert (torch.diagonal(with_term.twist_covariance)[:3] > torch.diagonal(plain.twist_covariance)[:3]).all()


@pytest.mark.parametrize('systematic', [(0.0, 0.0), (0.01, 0.01)])
def test_the_pipeline_publishes_it_as_configured(systematic):
    seq = make_sequence(2, width=160, height=64, seed=1, n_cars=0, n_parked=0, ego_speed=10.0)
    config = PipelineConfig(stereo='sgbm', flow='dis', instances='none', device='cpu', cue_worker='thread',
                            ego_systematic=systematic)
    result = SceneFlowPipeline(config).step(seq.frames[0], seq.frames[1])
    assert result.ego.ok
    step = float(np.linalg.norm(np.asarray(result.ego.motion)[:3, 3]))
    sd = np.sqrt(np.diag(np.asarray(result.ego.covariance)))
    if systematic == (0.0, 0.0):
        assert sd[0] < 0.01 * step  # the residuals' covariance alone is far tighter
    else:
        assert (sd[:3] >= 0.01 * step).all() and (sd[3:] >= math.radians(0.01) * step).all()

