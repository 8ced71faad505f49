"""drisf-eval: runner pieces with known answers, and the three commands end to end on tiny synthetic data."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from drisf_ros import synthetic
from drisf_ros.core.solver import SolverConfig
from drisf_ros.core.gauss_newton import GaussNewtonConfig
from drisf_ros.core.ransac import RansacConfig
from drisf_ros.eval import cli, kitti, odometry, run
from drisf_ros.eval.metrics import SceneFlowEstimate, SceneFlowScores
from drisf_ros.core.stereo_set import Cues
from drisf_ros.paths import shared_data
from drisf_ros.pipeline import PipelineConfig

# A cheap solver for the end-to-end tests (the paper's 5 restarts x 50 steps cost seconds per pair).
FAST = ['--stereo', 'sgbm', '--solver-iterations', '3', '--ransac-restarts', '1', '--quiet']


SF15 = shared_data() / 'kitti_sf15'


# ---------------------------------------------------------------- warping, resampling, integration


def test_warp_disparity_reads_t1_disparity_at_the_flow_target() -> None:
    h, w = 6, 8
    disp1 = np.tile(np.arange(w, dtype=np.float32) * 10, (h, 1)) + np.arange(h, dtype=np.float32)[:, None]
    valid1 = np.ones((h, w), bool)
    valid1[4, 5] = False
    flow = np.zeros((h, w, 2), np.float32)
    flow[..., 0] = 2.0
    flow[..., 1] = 1.0
    flow_valid = np.ones((h, w), bool)
    flow_valid[0, 0] = False
    d2, ok = run.warp_disparity(disp1, valid1, flow, flow_valid, mode='nearest')
    # p = (x=1, y=2) -> target (3, 3): 30 + 3.
    assert d2[2, 1] == pytest.approx(33.0)
    assert ok[2, 1]
    assert not ok[0, 0] and np.isnan(d2[0, 0])          # flow invalid
    assert not ok[:, w - 2 :].any()                     # x + 2 leaves the image
    assert not ok[h - 1].any()                          # y + 1 leaves the image
    assert not ok[3, 3]                                 # target (5, 4) has an invalid t1 disparity
    # Half-pixel flow: bilinear = mean of the two columns; an invalid neighbour invalidates.
    flow[..., 0] = 0.5
    flow[..., 1] = 0.0
    d2, ok = run.warp_disparity(disp1, valid1, flow, np.ones((h, w), bool), mode='bilinear')
    assert d2[1, 2] == pytest.approx(25.0 + 1.0)
    assert not ok[4, 4] and not ok[4, 5]
    assert not ok[:, w - 1].any()
    with pytest.raises(run.EvalError):
        run.warp_disparity(disp1, valid1, flow, flow_valid, mode='cubic')


def test_raw_estimate_uses_dense_flow_unless_masked() -> None:
    h, w = 4, 6
    d = np.full((h, w), 5.0, np.float32)
    v = np.ones((h, w), bool)
    v[0, 0] = False
    flow = np.zeros((h, w, 2), np.float32)
    fv = np.ones((h, w), bool)
    fv[2, 2] = False
    cues = Cues(d, v, d, v, flow, fv, np.zeros((h, w), np.int64), d, d)
    dense = run.raw_estimate(cues)
    masked = run.raw_estimate(cues, flow_mask=True)
    assert dense.flow_valid[2, 2] and not masked.flow_valid[2, 2]
    assert np.isnan(masked.flow[2, 2]).all() and dense.flow[2, 2].tolist() == [0.0, 0.0]
    assert not dense.disp0_valid[0, 0] and np.isnan(dense.disp0[0, 0])
    assert dense.disp1[1, 1] == 5.0 and not dense.disp1_valid[0, 0]  # zero flow: D2 = D1, invalid stays invalid


def test_resample_estimate_rescales_disparity_and_flow() -> None:
    d = np.full((4, 6), 3.0, np.float32)
    f = np.zeros((4, 6, 2), np.float32)
    f[..., 0], f[..., 1] = 1.0, -2.0
    est = run.resample_estimate(SceneFlowEstimate(d, d, f, None, None, None), (8, 12))
    assert est.disp0.shape == (8, 12) and est.flow.shape == (8, 12, 2)
    assert np.allclose(est.disp0, 6.0) and np.allclose(est.disp1, 6.0)
    assert np.allclose(est.flow[..., 0], 2.0) and np.allclose(est.flow[..., 1], -4.0)
    assert est.disp0_valid.all()


def test_integrate_ego_chains_and_holds_failed_pairs() -> None:
    step = np.eye(4)
    step[2, 3] = 1.0
    turn = np.eye(4)
    turn[:3, :3] = cv2.Rodrigues(np.array([0.0, np.pi / 2, 0.0]))[0]
    poses, failed = run.integrate_ego([step, None, turn, step])
    assert failed == [1]
    assert np.allclose(poses[1][:3, 3], [0, 0, 1]) and np.allclose(poses[2], poses[1])
    # After a +90 deg yaw about y, the camera's forward z points along world +x.
    assert np.allclose(poses[4][:3, 3], [1, 0, 1], atol=1e-12)


def test_synthetic_ground_truth_layout() -> None:
    pair = synthetic.make_pair(width=160, height=48, seed=3, n_cars=2)
    gt, obj = run.synthetic_ground_truth(pair)
    assert set(gt) == set(kitti.GT_KEYS)
    assert np.array_equal(obj > 0, pair.instances > 0)
    vis = ~pair.occluded
    assert np.array_equal(gt['flow_noc'][1], gt['flow_occ'][1] & vis)
    ok = gt['disp_occ_1'][1]
    assert np.allclose(gt['disp_occ_1'][0][ok], pair.disparity_warp[ok])


def _fake_result(pair, instances, objects_ok):
    from types import SimpleNamespace

    objects = [SimpleNamespace(instance_id=i, ok=True, motion=pair.object_motions[i]) for i in objects_ok]
    ego = SimpleNamespace(ok=True, motion=pair.ego_motion)
    return SimpleNamespace(instances=instances, objects=objects, ego=ego)


def test_instance_errors_known_answers() -> None:
    pair = synthetic.make_pair(width=320, height=96, seed=1)
    moving = [i for i in pair.object_motions if i not in pair.parked_ids]
    assert moving
    # Perfect proposals with exact motions: every car found, zero error.
    perfect = run.instance_errors(_fake_result(pair, pair.instances, list(pair.object_motions)), pair)
    summary = run.summarise_instances([perfect])
    assert summary['moving_recall'] == 100.0 and summary['moving_mean_best_iou'] == 1.0
    assert summary['moving_t_err_m'] < 1e-9 and summary['moving_r_err_deg'] < 1e-6
    assert perfect['false_proposals'] == 0 and summary['ego_t_err_m'] < 1e-12
    # No proposals: a moving car gets the background motion E^-1; its error at the centroid is its own displacement.
    missed = run.instance_errors(_fake_result(pair, np.zeros_like(pair.instances), []), pair)
    summary = run.summarise_instances([missed])
    assert summary['moving_recall'] == 0.0 and summary['solved_objects'] == 0
    for car in missed['cars']:
        assert car['motion_source'] == 'background'
        assert car['t_err_m'] == pytest.approx(car['gt_displacement_m'], rel=1e-6, abs=1e-9)
    assert summary['parked_t_err_m'] < 1e-6


# ---------------------------------------------------------------- end to end


def _load_json(path: Path):
    return json.loads(path.read_text())


def test_cli_synthetic_writes_every_file(tmp_path: Path) -> None:
    out = tmp_path / 'syn'
    assert cli.main(['synthetic', '--out', str(out), '--frames', '2', '--size', '320x96', '--seed', '1', *FAST]) == 0
    s = _load_json(out / 'summary.json')
    for method in ('raw', 'drisf'):
        for key in ('D1-all', 'D2-bg', 'Fl-fg', 'SF-all', 'D1-fg', 'SF-bg', 'density', 'noc/SF-all', 'est/Fl-all', 'EPE/Fl'):
            assert key in s[method], (method, key)
        assert all(0.0 <= s[method][k] <= 100.0 for k in ('D1-all', 'D2-all', 'Fl-all', 'SF-all'))
    assert s['frame_ids'] == ['000000', '000001'] and len(s['frames']) == 2
    assert s['config']['stereo'] == 'sgbm' and s['config']['prefer_accuracy'] is True
    assert s['timings_ms']['total'] > 0
    # Same D0 for both methods (DRISF keeps the stereo D0): identical D1.
    assert s['raw']['D1-all'] == s['drisf']['D1-all']
    # The instance figures are there and consistent.
    inst = s['instances']
    assert inst['moving_cars'] >= 1 and 0.0 <= inst['moving_recall'] <= 100.0
    assert inst['ego_t_err_m'] < 0.1
    for fid in s['frame_ids']:
        for sub in ('disp_0', 'disp_1', 'flow', 'raw/disp_0', 'raw/disp_1', 'raw/flow'):
            assert (out / sub / f'{fid}_10.png').is_file(), (sub, fid)
        for pic in ('D1_error', 'D2_error', 'Fl_error', 'SF_error', 'raw_SF_error', 'disp0', 'raw_flow', 'overview'):
            assert (out / 'pictures' / f'{fid}_{pic}.png').is_file(), pic
    assert (out / 'pictures' / 'before_after.png').is_file()
    # frames.csv: one row per frame and method, the metric columns filled.
    rows = list(csv.DictReader((out / 'frames.csv').open()))
    assert [(r['frame_id'], r['method']) for r in rows] == [
        (f, m) for f in ('000000', '000001') for m in run.METHODS]
    assert float(rows[-1]['SF-all']) == pytest.approx(s['frames'][1]['drisf']['SF-all'], abs=1e-4)
    assert _load_json(out / 'frames.json')[0]['frame_id'] == '000000'
    report = (out / 'report.md').read_text()
    assert 'Table 1' in report and 'DRISF (sgbm + dis + proposals)' in report and 'raw cues (sgbm + dis' in report
    assert 'recall of moving cars' in report


def test_submission_pngs_reproduce_the_summary(tmp_path: Path) -> None:
    """Scoring the written PNGs against the same GT gives the summary's numbers (the PNGs are what was scored)."""
    out = tmp_path / 'syn'
    cfg = PipelineConfig(stereo='sgbm', prefer_accuracy=True,
                         solver=SolverConfig(ransac=RansacConfig(restarts=1), gauss_newton=GaussNewtonConfig(max_iterations=3)))
    s = run.run_synthetic(out, cfg, n_frames=1, width=320, height=96, seed=2, pictures=False, progress=False)
    item = next(run.synthetic_items(1, width=320, height=96, seed=2))
    for method, sub in (('drisf', out), ('raw', out / 'raw')):
        d0 = kitti.read_disparity_png(sub / 'disp_0' / '000000_10.png')
        d1 = kitti.read_disparity_png(sub / 'disp_1' / '000000_10.png')
        fl = kitti.read_flow_png(sub / 'flow' / '000000_10.png')
        scores = SceneFlowScores()
        scores.add(SceneFlowEstimate(d0[0], d1[0], fl[0], d0[1], d1[1], fl[1]), item.gt, item.obj_map)
        got = scores.summary()
        for key in ('D1-all', 'D2-all', 'Fl-all', 'SF-all', 'SF-fg'):
            assert got[key] == pytest.approx(s[method][key], abs=1e-9), (method, key)
    assert not (out / 'pictures').exists()


