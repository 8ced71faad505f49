"""drisf-bench cues: records with the required keys, and the match-error known answer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drisf_ros.bench import cli as bench
from drisf_ros.bench import cues as bench_cues


def test_bench_cues_records_on_one_synthetic_frame(tmp_path: Path, capsys) -> None:
    out = tmp_path / 'cues.json'
    rc = bench.main(['cues', '--synthetic', '1', '--size', '320x96', '--stereo', 'sgbm', '--flow', 'dis',
                     '--matches', '--repeats', '1', '--json', str(out)])
    assert rc == 0
    records = json.loads(out.read_text())
    assert [(r['kind'], r['provider']) for r in records] == [('stereo', 'sgbm'), ('flow', 'dis')]
    for r in records:
        assert r['dataset'] == 'synthetic' and r['device'] == 'cpu' and r['frames'] == 1
        assert r['ms'] > 0 and r['EPE'] >= 0 and 0 < r['density'] <= 100
    stereo, flow = records
    # SGBM on the clean synthetic pair: almost no D1 outliers; the valid-only rate cannot exceed much.
    assert 0 <= stereo['D1-all'] < 5 and 0 <= stereo['est/D1-all'] <= stereo['D1-all'] + 1e-9
    assert {'Fl-all', 'est/Fl-all', 'dense/Fl-all', 'noc/Fl-all'} <= set(flow)
    assert 0 <= flow['est/Fl-all'] <= flow['Fl-all']
    table = capsys.readouterr().out
    assert 'sgbm' in table and 'dis' in table


def test_match_errors_known_answer() -> None:
    flow = np.zeros((10, 10, 2), np.float32)
    flow[..., 0] = 20.0
    valid = np.ones((10, 10), bool)
    valid[5, 5] = False
    matches = np.array([[1, 1, 21, 1],      # exact
                        [2, 2, 22, 6],      # 4 px off (> 3 px and > 5 % of 20): outlier
                        [3, 3, 25.5, 3],    # 2.5 px off: inlier
                        [5, 5, 25, 5]],     # no GT there
                       np.float32)
    err, out = bench_cues.match_errors(matches, (flow, valid))
    assert err.tolist() == pytest.approx([0.0, 4.0, 2.5])
    assert out.tolist() == [False, True, False]


def test_run_rejects_other_commands() -> None:
    class Args:
        command = 'other'

    assert bench_cues.run(Args()) == 2
