"""drisf-demo: the end-to-end demo on a small bag, and the committed sample."""

from __future__ import annotations

import json

import cv2
import numpy as np

from bags.tools import SAMPLE_BAG, SAMPLE_GT, SAMPLE_OPTIONS, load_ground_truth, write_synthetic
from drisf_ros.eval.demo import _print_report
from drisf_ros.eval.demo import main as demo_main
from drisf_ros.bag.io import open_bag


def test_demo_replays_scores_and_draws(tmp_path, capsys):
    write_synthetic(tmp_path / 'bag', n_frames=3, width=256, height=80, seed=7, n_cars=4, n_parked=1,
                    dense='instances')
    out = tmp_path / 'demo'
    rc = demo_main(['--bag', str(tmp_path / 'bag'), '--out', str(out), '--stereo', 'sgbm', '--device', 'cpu',
                    '--gn-iterations', '5', '--pictures', '0,1,5', '--no-progress'])
    text = capsys.readouterr().out
    assert rc == 0
    for name in ('summary.json', 'trajectory.png', 'pair_00.png', 'pair_01.png'):
        assert (out / name).is_file(), name
    assert not (out / 'pair_05.png').exists()  # no such pair
    assert cv2.imread(str(out / 'trajectory.png')).shape == (800, 800, 3)
    doc = json.loads((out / 'summary.json').read_text())
    assert doc['replay']['pairs'] == 2 and doc['frames_with_odometry'] == 3
    assert len(doc['ego_pairs']) == 2 and all(e['t_err_m'] < 0.05 for e in doc['ego_pairs'])
    # The nearest moving car is matched in both pairs and its motion scored.
    car = [o for o in doc['objects'] if o['gt_id'] == 2]
    assert [o['matched'] for o in car] == [True, True] and all(o['t_err_m'] < 0.6 for o in car)
    assert 'world-motion error at the object centroid' in text and str(out / 'summary.json') in text
    with open_bag(out / 'replay') as bag:
        assert bag.counts['/drisf/odom'] == 2
    # Run again (cheaply): the demo replaces its own replay bag.
    assert demo_main(['--bag', str(tmp_path / 'bag'), '--out', str(out), '--stereo', 'sgbm', '--device', 'cpu',
                      '--instances', 'none', '--gn-iterations', '2', '--pictures', '', '--no-progress',
                      '--max-sets', '2']) == 0
    assert json.loads((out / 'summary.json').read_text())['replay']['pairs'] == 1


def test_report_lists_a_matched_object_that_got_no_motion(capsys):
    scored = {'pair': 3, 'gt_id': 2, 'est_id': 1, 'iou': 0.7, 'gt_speed_mps': 14.0, 'parked': False, 'matched': True,
              't_err_m': 0.25, 'r_err_deg': 1.5}
    failed = {'pair': 4, 'gt_id': 3, 'est_id': 2, 'iou': 0.49, 'gt_speed_mps': 6.0, 'parked': False, 'matched': True}
    unmatched = {'pair': 4, 'gt_id': 5, 'parked': False, 'matched': False}
    ev = {'frames': 3, 'ego_pairs': [], 'iou_min': 0.3, 'moving_matched': 2, 'moving_objects': 3, 'moving_large_matched': 2,
          'moving_large': 2, 'moving_with_motion': 1, 'object_t_err_m_mean': 0.25, 'object_t_err_m_median': 0.25,
          'object_r_err_deg_mean': 1.5, 'object_r_err_deg_median': 1.5, 'parked_split_off': 0, 'parked_objects': 0,
          'objects': [scored, failed, unmatched], 'drift': {'segments': 0, 'path_m': 2.0, 'final_t_err_m': 0.01}}
    _print_report(ev, None)
    rows = [line.split() for line in capsys.readouterr().out.splitlines() if line.strip()[:1].isdigit()]
    assert rows == [['3', '2', '1', '0.70', '14.0', 'm/s', '0.250', 'm', '1.50', 'deg'],
                    ['4', '3', '2', '0.49', '6.0', 'm/s', 'no', 'motion', '(failed)']]


