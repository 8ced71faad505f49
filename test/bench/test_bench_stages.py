"""drisf-bench stages: per-stage wall and CPU ms on one thread over a real sequence."""

from __future__ import annotations

import json

import pytest

from drisf_ros.bench import cli
from drisf_ros.paths import shared_data

S1 = shared_data() / 'kitti_odometry' / 'sequences' / 's1'


@pytest.mark.skipif(not (S1 / 'poses.txt').is_file(), reason=f'shared odometry sequence not found at {S1}')
def test_stages_reports_each_stage_of_real_pairs(tmp_path, capsys):
    out = tmp_path / 'stages.json'
    assert cli.main(['stages', '--sequence', str(S1), '--pairs', '2', '--repeats', '2', '--stride', '3',
                     '--profile', 'fast', '--json', str(out)]) == 0
    record = json.loads(out.read_text())
    assert record['frames'] == ['000000.png', '000003.png', '000006.png'] and record['pairs'] == 2
    assert record['threads'] == 1 and record['providers']['stereo'] == 'sgbm'
    # Pairs three frames apart measure their sparse ego motion in the cue stage.
    assert set(record['cue_ms']) >= {'stereo', 'sparse_ego', 'flow', 'instances', 'total_wall', 'total_cpu'}
    assert all(v > 0 for v in record['cue_ms'].values())
    solve = record['solve_ms']
    assert solve['wall'] > 0 and solve['cpu'] > 0 and {'refine', 'resolve'} <= set(solve)
    assert all(len(p['solve_wall_ms']) == 2 for p in record['per_pair'])
    printed = capsys.readouterr().out
    assert 'solve stage, median ms a pair: wall' in printed and 'sparse_ego' in printed


def test_stages_refuses_what_it_cannot_measure(tmp_path, capsys):
    assert cli.main(['stages', '--sequence', str(tmp_path / 'nothing')]) == 2
    assert 'no sequence folder at' in capsys.readouterr().err
    assert cli.main(['stages', '--sequence', str(tmp_path), '--pairs', '0']) == 2
    assert 'need --pairs, --repeats and --stride of at least 1, got 0' in capsys.readouterr().err
    assert cli.main(['stages', '--sequence', str(tmp_path)]) == 2  # a folder that is no sequence
    assert f'drisf-bench stages: {tmp_path}' in capsys.readouterr().err
