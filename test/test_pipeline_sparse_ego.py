"""SceneFlowPipeline and the sparse ego motion (core.sparse_ego): a pair that skipped sets
measures it from SIFT matches and the t0 depth; the flow search and the background's solve start
from it, and where the dense solve fails it is the pair's ego motion."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from drisf_ros import options
from drisf_ros.core import scene
from drisf_ros.core.compose import systematic_covariance
from drisf_ros.core.motion_prior import static_flow
from drisf_ros.core.scene import EgoAgreement
from drisf_ros.core.sparse_ego import SPARSE_EGO, SparseEgoConfig
from drisf_ros.cues.base import CueError
from drisf_ros.eval import odometry
from drisf_ros.eval.metrics import rigid_motion_errors
from drisf_ros.paths import shared_data
from drisf_ros.pipeline import PipelineConfig, SceneFlowPipeline, skips_sets
from drisf_ros.synthetic import make_sequence


def _pipe(**kw) -> SceneFlowPipeline:
    return SceneFlowPipeline(PipelineConfig(stereo='sgbm', flow='dis', instances='none', device='cpu', cue_worker='thread', **kw))


@pytest.fixture(scope='module')
def sequence():
    seq = make_sequence(6, width=320, height=128, seed=3, n_cars=1, n_parked=0, ego_speed=6.0)
    return seq, [replace(f, sequence=k) for k, f in enumerate(seq.frames)]


def _truth(seq, a: int, b: int) -> np.ndarray:
    """The ego motion from set a to set b (pose of cam_b in cam_a)."""
    return np.linalg.inv(np.asarray(seq.poses[a], np.float64)) @ np.asarray(seq.poses[b], np.float64)


def test_a_pair_that_skipped_sets_starts_from_its_measured_motion(sequence):
    seq, frames = sequence
    result = _pipe().step(frames[0], frames[4])
    sparse = result.cues.sparse_ego
    assert sparse is not None and sparse.ok and sparse.inliers >= 100
    t_err, r_err = rigid_motion_errors(np.linalg.inv(sparse.motion), _truth(seq, 0, 4))
    assert t_err < 0.05 and r_err < 0.1, (t_err, r_err)  # of a 2.4 m motion
    assert result.cues.flow_seeded and 'sparse_ego' in result.timings_ms
    # The dense solve started from it and confirmed it.
    assert result.ego.ok and result.ego.status.reason == 'ok'
    t_err, r_err = rigid_motion_errors(np.asarray(result.ego.motion), _truth(seq, 0, 4))
    assert t_err < 0.05 and r_err < 0.1, (t_err, r_err)


def test_consecutive_sets_and_the_option_off_measure_nothing(sequence):
    _, frames = sequence
    assert skips_sets(frames[0], frames[2]) and not skips_sets(frames[0], frames[1])
    assert not skips_sets(replace(frames[0], sequence=None), frames[3])
    assert _pipe().step(frames[0], frames[1]).cues.sparse_ego is None
    off = _pipe(sparse_ego=SparseEgoConfig(enabled=False)).step(frames[0], frames[4])
    assert off.cues.sparse_ego is None and 'sparse_ego' not in off.timings_ms


def test_the_instance_provider_is_given_the_measured_static_motion(sequence):
    """The proposals take the static world's motion from the sparse solve (InstanceContext.
    static_motion) instead of a RANSAC over a dense flow that is mostly wrong at such spans;
    consecutive sets give them none."""
    _, frames = sequence
    seen = []
    pipe = _pipe()
    real = pipe.instance_provider.instances
    pipe.instance_provider.instances = lambda context: seen.append(context.static_motion) or real(context)
    skipped = pipe.step(frames[0], frames[4])
    assert skipped.cues.sparse_ego is not None and skipped.cues.sparse_ego.ok
    np.testing.assert_array_equal(seen[-1], skipped.cues.sparse_ego.motion)
    pipe.reset()
    pipe.step(frames[0], frames[1])
    assert seen[-1] is None


def test_where_the_dense_solve_fails_the_sparse_motion_is_the_ego_motion(sequence, monkeypatch):
    _, frames = sequence
    pipe = _pipe()
    # The ego check rejects the background's solve (as it does over spans too large for its photometry).
    monkeypatch.setattr(scene, 'ego_agreement', lambda *a, **k: EgoAgreement(0.5, 0.5, 10_000))
    solves = []
    real = pipe.solve_scene
    monkeypatch.setattr(pipe, 'solve_scene', lambda camera, cues: solves.append(1) or real(camera, cues))
    result = pipe.step(frames[0], frames[4])
    sparse = result.cues.sparse_ego
    assert len(solves) == 1  # no unseeded retry: the motion was measured
    assert result.ego.ok and result.ego.status.reason == SPARSE_EGO
    assert (result.ego.status.points, result.ego.status.inliers) == (sparse.matches, sparse.inliers)
    np.testing.assert_allclose(result.ego.motion, np.linalg.inv(sparse.motion), atol=1e-5)
    # Its covariance, with the systematic term every published ego motion carries.
    systematic = systematic_covariance(torch.as_tensor(sparse.motion), *pipe.config.ego_systematic).numpy()
    np.testing.assert_allclose(result.ego.covariance, sparse.covariance + systematic, rtol=1e-5)
    dt = frames[4].stamp - frames[0].stamp
    np.testing.assert_allclose(result.ego.linear, -sparse.motion[:3, 3] / dt, rtol=1e-5)
    # The background's dense outputs are composed with that motion (not left unknown).
    background = (result.instances == 0) & np.isfinite(result.disparity0)
    assert np.isfinite(result.flow_rigid[background]).all(-1).mean() > 0.95
    want = static_flow(result.camera, np.nan_to_num(result.disparity0), background, sparse.motion)
    np.testing.assert_allclose(result.flow_rigid[background], want[background], atol=0.05)
    # The next pair's prior comes from it (the motion was not lost).
    np.testing.assert_allclose(pipe._solved[-1].motion, np.linalg.inv(sparse.motion), atol=1e-5)


def test_a_failed_sparse_solve_leaves_the_pair_to_the_dense_one(sequence):
    _, frames = sequence
    pipe = _pipe(sparse_ego=SparseEgoConfig(min_inliers=10_000))  # no motion can have that support
    result = pipe.step(frames[0], frames[4])
    assert result.cues.sparse_ego is not None and not result.cues.sparse_ego.ok
    assert result.cues.sparse_ego.reason == 'too_few_matches'
    assert not result.cues.flow_seeded  # nothing solved before: no prediction either
    assert result.ego.ok and result.ego.status.reason == 'ok'


def test_a_pair_whose_sparse_motion_failed_gets_the_stricter_ego_check(sequence, monkeypatch):
    """Where the sparse matches found no motion the views share little: the dense motion must
    explain the images clearly better (EgoCheck.for_unmatched); a measured pair and consecutive
    sets keep the usual ratio. A motion at 0.7 of the still residual passes one, not the other."""
    import drisf_ros.pipeline as pipeline_module

    _, frames = sequence
    ratios = []
    real = pipeline_module.solve_scene
    monkeypatch.setattr(pipeline_module, 'solve_scene',
                        lambda *a, ego_check, **k: ratios.append(ego_check.still_ratio) or real(*a, ego_check=ego_check, **k))
    failed = _pipe(sparse_ego=SparseEgoConfig(min_inliers=10_000)).step(frames[0], frames[4])
    assert not failed.cues.sparse_ego.ok and ratios == [0.6]
    measured = _pipe().step(frames[0], frames[4])
    assert measured.cues.sparse_ego.ok and ratios[1:] == [0.75]
    _pipe().step(frames[0], frames[1])
    assert ratios[2:] == [0.75]
    borderline = EgoAgreement(residual=0.07, still_residual=0.1, pixels=10_000)
    check = scene.EgoCheck()
    assert borderline.consistent(check) and not borderline.consistent(check.for_unmatched())


def test_the_unseeded_retry_of_a_pair_whose_sparse_motion_failed_keeps_the_stricter_check(sequence, monkeypatch):
    """A pair that skipped sets, whose sparse matches found no motion and whose seeded solve
    failed, is searched and solved again from zero; that solve must face the same stricter ego
    check. (It did not: under a 30 Hz live input a pair 31 frames apart on s1 came out of the
    retry 29 m and 87 deg off, at 0.71 of the still residual.)"""
    import drisf_ros.pipeline as pipeline_module

    _, frames = sequence
    pipe = _pipe(sparse_ego=SparseEgoConfig(min_inliers=10_000))  # every sparse solve fails
    pipe.step(frames[0], frames[1])
    pipe.step(frames[1], frames[2])  # the prediction for the next pair comes from these
    ratios = []
    real = pipeline_module.solve_scene
    monkeypatch.setattr(pipeline_module, 'solve_scene',
                        lambda *a, ego_check, **k: ratios.append(ego_check.still_ratio) or real(*a, ego_check=ego_check, **k))
    # Every solve explains the images at 0.7 of the still residual: enough for the usual check, not the stricter one.
    monkeypatch.setattr(scene, 'ego_agreement', lambda *a, **k: EgoAgreement(0.07, 0.1, 10_000))
    result = pipe.step(frames[2], frames[5])
    assert not result.cues.sparse_ego.ok and 'unseeded_retry' in result.timings_ms
    assert not result.cues.flow_seeded  # the retry's plain search
    assert ratios == [0.6, 0.6]
    assert not result.ego.ok and result.ego.status.reason == scene.EGO_INCONSISTENT


def test_a_matcher_that_fails_costs_the_pair_only_its_sparse_motion(sequence, monkeypatch):
    """At half scale, then again at full scale (the fast profile's fallback), the matcher fails."""
    _, frames = sequence
    pipe = _pipe(sparse_ego=SparseEgoConfig(feature_scale=0.5))

    calls = []

    def broken(frame0, frame1, scale=1.0):
        calls.append(scale)
        raise CueError('sift feature detection failed on a 320x128 image: (test)')

    monkeypatch.setattr(pipe, '_sparse_matches', broken)
    result = pipe.step(frames[0], frames[4])
    assert result.cues.sparse_ego is not None and result.cues.sparse_ego.reason == 'too_few_matches'
    assert result.ego.ok and result.ego.status.reason == 'ok'  # the dense solve alone
    assert calls == [0.5, 1.0]


S1 = shared_data() / 'kitti_odometry' / 'sequences' / 's1'


@pytest.mark.skipif(not (S1 / 'poses.txt').is_file(), reason=f'shared odometry sequence not found at {S1}')
def test_twenty_three_frames_apart_guided_matches_give_the_motion_the_plain_ones_cannot():
    """Frames 0 and 23 of the shared sequence, 27 m apart: the mutual ratio-test matches leave 18
    inliers either way, under the 20 needed. A rough motion from them guides the matching, and the
    motion solved on the guided matches is within 1 m and 1.5 deg of the poses (of a 27 m motion;
    a wrong one is metres off); with guidance off the pair has no sparse motion."""
    seq = odometry.load_sequence(S1)
    f0, f1 = replace(seq.frame(0), sequence=0), replace(seq.frame(23), sequence=23)
    config = replace(options.pipeline_config(options.resolve({'profile': 'fast'})), cue_worker='thread')
    sparse = SceneFlowPipeline(config).compute_cues(f0, f1).sparse_ego
    assert sparse is not None and sparse.ok and sparse.guided and sparse.inliers >= 20, sparse
    truth = np.linalg.inv(seq.poses[0]) @ seq.poses[23]
    t_err, r_err = rigid_motion_errors(np.linalg.inv(sparse.motion), truth)
    assert np.linalg.norm(truth[:3, 3]) > 25 and t_err < 1.0 and r_err < 1.5, (t_err, r_err)
    unguided = replace(config, sparse_ego=replace(config.sparse_ego, guided_radius_px=0.0))
    plain = SceneFlowPipeline(unguided).compute_cues(f0, f1).sparse_ego
    assert plain is not None and not plain.ok and not plain.guided and plain.inliers < 20


@pytest.mark.skipif(not (S1 / 'poses.txt').is_file(), reason=f'shared odometry sequence not found at {S1}')
def test_where_the_matches_give_no_rough_motion_the_ego_prior_guides_the_matching():
    """Frames 2 and 26 (29 m), with no rough motion from the matches allowed (it would need 1000
    inliers): the constant-velocity prediction (here the true motion 5 % long) guides the
    matching instead; without a prediction the pair has no sparse motion."""
    seq = odometry.load_sequence(S1)
    f0, f1 = replace(seq.frame(2), sequence=2), replace(seq.frame(26), sequence=26)
    config = replace(options.pipeline_config(options.resolve({'profile': 'fast'})), cue_worker='thread')
    config = replace(config, sparse_ego=replace(config.sparse_ego, hypothesis_min_inliers=1000))
    truth = np.linalg.inv(seq.poses[2]) @ seq.poses[26]
    prior = truth.copy()
    prior[:3, 3] *= 1.05
    pipe = SceneFlowPipeline(config)
    assert not pipe.compute_cues(f0, f1).sparse_ego.ok
    sparse = pipe.compute_cues(f0, f1, prior).sparse_ego
    assert sparse.ok and sparse.guided, sparse
    t_err, r_err = rigid_motion_errors(np.linalg.inv(sparse.motion), truth)
    assert t_err < 1.0 and r_err < 1.5, (t_err, r_err)


@pytest.mark.skipif(not (S1 / 'poses.txt').is_file(), reason=f'shared odometry sequence not found at {S1}')
def test_a_prediction_the_wrong_way_does_not_confirm_itself():
    """Frames 0 and 36 (43 m) guided only by a prediction 43 m the wrong way (the pair before it,
    36 -> 0, as a ping-pong playback turns): no motion comes of it, or the right one. (Taking
    any keypoint near a predicted place as a candidate, 23 strangers there gave one 55 m off.)"""
    seq = odometry.load_sequence(S1)
    f0, f1 = replace(seq.frame(0), sequence=0), replace(seq.frame(36), sequence=36)
    config = replace(options.pipeline_config(options.resolve({'profile': 'fast'})), cue_worker='thread')
    wrong_way = np.linalg.inv(seq.poses[36]) @ seq.poses[0]
    sparse = SceneFlowPipeline(config).compute_cues(f0, f1, wrong_way).sparse_ego
    truth = np.linalg.inv(seq.poses[0]) @ seq.poses[36]
    assert not sparse.ok or rigid_motion_errors(np.linalg.inv(sparse.motion), truth)[0] < 1.5, sparse
