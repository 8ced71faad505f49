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