def _write_kitti_folder(root: Path, pair, frame_id: str, *, with_disp1: bool) -> None:
    cam = pair.camera
    base = root / 'training'
    for folder, img in (('image_2', pair.frame0.left), ('image_3', pair.frame0.right)):
        (base / folder).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(base / folder / f'{frame_id}_10.png'), img[..., ::-1])
    for folder, img in (('image_2', pair.frame1.left), ('image_3', pair.frame1.right)):
        cv2.imwrite(str(base / folder / f'{frame_id}_11.png'), img[..., ::-1])
    p2 = [cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0]
    p3 = [cam.fx, 0, cam.cx, -cam.fx * cam.baseline, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0]
    (base / 'calib_cam_to_cam').mkdir(parents=True, exist_ok=True)
    (base / 'calib_cam_to_cam' / f'{frame_id}.txt').write_text(
        'P_rect_02: ' + ' '.join(f'{v:.9e}' for v in p2) + '\nP_rect_03: ' + ' '.join(f'{v:.9e}' for v in p3) + '\n')
    gt, _ = run.synthetic_ground_truth(pair)
    kitti.write_disparity_png(base / 'disp_occ_0' / f'{frame_id}_10.png', gt['disp_occ_0'][0], gt['disp_occ_0'][1])
    kitti.write_flow_png(base / 'flow_occ' / f'{frame_id}_10.png', gt['flow_occ'][0], gt['flow_occ'][1])
    if with_disp1:
        kitti.write_disparity_png(base / 'disp_occ_1' / f'{frame_id}_10.png', gt['disp_occ_1'][0], gt['disp_occ_1'][1])


