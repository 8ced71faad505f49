"""The README's odometry figures on the shared KITTI odometry sequence, pinned near their measured
values: the first ten pairs of s1 at full resolution with the default profile and SGBM + DIS +
proposals (the full 50 pairs, drift per 10 m, are `drisf-eval odometry`; docs/results.md)."""

from __future__ import annotations

import json
import statistics

import pytest

from drisf_ros import options
from drisf_ros.eval import run
from drisf_ros.paths import shared_data

S1 = shared_data() / 'kitti_odometry' / 'sequences' / 's1'
# Measured at bb07efe (drisf-eval odometry S1 --stereo sgbm, first ten pairs of the full run).
PAIR_T_ERR_M, PAIR_R_ERR_DEG = 0.0141, 0.116


@pytest.mark.skipif(not (S1 / 'poses.txt').is_file(), reason=f'shared odometry sequence not found at {S1}')
def test_first_ten_pairs_of_s1_match_the_measured_ego_error(tmp_path):
    config = options.pipeline_config(options.resolve({'stereo': 'sgbm'}))
    drift = run.run_odometry(S1, tmp_path, config, n_frames=11, progress=False)
    pairs = json.loads((tmp_path / 'pairs.json').read_text())
    assert drift['failed_pairs'] == 0
    assert len(pairs) == 10 and all(p['ok'] for p in pairs)
    t_err = statistics.mean(p['t_err_m'] for p in pairs)
    r_err = statistics.mean(p['r_err_deg'] for p in pairs)
    assert t_err == pytest.approx(PAIR_T_ERR_M, abs=0.002), t_err
    assert r_err == pytest.approx(PAIR_R_ERR_DEG, abs=0.02), r_err
    # The covariance's calibration is measured and reported (docs/results.md has the figures).
    assert all(p['nees'] > 0 and len(p['z']) == 6 for p in pairs)
    assert drift['ego_nees_median'] == pytest.approx(statistics.median(p['nees'] for p in pairs))
    assert 'ego covariance: median NEES' in (tmp_path / 'report.md').read_text()


@pytest.mark.skipif(not (S1 / 'poses.txt').is_file(), reason=f'shared odometry sequence not found at {S1}')
def test_pairs_three_frames_apart_are_seeded_once_an_earlier_motion_is_known(tmp_path):
    """--stride 3 (a node three times slower than its camera): the first two pairs search from
    zero (no motion ended by the previous pair's t0), the later ones from the prediction; the
    prediction's pairs are more accurate than the same pairs searched from zero. (The sparse ego
    motion, which would take the prediction's place, is off: the next test has it.) Ten pairs:
    over the first five the two differ by less than one pair's noise (0.056 against 0.047 m on
    one of them); over these ten the searches from zero lose one pair by 0.38 m."""
    errors = {}
    for prior in (True, False):
        config = options.pipeline_config(options.resolve({'stereo': 'sgbm', 'motion_prior': prior, 'sparse_ego': False}))
        drift = run.run_odometry(S1, tmp_path / str(prior), config, n_frames=31, stride=3, progress=False)
        pairs = json.loads((tmp_path / str(prior) / 'pairs.json').read_text())
        assert drift['stride'] == 3 and drift['pairs'] == 10 and drift['failed_pairs'] == 0
        assert [p['frames'][0] for p in pairs] == [f'{3 * k:06d}.png' for k in range(10)]
        assert [p['flow_seeded'] for p in pairs] == ([False, False] + [True] * 8 if prior else [False] * 10)
        errors[prior] = [p['t_err_m'] for p in pairs]
    assert errors[True][:2] == errors[False][:2]
    assert statistics.mean(errors[True][2:]) < statistics.mean(errors[False][2:]), errors


@pytest.mark.skipif(not (S1 / 'poses.txt').is_file(), reason=f'shared odometry sequence not found at {S1}')
def test_pairs_ten_frames_apart_keep_their_motion_with_the_sparse_ego_motion(tmp_path):
    """--stride 10 (12 m a pair): the dense flow alone loses most of these pairs (the background
    settles near standing still and the ego check rejects it); measured from SIFT matches first,
    every pair gives its motion, within decimetres (docs/results.md has the figures)."""
    results = {}
    for sparse in (True, False):
        config = options.pipeline_config(options.resolve({'stereo': 'sgbm', 'sparse_ego': sparse}))
        drift = run.run_odometry(S1, tmp_path / str(sparse), config, n_frames=41, stride=10, progress=False)
        results[sparse] = (drift, json.loads((tmp_path / str(sparse) / 'pairs.json').read_text()))
    drift, pairs = results[True]
    assert drift['pairs'] == 4 and drift['failed_pairs'] == 0
    assert all(p['flow_seeded'] for p in pairs)
    assert max(p['t_err_m'] for p in pairs) < 0.4 and max(p['r_err_deg'] for p in pairs) < 1.0, pairs
    assert results[False][0]['failed_pairs'] >= 2


def test_a_stride_below_one_is_refused(tmp_path):
    with pytest.raises(run.EvalError, match='stride must be at least 1, got 0'):
        run.run_odometry(S1, tmp_path, options.pipeline_config(options.resolve({'stereo': 'sgbm'})), stride=0)
