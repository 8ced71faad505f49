"""drisf-bench spans: the node's stream processor at a fixed span of sets, against the poses."""

from __future__ import annotations

import json

import pytest

from drisf_ros.bench import cli
from drisf_ros.paths import shared_data

S1 = shared_data() / 'kitti_odometry' / 'sequences' / 's1'


@pytest.mark.skipif(not (S1 / 'poses.txt').is_file(), reason=f'shared odometry sequence not found at {S1}')
def test_spans_pairs_every_span_th_set_and_scores_its_odometry(tmp_path, capsys):
    out = tmp_path / 'spans.json'
    assert cli.main(['spans', '--sequence', str(S1), '--span', '3', '--sets', '10', '--profile', 'fast',
                     '--json', str(out)]) == 0
    [record] = json.loads(out.read_text())
    assert record['span'] == 3 and record['pairs'] == 3 and record['providers']['stereo'] == 'sgbm'
    assert [p['sets'] for p in record['per_pair']] == [[0, 3], [3, 6], [6, 9]]
    assert [p['frames'] for p in record['per_pair']] == [[0, 3], [3, 6], [6, 9]]
    # Three frames (~3.6 m) a pair: each skipped two sets, measured its sparse ego motion and gave odometry.
    assert record['with_odometry'] == 3 and record['ego_failures'] == {} and record['odometry_gaps'] == 0
    assert record['sparse_ok'] == 3 and record['sparse_guided'] == 0  # (plain matches suffice at three frames)
    for pair in record['per_pair']:
        assert 3.0 < pair['moved_m'] < 4.2 and pair['error_m'] < 0.15 and pair['error_deg'] < 0.6, pair
    assert record['error_m']['max'] == max(p['error_m'] for p in record['per_pair'])
    assert 'span 3: 3 of 3 pairs with odometry (failures: none; gaps 0)' in capsys.readouterr().out


def test_spans_refuses_what_it_cannot_measure(tmp_path, capsys):
    assert cli.main(['spans', '--sequence', str(tmp_path / 'nothing')]) == 2
    assert 'no sequence folder at' in capsys.readouterr().err
    assert cli.main(['spans', '--sequence', str(tmp_path), '--span', '5', '--sets', '5']) == 2
    assert 'need --span >= 1, --sets > span and --rate > 0, got 5, 5, 30.0' in capsys.readouterr().err
