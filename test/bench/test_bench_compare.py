"""drisf-bench compare: two checkouts' stages timed in turns, pair by pair."""

from __future__ import annotations

import json

import pytest

from drisf_ros.bench import cli, compare
from drisf_ros.paths import shared_data

S1 = shared_data() / 'kitti_odometry' / 'sequences' / 's1'


def test_the_ratio_pairs_the_times_of_one_turn() -> None:
    # Pair 0: this side twice as fast in both rounds. Pair 1: as fast, then twice as fast.
    this = [[10.0, 20.0], [30.0, 30.0]]
    other = [[20.0, 40.0], [30.0, 60.0]]
    s = compare.summarise(this, other)
    assert s['ratio_per_pair'] == [0.5, 0.75]
    assert s['ratio'] == 0.625
    assert s['this'] == {'median_ms': 22.5, 'min_ms': 20.0}
    assert s['other'] == {'median_ms': 37.5, 'min_ms': 25.0}
    # A slow round that hits both sides alike moves the medians but not the ratio.
    slow = compare.summarise([[10.0, 100.0]], [[20.0, 200.0]])
    assert slow['ratio'] == 0.5 and slow['ratio_quartiles'] == [0.5, 0.5]


def test_compare_refuses_a_folder_that_is_no_checkout(tmp_path, capsys) -> None:
    with pytest.raises(compare.CompareError, match='holds no drisf_ros package'):
        compare.measure(tmp_path, S1, {}, pairs=1, rounds=1)
    assert cli.main(['compare', str(tmp_path), '--sequence', str(tmp_path / 'nothing')]) == 2
    assert 'no sequence folder at' in capsys.readouterr().err
    assert cli.main(['compare', str(tmp_path), '--sequence', str(tmp_path), '--solver-max-iterations', '0']) == 2
    assert 'solver.max_iterations must be in [1, 1000]; got 0' in capsys.readouterr().err


@pytest.mark.skipif(not (S1 / 'poses.txt').is_file(), reason=f'shared odometry sequence not found at {S1}')
def test_a_worker_that_stops_is_reported_with_its_error(tmp_path) -> None:
    fake = tmp_path / 'fake'
    (fake / 'drisf_ros').mkdir(parents=True)
    (fake / 'drisf_ros' / '__init__.py').write_text('')  # a package without the pipeline
    with pytest.raises(compare.CompareError, match=r'the worker of .*fake stopped \(exit 1\): .*fake is no whole checkout: drisf_ros\..* came from elsewhere'):
        compare.measure(fake, S1, {'profile': 'fast'}, pairs=1, rounds=1)


@pytest.mark.skipif(not (S1 / 'poses.txt').is_file(), reason=f'shared odometry sequence not found at {S1}')
def test_this_checkout_against_itself(tmp_path, capsys) -> None:
    out = tmp_path / 'compare.json'
    assert cli.main(['compare', str(compare.this_checkout()), '--sequence', str(S1), '--pairs', '2', '--rounds', '2',
                     '--profile', 'fast', '--json', str(out)]) == 0
    record = json.loads(out.read_text())
    assert record['pairs'] == 2 and record['rounds'] == 2 and record['options'] == {'profile': 'fast'}
    assert set(record['stages']) == {'cues', 'solve'}
    for stage, s in record['stages'].items():
        times = record['times_ms'][stage]
        assert [len(t) for t in times['this']] == [2, 2] and [len(t) for t in times['other']] == [2, 2]
        assert all(v > 0 for side in times.values() for t in side for v in t)
        # The same code on both sides: the paired ratio is near one (a loose bound: the machine is shared).
        assert 0.5 < s['ratio'] < 2.0, (stage, s)
    printed = capsys.readouterr()
    assert 'solve stage, ms a pair (median; per-pair best): this' in printed.out and 'round 2 of 2' in printed.err