def test_cli_kitti_degrades_without_obj_map_and_disp_occ_1(tmp_path: Path) -> None:
    root = tmp_path / 'kitti'
    pair = synthetic.make_pair(width=320, height=96, seed=4)
    _write_kitti_folder(root, pair, '000007', with_disp1=False)
    out = tmp_path / 'out'
    assert cli.main(['kitti', str(root), '--out', str(out), '--frames', '000007', '--instances', 'none', *FAST]) == 0
    s = _load_json(out / 'summary.json')
    assert s['dataset'] == 'kitti-training'
    for method in ('raw', 'drisf'):
        assert {'D1-all', 'Fl-all', 'density'} <= set(s[method])
        assert not any(k.endswith(('-bg', '-fg')) for k in s[method])   # no obj_map: -all only
        assert 'D2-all' not in s[method] and 'SF-all' not in s[method]   # no disp_occ_1: no D2, no SF
    assert set(s['missing']) >= {'obj_map', 'disp_occ_1', 'flow_noc'}
    assert (out / 'disp_0' / '000007_10.png').is_file() and (out / 'disp_1' / '000007_10.png').is_file()
    assert (out / 'pictures' / '000007_D1_error.png').is_file()
    assert not (out / 'pictures' / '000007_SF_error.png').exists()
    report = (out / 'report.md').read_text()
    assert 'training' in report and 'No obj_map' in report and 'disp_occ_1 is absent' in report
    assert '| D1-all |' in report and '| SF-all |' not in report.split('For reference only')[0]


