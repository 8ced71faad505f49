"""SceneFlowPipeline.step's next_frame: the next pair's cues computed while this one solves."""

from __future__ import annotations

import numpy as np
import pytest

from drisf_ros.pipeline import PipelineConfig, SceneFlowPipeline
from drisf_ros.synthetic import make_sequence

def _pipe() -> SceneFlowPipeline:
    return SceneFlowPipeline(PipelineConfig(stereo='sgbm', flow='dis', instances='none', device='cpu'))

@pytest.fixture(scope='module')
def frames():
    return make_sequence(4, width=160, height=64, seed=1, n_cars=1, n_parked=0, ego_speed=4.0).frames

def test_prefetched_cues_are_used_only_for_their_own_pair(frames):
    f0, f1, f2, f3 = frames
    pipe, fresh = _pipe(), _pipe()
    pipe.step(f0, f1, next_frame=f2)  # starts the cues of (f1, f2)
    hit = pipe.step(f1, f2, next_frame=f3)  # takes them; starts (f2, f3)
    np.testing.assert_array_equal(hit.flow_rigid, fresh.step(f1, f2).flow_rigid)
    # t0 kept (as after a failed ego solve): the pair (f1, f3) is not the prefetched (f2, f3).
    miss = pipe.step(f1, f3)
    fresh.reset()
    np.testing.assert_array_equal(miss.flow_rigid, fresh.step(f1, f3).flow_rigid)
    np.testing.assert_array_equal(miss.cues.flow, fresh.step(f1, f3).cues.flow)
    assert pipe._prefetched is None

def test_reset_waits_for_a_prefetch_and_drops_it(frames):
    f0, f1, f2, _ = frames
    pipe = _pipe()
    pipe.step(f0, f1, next_frame=f2)
    pipe.reset()
    assert pipe._prefetched is None and pipe._stereo_cache is None


def test_next_frame_may_be_asked_for_once_the_cues_are_done(frames):
    f0, f1, f2, _ = frames
    pipe = _pipe()
    asked = []

    def newest():
        asked.append(pipe._prefetched)  # nothing prefetching yet: this pair's cues are done
        return f2

    pipe.step(f0, f1, next_frame=newest)
    assert asked == [None] and pipe._prefetched is not None and pipe._prefetched[1] is f2
    pipe.step(f1, f2, next_frame=lambda: None)
    assert pipe._prefetched is None
