"""Markdown report: Table 1 layout, before/after table, labels and caveats."""

from __future__ import annotations

from drisf_ros.eval import report


def _rows(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip('|').split('|')]


def test_table1_layout_and_available_columns() -> None:
    rows = {
        'raw': {'D1-all': 11.466, 'D2-all': 14.4, 'Fl-all': 10.69, 'SF-all': 23.18, 'density': 99.0},
        'DRISF': {'D1-all': 11.466, 'D2-all': 11.69, 'Fl-all': 8.36, 'SF-all': 14.84, 'density': 98.0},
    }
    text = report.table1(rows, extra=(('density %', 'density'),))
    lines = text.strip().splitlines()
    assert _rows(lines[0]) == ['Method', 'D1-all', 'D2-all', 'Fl-all', 'SF-all', 'density %']
    assert _rows(lines[2]) == ['raw', '11.47', '14.40', '10.69', '23.18', '99.00']
    assert _rows(lines[3])[4] == '14.84'
    # With bg/fg the Table 1 order is D1-bg, D1-fg, D1-all, D2-bg, ...; a missing cell is n/a.
    rows['DRISF'].update({'D1-bg': 1.0, 'D1-fg': 2.0, 'SF-fg': 3.0})
    head = _rows(report.table1(rows).splitlines()[0])
    assert head[:4] == ['Method', 'D1-bg', 'D1-fg', 'D1-all'] and head[-2:] == ['SF-fg', 'SF-all']
    assert _rows(report.table1(rows).splitlines()[2])[1] == 'n/a'
    assert 'No metric' in report.table1({'x': {}})
    noc = report.table1({'a': {'noc/D1-all': 1.234, 'D1-all': 9.0}}, prefix='noc/')
    assert _rows(noc.splitlines()[2]) == ['a', '1.23']


def test_before_after_table_signs_the_change() -> None:
    text = report.before_after_table({'D1-all': 5.0, 'SF-all': 20.0, 'Fl-all': 3.0}, {'D1-all': 5.0, 'SF-all': 12.5, 'Fl-all': 4.25})
    lines = text.strip().splitlines()
    assert _rows(lines[0]) == ['Metric', 'raw cues', 'DRISF', 'change']
    body = {r[0]: r[1:] for r in map(_rows, lines[2:])}
    assert body == {'D1-all': ['5.00', '5.00', '+0.00'], 'Fl-all': ['3.00', '4.25', '+1.25'], 'SF-all': ['20.00', '12.50', '-7.50']}
    assert 'D2-all' not in body


def test_before_after_groups_for_the_bar_chart() -> None:
    s = {'raw': {'D1-all': 1.0, 'SF-all': 9.0, 'SF-bg': 8.0}, 'drisf': {'D1-all': 1.0, 'SF-all': 4.0, 'SF-bg': 3.0}}
    groups = report.before_after_groups(s)
    assert list(groups) == ['D1-all', 'SF-all', 'SF-bg']
    assert groups['SF-all'] == {'raw cues': 9.0, 'DRISF': 4.0}


def _summary(**kw) -> dict:
    s = {
        'dataset': 'kitti-training', 'source': '/data/kitti_sf15', 'frame_ids': ['000002'],
        'raw': {'D1-all': 11.0, 'D2-all': 14.0, 'Fl-all': 10.0, 'SF-all': 23.0},
        'raw_masked': {'D1-all': 11.0, 'D2-all': 15.0, 'Fl-all': 12.0, 'SF-all': 25.0},
        'drisf': {'D1-all': 11.0, 'D2-all': 11.5, 'Fl-all': 8.0, 'SF-all': 14.5},
        'config': {'stereo': 'psmnet', 'flow': 'dis', 'instances': 'proposals', 'providers': {'stereo': 'psmnet'}},
        'missing': {'obj_map': ['000002']}, 'frames_without_gt': [], 'frames_without_obj_map': ['000002'],
        'frames': [{'frame_id': '000002', 'raw': {'SF-all': 23.0}, 'drisf': {'SF-all': 14.5},
                    'timings_ms': {'total': 40000.0}, 'instances': 2, 'ego_ok': True}],
        'timings_ms': {'stereo': 900.0, 'total': 40000.0},
    }
    s.update(kw)
    s['notes'] = report.notes_for(s)
    return s


def test_kitti_report_labels_training_frames_and_keeps_paper_numbers_apart() -> None:
    text = report.scene_flow_report(_summary())
    measured, reference = text.split('## For reference only')
    assert 'KITTI Scene Flow 2015 _training_ frames' in measured
    assert 'not comparable' in measured
    assert '| DRISF (psmnet + dis + proposals) | 11.00 | 11.50 | 8.00 | 14.50 |' in measured
    assert 'raw cues, dis validity mask applied' in measured
    assert '| SF-all | 23.00 | 14.50 | -8.50 |' in measured
    # The paper's test-set numbers only in the reference part, which says what they are.
    assert '6.31' not in measured and '6.31' in reference
    assert 'test set' in reference and 'validation split' in reference
    assert 'No obj_map' in measured and 'optimistic' in measured  # PSM-Net trained on these frames
    assert '| 000002 |' in measured


def test_notes_for_missing_ground_truth() -> None:
    s = _summary(missing={'disp_occ_1': ['000002'], 'obj_map': ['000002']}, frames_without_gt=['000009'])
    notes = ' '.join(s['notes'])
    assert 'disp_occ_1 is absent for 1 frame(s): D2 (and SF) skipped' in notes
    assert 'No ground truth at all for 1 frame(s)' in notes
    assert 'optimistic' not in ' '.join(report.notes_for(_summary(config={'stereo': 'sgbm'})))


def test_synthetic_report_has_instance_section_and_no_paper_table() -> None:
    inst = {'moving_cars': 4.0, 'moving_recall': 75.0, 'moving_mean_best_iou': 0.61}
    text = report.scene_flow_report(_summary(dataset='synthetic', instances=inst, missing={}, frames_without_obj_map=[]))
    assert 'Instance level' in text and '| recall of moving cars [%] | 75.0 |' in text
    assert 'For reference only' not in text and 'training' not in text


def test_odometry_report_counts_failed_pairs() -> None:
    drift = {'sequence': 's1', 'frames': 5, 'pairs': 4, 'failed_pairs': 1, 'failed_indices': [2], 'providers': {},
             't_err_m': 0.3, 'r_err_deg': 0.5, 'segments': 3.0, 'length_m': 10.0, 't_err_pct': 3.0}
    text = report.odometry_report(drift)
    assert '**1 pair(s) failed**' in text and '[2]' in text
    assert '| translation error, mean [m] (3.00 % of 10 m) | 0.300 |' in text
    assert 'No poses.txt' in report.odometry_report({'pairs': 1, 'failed_pairs': 0})