def test_cli_kitti_bad_root_fails_cleanly(tmp_path: Path, capsys) -> None:
    assert cli.main(['kitti', str(tmp_path / 'nothing'), '--out', str(tmp_path / 'o'), *FAST]) == 1
    assert 'not a KITTI Scene Flow folder' in capsys.readouterr().err


def _write_odometry_sequence(path: Path, seq) -> None:
    cam = seq.camera
    for folder, which in (('image_0', 'left'), ('image_1', 'right')):
        (path / folder).mkdir(parents=True)
        for k, f in enumerate(seq.frames):
            cv2.imwrite(str(path / folder / f'{k:06d}.png'), getattr(f, which))
    p0 = [cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0]
    p1 = [cam.fx, 0, cam.cx, -cam.fx * cam.baseline, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0]
    (path / 'calib.txt').write_text('P0: ' + ' '.join(f'{v:.9e}' for v in p0) + '\nP1: ' + ' '.join(f'{v:.9e}' for v in p1) + '\n')
    odometry.write_poses(path / 'poses.txt', seq.poses)


def test_cli_odometry_integrates_ego_motion(tmp_path: Path) -> None:
    seq = synthetic.make_sequence(4, width=320, height=96, seed=5, colour=False, n_cars=2)
    path = tmp_path / 'seq'
    _write_odometry_sequence(path, seq)
    out = tmp_path / 'odo'
    assert cli.main(['odometry', str(path), '--out', str(out), '--segment', '1.0', '--instances', 'none', *FAST]) == 0
    poses = odometry.read_poses(out / 'poses.txt')
    assert poses.shape == (4, 4, 4) and np.allclose(poses[0], np.eye(4))
    drift = _load_json(out / 'drift.json')
    assert drift['pairs'] == 3 and drift['failed_pairs'] == 0 and drift['segments'] >= 1
    # 10 m/s for 0.3 s: about 3 m driven; the ego motion is good to centimetres per pair.
    assert drift['path_m'] == pytest.approx(3.0, abs=0.1)
    assert drift['t_err_m'] < 0.1 and drift['final_t_err_m'] < 0.15
    assert np.linalg.norm(poses[-1][:3, 3] - seq.poses[-1][:3, 3]) == pytest.approx(drift["final_t_err_m"], abs=1e-5)
    assert (out / 'trajectory.png').is_file()
    assert 'no failed pairs' in (out / 'report.md').read_text()


# ---------------------------------------------------------------- real frames


@pytest.mark.skipif(not (SF15 / 'training' / 'image_2').is_dir(), reason=f'shared KITTI frames not found at {SF15}')
def test_real_frames_drisf_beats_its_raw_cues(tmp_path: Path) -> None:
    """SGBM + DIS + proposals with the default solver on both shared training frames, full resolution."""
    start = time.perf_counter()
    s = run.run_kitti(SF15, tmp_path / 'real', PipelineConfig(stereo='sgbm', prefer_accuracy=True),
                      pictures=False, progress=False)
    elapsed = time.perf_counter() - start
    assert s['frame_ids'] == ['000002', '000003']
    assert s['raw']['D1-all'] == s['drisf']['D1-all']
    assert s['drisf']['SF-all'] < s['raw']['SF-all'], (s['raw']['SF-all'], s['drisf']['SF-all'], elapsed)
    assert s['drisf']['D2-all'] < s['raw']['D2-all']

