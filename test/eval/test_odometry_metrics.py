"""KITTI odometry layout and the drift metric on trajectories with known answers."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from drisf_ros.eval import odometry
from drisf_ros.eval.odometry import OdometryError, trajectory_drift
from drisf_ros.paths import shared_data


ODOM = shared_data() / 'kitti_odometry'
needs_odom = pytest.mark.skipif(not (ODOM / 'sequences' / 's1').is_dir(), reason=f'shared odometry sequence not found at {ODOM}')


def yaw(rad: float) -> np.ndarray:
    """Rotation about the camera y axis (down): a turn of the vehicle."""
    c, s = np.cos(rad), np.sin(rad)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def straight(n: int = 31, step: float = 1.0) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n) * step
    return poses


def test_perfect_estimate_has_no_drift() -> None:
    gt = straight()
    d = trajectory_drift(gt, gt)
    assert d['t_err_m'] == pytest.approx(0.0, abs=1e-12) and d['r_err_deg'] == pytest.approx(0.0, abs=1e-9)
    # Starts 0..20 reach 10 m exactly at 1 m steps; 21..30 never do.
    assert d['segments'] == 21 and d['path_m'] == 30.0 and d['length_m'] == 10.0


def test_one_percent_scale_error_gives_ten_centimetres_per_ten_metres() -> None:
    gt = straight()
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    d = trajectory_drift(est, gt)
    assert d['t_err_m'] == pytest.approx(0.1, abs=1e-9)
    assert d['t_err_max_m'] == pytest.approx(0.1, abs=1e-9)
    assert d['t_err_pct'] == pytest.approx(1.0, abs=1e-7)
    assert d['t_err_m_per_m'] == pytest.approx(0.01, abs=1e-9)
    assert d['r_err_deg'] == pytest.approx(0.0, abs=1e-9)
    assert d['final_t_err_m'] == pytest.approx(0.3)
    # Over 20 m segments the error doubles; the rate stays.
    d20 = trajectory_drift(est, gt, length=20.0)
    assert d20['t_err_m'] == pytest.approx(0.2) and d20['t_err_pct'] == pytest.approx(1.0) and d20['segments'] == 11


def test_yaw_bias_accumulates_per_step() -> None:
    bias = np.radians(0.1)  # per 1 m step
    gt = straight()
    est = np.tile(np.eye(4), (31, 1, 1))
    step = np.eye(4)
    step[:3, :3] = yaw(bias)
    step[2, 3] = 1.0  # 1 m forward in the current camera frame, then turn
    for k in range(1, 31):
        est[k] = est[k - 1] @ step
    d = trajectory_drift(est, gt)
    assert d['r_err_deg'] == pytest.approx(1.0, abs=1e-9)  # 10 steps x 0.1 deg
    assert d['r_err_deg_per_m'] == pytest.approx(0.1, abs=1e-9)
    # Translation of 10 biased steps: sum_k yaw(k b) (0, 0, 1), against (0, 0, 10).
    t = sum(yaw(k * bias) @ np.array([0.0, 0.0, 1.0]) for k in range(10))
    assert d['t_err_m'] == pytest.approx(np.linalg.norm(t - [0.0, 0.0, 10.0]), rel=1e-9)


def test_short_trajectory_and_bad_input() -> None:
    gt = straight(5)
    d = trajectory_drift(gt, gt)
    assert d['segments'] == 0 and np.isnan(d['t_err_m'])
    with pytest.raises(OdometryError, match=r'\(N, 4, 4\)'):
        trajectory_drift(gt[:3], gt)
    with pytest.raises(OdometryError, match='positive'):
        trajectory_drift(gt, gt, length=0.0)


def test_poses_round_trip_and_errors(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    poses = straight(4)
    poses[2, :3, :3] = yaw(0.3)
    poses[:, :3, 3] += rng.normal(size=(4, 3))
    back = odometry.read_poses(odometry.write_poses(tmp_path / 'p.txt', poses))
    np.testing.assert_allclose(back, poses, atol=1e-6)
    (tmp_path / 'bad.txt').write_text('1 0 0 0 0 1 0 0 0 0 1\n')
    with pytest.raises(OdometryError, match=r'bad\.txt:1: 11 numbers'):
        odometry.read_poses(tmp_path / 'bad.txt')


def make_sequence(path: Path, n: int = 3) -> None:
    for cam in ('image_0', 'image_1'):
        (path / cam).mkdir(parents=True)
        for k in range(n):
            cv2.imwrite(str(path / cam / f'{k:06d}.png'), np.full((4, 6), 10 * k, np.uint8))
    p0 = '7.0e+02 0 3.0e+00 0 0 7.0e+02 2.0e+00 0 0 0 1 0'
    p1 = '7.0e+02 0 3.0e+00 -3.5e+02 0 7.0e+02 2.0e+00 0 0 0 1 0'
    (path / 'calib.txt').write_text(f'P0: {p0}\nP1: {p1}\nP2: {p0}\nP3: {p1}\n')
    odometry.write_poses(path / 'poses.txt', straight(n))


def test_load_constructed_sequence(tmp_path: Path) -> None:
    make_sequence(tmp_path / 'sequences' / '07')
    assert odometry.list_sequences(tmp_path) == ['07']
    seq = odometry.load_sequence(tmp_path, '07')
    assert len(seq) == 3 and seq.name == '07' and seq.times is None
    assert seq.camera.baseline == pytest.approx(0.5) and (seq.camera.width, seq.camera.height) == (6, 4)
    assert odometry.read_image(seq.left[2])[0, 0] == 20
    assert seq.poses is not None and seq.poses.shape == (3, 4, 4)
    (tmp_path / 'sequences' / '07' / 'image_1' / '000001.png').unlink()
    with pytest.raises(OdometryError, match='image_0 has 3 images and image_1 2'):
        odometry.load_sequence(tmp_path / 'sequences' / '07')


def test_calib_without_p1_names_the_file(tmp_path: Path) -> None:
    (tmp_path / 'calib.txt').write_text('P0: 1 0 0 0 0 1 0 0 0 0 1 0\n')
    with pytest.raises(OdometryError, match=r'calib\.txt: missing or malformed P1'):
        odometry.read_odometry_calib(tmp_path / 'calib.txt', 10, 10)


def test_plot_trajectory_draws_both_tracks(tmp_path: Path) -> None:
    gt = straight()
    est = gt.copy()
    est[:, 0, 3] = np.linspace(0, 3, 31)  # drifts right
    rgb = odometry.plot_trajectory(est, gt, tmp_path / 'plot' / 'traj.png', size=400, title='s1')
    assert rgb.shape == (400, 400, 3) and rgb.dtype == np.uint8
    on_disk = cv2.imread(str(tmp_path / 'plot' / 'traj.png'))
    np.testing.assert_array_equal(on_disk[..., ::-1], rgb)
    est_rgb = np.array([230, 90, 40])
    gt_rgb = np.array([20, 100, 170])
    assert (np.abs(rgb.astype(int) - est_rgb).sum(-1) == 0).sum() > 100
    assert (np.abs(rgb.astype(int) - gt_rgb).sum(-1) == 0).sum() > 100
    # The drifting estimate ends right of the ground truth: its pixels reach further right.
    est_cols = np.nonzero((rgb == est_rgb).all(-1))[1]
    gt_cols = np.nonzero((rgb == gt_rgb).all(-1))[1]
    assert est_cols.max() > gt_cols.max() + 5
    with pytest.raises(OdometryError):
        odometry.plot_trajectory(None, None)


@needs_odom
def test_shared_sequence_s1() -> None:
    seq = odometry.load_sequence(ODOM, 's1')
    assert len(seq) == 51 and seq.poses is not None and seq.poses.shape == (51, 4, 4)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-9)
    assert seq.camera.baseline == pytest.approx(0.537, abs=1e-3)
    assert (seq.camera.width, seq.camera.height) == (1226, 370)
    assert odometry.read_image(seq.left[0]).shape == (370, 1226)
    d = trajectory_drift(seq.poses, seq.poses)
    assert 55.0 < d['path_m'] < 65.0 and d['segments'] > 30 and d['t_err_m'] == pytest.approx(0.0, abs=1e-9)
