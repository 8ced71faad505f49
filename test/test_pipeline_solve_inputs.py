"""The solve's inputs from the pair (occlusion mask, smoothed D1, the road) and its first instance
map (smoothed D0) come with the cues on a CPU pipeline, and a solve from them equals the solve that
computes them itself."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from drisf_ros.core.assign import road_pixels
from drisf_ros.core.solver import pair_masks, smoothed_disparity0
from drisf_ros.pipeline import PipelineConfig, SceneFlowPipeline
from drisf_ros.synthetic import make_sequence


def test_cues_carry_the_pair_masks_and_the_solve_is_the_same_with_or_without_them() -> None:
    f0, f1 = make_sequence(2, width=192, height=80, seed=4, n_cars=1, n_parked=1, ego_speed=5.0).frames
    pipe = SceneFlowPipeline(PipelineConfig(stereo='sgbm', flow='dis', instances='proposals', device='cpu', cue_worker='thread'))
    try:
        cues = pipe.compute_cues(f0, f1)
        assert cues.occluded is not None and cues.smoothed_disparity1 is not None
        assert 'solve_inputs' in cues.timings_ms
        want_occluded, want_smoothed = pair_masks(torch.as_tensor(cues.disparity0), torch.as_tensor(cues.disparity1),
                                                  torch.as_tensor(cues.valid1), torch.as_tensor(cues.flow), pipe.config.solver)
        np.testing.assert_array_equal(cues.occluded, want_occluded.numpy())
        np.testing.assert_array_equal(cues.smoothed_disparity1, want_smoothed.numpy())
        assert cues.occluded.any()  # a moving car hides some of the road: the mask is not trivially empty
        want_smoothed0 = smoothed_disparity0(torch.as_tensor(cues.disparity0), torch.as_tensor(cues.valid0),
                                             torch.as_tensor(cues.instances), pipe.config.solver)
        np.testing.assert_array_equal(cues.smoothed_disparity0, want_smoothed0.numpy())
        assert not np.array_equal(cues.smoothed_disparity0, cues.disparity0)  # it smooths something
        np.testing.assert_array_equal(cues.road, road_pixels(f0.camera, cues.disparity0, cues.valid0, pipe.config.assign))
        assert 0.05 < cues.road.mean() < 0.95  # the road, not everything or nothing

        given = pipe.solve_scene(f0.camera, cues)
        computed = pipe.solve_scene(f0.camera, replace(cues, occluded=None, smoothed_disparity1=None, smoothed_disparity0=None,
                                                               road=None))
        for a, b in zip(given.solution.motions, computed.solution.motions):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        torch.testing.assert_close(given.dense.flow_rigid, computed.dense.flow_rigid, rtol=0, atol=0, equal_nan=True)
        # ... and the solve does use the given masks: the left half occluded moves the background's motion.
        half = cues.occluded.copy()
        half[:, : half.shape[1] // 2] = True
        other = pipe.solve_scene(f0.camera, replace(cues, occluded=half))
        assert not torch.equal(other.solution.motions[0], given.solution.motions[0])
        # ... and the given smoothed D0: another one moves it too.
        shifted = pipe.solve_scene(f0.camera, replace(cues, smoothed_disparity0=cues.smoothed_disparity0 * 1.05))
        assert not torch.equal(shifted.solution.motions[0], given.solution.motions[0])
    finally:
        pipe.close()