def test_demo_reports_a_missing_sample(tmp_path, capsys):
    assert demo_main(['--bag', str(tmp_path / 'nothing'), '--out', str(tmp_path / 'o')]) == 2
    assert 'drisf-bags sample' in capsys.readouterr().err


def _size(path):
    return sum(f.stat().st_size for f in path.rglob('*') if f.is_file())


def _assert_same_document(got, want, where: str = 'gt.json') -> None:
    """The same JSON document: same keys, lengths, strings and integers; floats equal to 1e-9."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), where
        for key in want:
            _assert_same_document(got[key], want[key], f'{where}.{key}')
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for k, (g, w) in enumerate(zip(got, want)):
            _assert_same_document(g, w, f'{where}[{k}]')
    elif isinstance(want, float):
        assert isinstance(got, (int, float)) and abs(got - want) <= 1e-9 * max(1.0, abs(want)), (where, got, want)
    else:
        assert got == want, (where, got, want)


def test_committed_sample_is_small_long_enough_and_regenerates_exactly(tmp_path):
    assert SAMPLE_BAG.is_dir() and (SAMPLE_GT / 'gt.json').is_file()
    assert _size(SAMPLE_BAG) + _size(SAMPLE_GT) <= 10_000_000
    with open_bag(SAMPLE_BAG) as bag:
        counts = bag.counts
        assert bag.storage == 'mcap'
    assert counts['/stereo/left/image_rect/compressed'] == SAMPLE_OPTIONS['n_frames'] >= 20
    assert set(counts.values()) == {SAMPLE_OPTIONS['n_frames']}
    gt = load_ground_truth(SAMPLE_GT)
    assert len(gt['pairs']) == SAMPLE_OPTIONS['n_frames'] - 1
    assert any(not o['parked'] for p in gt['pairs'] for o in p['objects'])
    # `drisf-bags sample` reproduces the committed files (the renderer is deterministic; its
    # ground-truth floats to the last bits only on the BLAS kernels that wrote them).
    write_synthetic(tmp_path / 'sample', tmp_path / 'sample_gt', **SAMPLE_OPTIONS)
    _assert_same_document(json.loads((tmp_path / 'sample_gt' / 'gt.json').read_text()),
                          json.loads((SAMPLE_GT / 'gt.json').read_text()))
    with open_bag(SAMPLE_BAG) as a, open_bag(tmp_path / 'sample') as b:
        assert [(m.topic, m.timestamp, bytes(m.data)) for m in a.messages()] == \
            [(m.topic, m.timestamp, bytes(m.data)) for m in b.messages()]
    for k in (0, 20):
        name = f'{k:06d}.png'
        np.testing.assert_array_equal(cv2.imread(str(SAMPLE_GT / 'instances' / name), cv2.IMREAD_UNCHANGED),
                                      cv2.imread(str(tmp_path / 'sample_gt' / 'instances' / name), cv2.IMREAD_UNCHANGED))


def test_make_demo_meets_the_moving_objects_bar(tmp_path, capsys):
    # What `make demo` runs (the default pipeline on the committed sample), with the moving-objects
    # issue's bar: more than 16 moving cars matched, more than 15 with a motion, mean error below
    # 0.21 m / 2.65 deg (measured: 23, 21, 0.188 m / 1.74 deg), and the ego odometry as before.
    assert demo_main(['--out', str(tmp_path / 'demo'), '--pictures', '', '--no-progress']) == 0
    capsys.readouterr()
    doc = json.loads((tmp_path / 'demo' / 'summary.json').read_text())
    assert doc['moving_matched'] > 16 and doc['moving_with_motion'] > 15, (doc['moving_matched'], doc['moving_with_motion'])
    assert doc['object_t_err_m_mean'] < 0.21 and doc['object_r_err_deg_mean'] < 2.65
    assert doc['parked_split_off'] == 0
    assert doc['drift']['t_err_m'] < 0.035 and doc['ego_t_err_m_mean'] < 0.005
