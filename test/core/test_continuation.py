"""Continuation in the Charbonnier epsilon: the same final energy, reached instead of slid toward.

With alpha < 1/2 and eps = 1e-5 the IRLS weights of nearly exact pixels pin the photometric
background; on a real KITTI odometry pair three frames apart, 50 plain steps are still sliding.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drisf_ros.core.gauss_newton import GaussNewtonConfig, continuation_schedule
from drisf_ros.core.solver import SolverConfig
from drisf_ros.paths import shared_data


S1 = shared_data() / 'kitti_odometry' / 'sequences' / 's1'


def test_schedule_runs_down_to_the_paper_epsilon_and_is_off_for_timing_runs():
    assert continuation_schedule(GaussNewtonConfig(continuation=0.01)) == pytest.approx([1e-2, 1e-3, 1e-4])
    assert continuation_schedule(GaussNewtonConfig()) == []  # off by default
    assert continuation_schedule(GaussNewtonConfig(continuation=0.01, fixed_iterations=True)) == []
    assert continuation_schedule(GaussNewtonConfig(continuation=1e-5)) == []


@pytest.mark.skipif(not S1.is_dir(), reason=f'shared odometry sequence not found at {S1}')
def test_continuation_reaches_a_lower_energy_and_the_true_ego_motion_on_kitti():
    from drisf_ros.eval.odometry import load_sequence, read_image
    from drisf_ros.core.stereo_set import StereoFrame
    from drisf_ros.core.assign import AssignConfig
    from drisf_ros.pipeline import PipelineConfig, SceneFlowPipeline

    seq = load_sequence(S1)
    i, j = 0, 3
    f0 = StereoFrame(read_image(seq.left[i]), read_image(seq.right[i]), seq.camera, stamp=0.0)
    f1 = StereoFrame(read_image(seq.left[j]), read_image(seq.right[j]), seq.camera, stamp=0.3)
    truth = np.linalg.inv(seq.poses[j]) @ seq.poses[i]  # X_cam1 = truth X_cam0
    base = SolverConfig()
    results = {}
    cues = None
    for name, continuation in (('plain', None), ('continued', 0.01)):
        solver = replace(base, gauss_newton=replace(base.gauss_newton, continuation=continuation))
        # The solver's own behaviour on the proposals' masks: no mask refinement / re-solve.
        pipeline = SceneFlowPipeline(PipelineConfig(solver=solver, assign=AssignConfig(enabled=False)))
        cues = pipeline.compute_cues(f0, f1) if cues is None else cues
        sol, _ = pipeline.solve(seq.camera, cues)
        bg = sol.index_of(0)
        err = np.linalg.inv(truth) @ sol.motions[bg].double().numpy()
        results[name] = (float(np.linalg.norm(err[:3, 3])), sol.statuses[bg])
    (t_plain, plain), (t_cont, cont) = results['plain'], results['continued']
    assert cont.ok and cont.converged, cont
    assert cont.energy < plain.energy, (cont.energy, plain.energy)
    assert cont.iterations <= plain.iterations, (cont, plain)
    # The plain solve has not converged after 50 steps (it slides), so where it stops moves with
    # rounding: 10.6-13.4 cm across the eager/compiled energy and RANSAC kernels; continuation
    # converges to 6.35 cm with every combination.
    assert t_cont < 0.7 * t_plain and t_cont < 0.09, (t_cont, t_plain)
