"""SceneFlowPipeline's ego prior: a pair that skipped sets starts its flow search from a
constant-velocity prediction (core.motion_prior), with or without overlap alike. The sparse ego
motion, which takes the prediction's place where it succeeds, is off here
(test_pipeline_sparse_ego.py tests it)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drisf_ros.core.motion_prior import SolvedEgo, extrapolate
from drisf_ros.core.sparse_ego import SparseEgoConfig
from drisf_ros.pipeline import PipelineConfig, SceneFlowPipeline
from drisf_ros.synthetic import make_sequence


def _pipe(**kw) -> SceneFlowPipeline:
    return SceneFlowPipeline(PipelineConfig(stereo='sgbm', flow='dis', instances='none', device='cpu', cue_worker='thread',
                                            sparse_ego=SparseEgoConfig(enabled=False), **kw))


@pytest.fixture(scope='module')
def frames():
    seq = make_sequence(9, width=160, height=64, seed=3, n_cars=1, n_parked=0, ego_speed=6.0).frames
    return [replace(f, sequence=k) for k, f in enumerate(seq)]


def test_the_prior_is_the_pair_before_the_previous_ones_motion_extrapolated(frames):
    f0, f2, f4, f6 = frames[0], frames[2], frames[4], frames[6]
    pipe = _pipe()
    assert pipe.ego_prior(f0, f2) is None  # nothing solved yet
    first = pipe.step(f0, f2)
    second = pipe.step(f2, f4)
    assert not first.cues.flow_seeded and not second.cues.flow_seeded  # (f0, f2) ends at f2, not before it
    assert first.ego.ok
    want = extrapolate(SolvedEgo(f0.stamp, f2.stamp, first.ego.motion), f6.stamp - f4.stamp)
    np.testing.assert_allclose(pipe.ego_prior(f4, f6), want, atol=1e-12)
    third = pipe.step(f4, f6)
    assert third.cues.flow_seeded and 'flow_prior' in third.cues.timings_ms
    # No skipped set, unknown set numbers, or the option off: no prior.
    assert pipe.ego_prior(f6, frames[7]) is None
    assert pipe.ego_prior(replace(f6, sequence=None), frames[8]) is None
    off = _pipe(motion_prior=False)
    for a, b in ((f0, f2), (f2, f4)):
        off.step(a, b)
    assert off.ego_prior(f4, f6) is None and not off.step(f4, f6).cues.flow_seeded
    pipe.reset()
    assert pipe.ego_prior(f4, f6) is None


def test_overlap_and_one_pair_at_a_time_seed_alike(frames):
    pairs = [(frames[k], frames[k + 2]) for k in (0, 2, 4, 6)]
    overlapped, sequential = _pipe(), _pipe()
    try:
        got = []
        for i, (a, b) in enumerate(pairs):
            nxt = pairs[i + 1][1] if i + 1 < len(pairs) else None
            got.append(overlapped.step(a, b, next_frame=nxt))
        want = [sequential.step(a, b) for a, b in pairs]
    finally:
        overlapped.close()
    assert [g.cues.flow_seeded for g in got] == [w.cues.flow_seeded for w in want] == [False, False, True, True]
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g.cues.flow, w.cues.flow)
        np.testing.assert_array_equal(g.flow_rigid, w.flow_rigid)


def test_a_seed_that_leads_the_solve_astray_gives_way_to_the_plain_search(frames, monkeypatch):
    f0, f2 = frames[0], frames[2]
    pipe, plain = _pipe(), _pipe(motion_prior=False)
    monkeypatch.setattr(pipe, 'ego_prior', lambda *a, **k: np.eye(4))
    real = pipe.solve_scene

    def rejecting_seeded(camera, cues):
        # The ego check rejects the solve of a seeded flow (as a seed from a poor motion can make it).
        scene = real(camera, cues)
        if cues.flow_seeded:
            statuses = list(scene.solution.statuses)
            statuses[0] = replace(statuses[0], ok=False, converged=False, reason='ego_inconsistent')
            scene = replace(scene, solution=replace(scene.solution, statuses=statuses))
        return scene

    monkeypatch.setattr(pipe, 'solve_scene', rejecting_seeded)
    got = pipe.step(f0, f2)
    want = plain.step(f0, f2)
    assert 'unseeded_retry' in got.timings_ms and not got.cues.flow_seeded and got.ego.ok
    np.testing.assert_array_equal(got.cues.flow, want.cues.flow)  # the seeded search left no trace
    np.testing.assert_array_equal(got.flow_rigid, want.flow_rigid)
