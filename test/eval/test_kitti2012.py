"""drisf-eval kitti2012: the KITTI Stereo/Flow 2012 reader, the command end to end, and the instance-quality figures."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from drisf_ros import synthetic
from drisf_ros.eval import cli, kitti, run
from drisf_ros.eval.kitti import KittiError
from drisf_ros.paths import shared_data

FAST = ['--stereo', 'sgbm', '--solver-iterations', '3', '--ransac-restarts', '1', '--quiet']
K2012 = shared_data() / 'kitti_2012'
needs_k2012 = pytest.mark.skipif(not (K2012 / 'training' / 'image_0').is_dir(),
                                 reason=f'shared KITTI 2012 frames not found at {K2012}')


def _grey(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype != np.uint8:
        img = np.clip(img * 255, 0, 255).astype(np.uint8)
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def write_kitti2012_folder(root: Path, pair, frame_id: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """A synthetic pair in the official 2012 layout under root/training; returns the GT written (2015 keys)."""
    cam = pair.camera
    base = root / 'training'
    for folder, which in (('image_0', 'left'), ('image_1', 'right')):
        (base / folder).mkdir(parents=True, exist_ok=True)
        for t, frame in (('10', pair.frame0), ('11', pair.frame1)):
            cv2.imwrite(str(base / folder / f'{frame_id}_{t}.png'), _grey(getattr(frame, which)))
    p0 = [cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0]
    p1 = [cam.fx, 0, cam.cx, -cam.fx * cam.baseline, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0]
    (base / 'calib').mkdir(parents=True, exist_ok=True)
    (base / 'calib' / f'{frame_id}.txt').write_text(
        'P0: ' + ' '.join(f'{v:.9e}' for v in p0) + '\nP1: ' + ' '.join(f'{v:.9e}' for v in p1) + '\n'
        'P2: ' + ' '.join(f'{v:.9e}' for v in p0) + '\n')
    gt, _ = run.synthetic_ground_truth(pair)
    for key, folder in kitti.GT_FOLDERS_2012.items():
        write = kitti.write_disparity_png if key.startswith('disp') else kitti.write_flow_png
        write(base / folder / f'{frame_id}_10.png', *gt[key])
    return {k: gt[k] for k in kitti.GT_FOLDERS_2012}


def test_kitti2012_reader_round_trip(tmp_path: Path) -> None:
    pair = synthetic.make_pair(width=160, height=48, seed=3, n_cars=1, colour=False)
    gt = write_kitti2012_folder(tmp_path / 'k12', pair, '000005')
    assert kitti.list_frames_2012(tmp_path / 'k12') == ['000005']
    assert kitti.list_frames_2012(tmp_path / 'k12' / 'training') == ['000005']
    frame = kitti.load_frame_2012(tmp_path / 'k12', '000005')
    assert frame.left0.shape == (48, 160) and frame.left0.dtype == np.uint8
    np.testing.assert_array_equal(frame.right1, _grey(pair.frame1.right))
    cam, ref = frame.camera, pair.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((ref.fx, ref.fy, ref.cx, ref.cy))
    assert cam.baseline == pytest.approx(ref.baseline, rel=1e-8) and (cam.width, cam.height) == (160, 48)
    assert set(frame.gt) == {'disp_occ_0', 'disp_noc_0', 'flow_occ', 'flow_noc'}
    assert frame.missing == [] and frame.obj_map is None
    for key, (values, valid) in gt.items():
        np.testing.assert_array_equal(frame.gt[key][1], valid)
        tol = 0.5 / (kitti.DISP_SCALE if key.startswith('disp') else kitti.FLOW_SCALE)
        assert np.abs(frame.gt[key][0][valid] - values[valid]).max() <= tol + 1e-6
    # The pipeline's inputs: grey (H, W) frames, stamped 0 and 0.1 s.
    f0, f1 = frame.stereo_frames()
    assert f0.left.ndim == 2 and f1.stamp == pytest.approx(0.1)
    # A GT folder taken away is reported; the calibration must have P1.
    for folder in ('flow_noc',):
        for f in (tmp_path / 'k12' / 'training' / folder).iterdir():
            f.unlink()
        (tmp_path / 'k12' / 'training' / folder).rmdir()
    assert kitti.load_frame_2012(tmp_path / 'k12', '000005').missing == ['flow_noc']
    calib = tmp_path / 'k12' / 'training' / 'calib' / '000005.txt'
    calib.write_text(calib.read_text().replace('P1:', 'PX:'))
    with pytest.raises(KittiError, match='has no P1'):
        kitti.load_frame_2012(tmp_path / 'k12', '000005')
    with pytest.raises(KittiError, match='not a KITTI Stereo/Flow 2012 folder'):
        kitti.list_frames_2012(tmp_path / 'nothing')


def test_cli_kitti2012_scores_d1_and_fl_only(tmp_path: Path, capsys) -> None:
    pair = synthetic.make_pair(width=320, height=96, seed=4, colour=False)
    write_kitti2012_folder(tmp_path / 'k12', pair, '000007')
    out = tmp_path / 'out'
    assert cli.main(['kitti2012', str(tmp_path / 'k12'), '--out', str(out), '--instances', 'none', *FAST]) == 0
    printed = capsys.readouterr().out
    assert '| D1-all |' in printed and '| Fl-all |' in printed and 'SF-all' not in printed
    s = json.loads((out / 'summary.json').read_text())
    assert s['dataset'] == 'kitti2012-training' and s['frame_ids'] == ['000007']
    for method in ('raw', 'drisf'):
        assert {'D1-all', 'Fl-all', 'noc/D1-all', 'noc/Fl-all', 'density'} <= set(s[method])
        assert 0.0 <= s[method]['D1-all'] <= 100.0 and 0.0 <= s[method]['Fl-all'] <= 100.0
        assert not any(k.startswith(('SF', 'D2')) or k.endswith(('-bg', '-fg')) for k in s[method]), s[method]
        assert s['frames'][0][method]['Fl-all'] == pytest.approx(s[method]['Fl-all'])
    assert s['missing'] == {} and 'instance_quality' not in s
    assert s['config']['trained_on_eval_frames'] == []
    for sub in ('disp_0', 'disp_1', 'flow', 'raw/disp_0', 'raw/flow'):
        assert (out / sub / '000007_10.png').is_file(), sub
    assert (out / 'pictures' / '000007_Fl_error.png').is_file() and not (out / 'pictures' / '000007_SF_error.png').exists()
    report = (out / 'report.md').read_text()
    assert 'KITTI Stereo/Flow 2012 _training_ frames' in report and 'static' in report
    assert 'For reference only' not in report and '| SF-all |' not in report


def test_instance_quality_known_answers() -> None:
    objects = np.zeros((10, 10), int)
    objects[0:4, 0:4] = 1       # 16 px
    objects[6:10, 6:10] = 2     # 16 px
    objects[9, 0] = 3           # 1 px, covered by no instance
    pred = np.zeros((10, 10), int)
    pred[0:4, 0:2] = 5          # half of object 1: IoU 8 / 16
    pred[0:4, 2:3] = 6          # a quarter of object 1: IoU 4 / 16
    pred[6:10, 5:10] = 7        # object 2 plus a column: IoU 16 / 20
    kept = np.zeros((10, 10), bool)
    kept[0:4, 3] = True         # object 1's uncovered column keeps the raw cues
    kept[9, 0] = True           # and object 3
    kept[5, 5] = True           # background: not counted
    q = run.instance_quality(objects, pred, kept)
    assert q['objects'] == [
        {'gt_id': 1, 'pixels': 16, 'best_iou': 0.5, 'best_id': 5, 'matched_id': 5},
        {'gt_id': 2, 'pixels': 16, 'best_iou': 0.8, 'best_id': 7, 'matched_id': 7},
        {'gt_id': 3, 'pixels': 1, 'best_iou': 0.0, 'best_id': None, 'matched_id': None},
    ]
    assert q['fg_pixels'] == 33 and q['fg_in_background'] == 5 and q['fg_raw_kept'] == 5
    assert q['fg_background_share'] == pytest.approx(100 * 5 / 33) and q['fg_raw_kept_share'] == pytest.approx(100 * 5 / 33)
    # A second frame: one object entirely in the background instance, no raw cues kept.
    q2 = run.instance_quality(objects == 2, np.zeros((10, 10), int), np.zeros((10, 10), bool))
    assert q2['objects'][0]['best_iou'] == 0.0 and q2['fg_background_share'] == 100.0 and q2['fg_raw_kept_share'] == 0.0
    pooled = run.summarise_instance_quality([q, q2])
    assert pooled['objects'] == 4 and pooled['mean_best_iou'] == pytest.approx((0.5 + 0.8 + 0.0 + 0.0) / 4)
    assert pooled['matched'] == 50.0 and pooled['fg_pixels'] == 49
    assert pooled['fg_background_share'] == pytest.approx(100 * (5 + 16) / 49)   # pixel-weighted
    assert pooled['fg_raw_kept_share'] == pytest.approx(100 * 5 / 49)
    # Without a raw_kept mask the share is unknown, not zero.
    assert run.instance_quality(objects, pred)['fg_raw_kept_share'] is None
    assert run.summarise_instance_quality([run.instance_quality(objects, pred), q])['fg_raw_kept_share'] is None


def test_evaluate_records_instance_quality_and_splits(tmp_path: Path, capsys) -> None:
    """A KITTI 2015 folder with an obj_map: per-frame instance quality and bg/fg tables in every output."""
    from test_eval_cli import _write_kitti_folder

    pair = synthetic.make_pair(width=320, height=96, seed=4)
    root = tmp_path / 'kitti'
    _write_kitti_folder(root, pair, '000007', with_disp1=True)
    (root / 'training' / 'obj_map').mkdir()
    cv2.imwrite(str(root / 'training' / 'obj_map' / '000007_10.png'), np.asarray(pair.instances, np.uint8))
    out = tmp_path / 'out'
    assert cli.main(['kitti', str(root), '--out', str(out), *FAST]) == 0
    printed = capsys.readouterr().out
    assert '| SF-fg |' in printed and '| Fl-bg |' in printed and 'instances vs obj_map' in printed
    s = json.loads((out / 'summary.json').read_text())
    n_obj = len(np.unique(pair.instances)) - 1
    q = s['frames'][0]['instance_quality']
    assert len(q['objects']) == n_obj and q['fg_pixels'] == int((pair.instances > 0).sum())
    assert all(0.0 <= o['best_iou'] <= 1.0 for o in q['objects'])
    assert s['instance_quality']['objects'] == n_obj and s['instance_quality']['fg_raw_kept_share'] is not None
    for method in ('raw', 'drisf'):
        assert {'Fl-bg', 'Fl-fg', 'SF-bg', 'SF-fg', 'SF-all', 'D1-all', 'D2-all'} <= set(s['frames'][0][method])
    assert s['config']['trained_on_eval_frames'] == []
    report = (out / 'report.md').read_text()
    assert '## Instance quality' in report and '| 000007 DRISF |' in report and 'kept raw cues' in report
    assert 'No cue was trained on the evaluated frames' in report


def test_trained_on_eval_frames_labels_rows() -> None:
    from types import SimpleNamespace

    from drisf_ros.eval import report

    psm = SimpleNamespace(stereo=SimpleNamespace(name='psmnet'), flow=SimpleNamespace(name='raft', trained_on_kitti2015=True),
                          providers={'stereo': 'psmnet', 'flow': 'raft'})
    training = run.cue_training(psm)
    assert run.trained_on_eval_frames(training, 'kitti-training') == ['stereo=psmnet', 'flow=raft']
    assert run.trained_on_eval_frames(training, 'kitti2012-training') == []
    small = SimpleNamespace(stereo=SimpleNamespace(name='sgbm'), flow=SimpleNamespace(name='raft_small', trained_on_kitti2015=False),
                            providers={})
    assert run.trained_on_eval_frames(run.cue_training(small), 'kitti-training') == []
    cfg = {'stereo': 'psmnet', 'flow': 'raft', 'instances': 'proposals', 'trained_on_eval_frames': ['stereo=psmnet', 'flow=raft']}
    assert report.method_label('drisf', cfg) == 'DRISF (psmnet + raft + proposals) [psmnet, raft trained on these frames]'
    line = report.trained_line({'dataset': 'kitti-training', 'config': cfg})
    assert 'stereo `psmnet`, flow `raft`' in line and 'optimistic' in line


@needs_k2012
def test_shared_kitti2012_frames_sgbm(tmp_path: Path) -> None:
    """SGBM + DIS on the two shared 2012 frames at half resolution: plausible D1 and Fl."""
    frame = kitti.load_frame_2012(K2012, '000027')
    assert frame.left0.shape == (376, 1241) and frame.camera.baseline == pytest.approx(386.1448 / 718.856, rel=1e-6)
    out = tmp_path / 'real'
    assert cli.main(['kitti2012', str(K2012), '--out', str(out), '--scale', '0.5', '--no-pictures', *FAST]) == 0
    s = json.loads((out / 'summary.json').read_text())
    assert s['frame_ids'] == ['000027', '000074']
    for method in ('raw', 'drisf'):
        assert 1.0 < s[method]['D1-all'] < 30.0, s[method]['D1-all']
        assert 1.0 < s[method]['Fl-all'] < 70.0, s[method]['Fl-all']
    assert s['raw']['D1-all'] == s['drisf']['D1-all']
