"""KITTI Scene Flow layout, calibration and PNG codecs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from drisf_ros.eval import kitti
from drisf_ros.eval.kitti import KittiError
from drisf_ros.paths import shared_data

FX = 721.5377


SF15 = shared_data() / 'kitti_sf15'
needs_sf15 = pytest.mark.skipif(not (SF15 / 'training' / 'image_2').is_dir(), reason=f'shared KITTI frames not found at {SF15}')


def calib_text(tx2: float, tx3: float, cx2: float = 609.5593, cx3: float = 609.5593, size: bool = True) -> str:
    p2 = [FX, 0, cx2, tx2, 0, FX, 172.854, 0.2, 0, 0, 1, 0.0027]
    p3 = [FX, 0, cx3, tx3, 0, FX, 172.854, 2.2, 0, 0, 1, 0.0027]
    lines = ['calib_time: 09-Jan-2012 13:57:47', 'P_rect_00: ' + ' '.join(['1'] * 12)]
    if size:
        lines.append('S_rect_02: 1.242000e+03 3.750000e+02')
    lines += ['P_rect_02: ' + ' '.join(f'{v:e}' for v in p2), 'P_rect_03: ' + ' '.join(f'{v:e}' for v in p3)]
    return '\n'.join(lines) + '\n'


# ---------------------------------------------------------------- calibration


def test_calib_baseline_uses_both_projections(tmp_path: Path) -> None:
    path = tmp_path / 'calib.txt'
    # Left camera 0.06 m right of the reference, right camera 0.48 m left of it: B = 0.54 m.
    path.write_text(calib_text(tx2=FX * 0.06, tx3=-FX * 0.48, cx2=610.0, cx3=604.5))
    cam = kitti.read_calib(path)
    assert cam.baseline == pytest.approx(0.54, abs=1e-6)  # %e keeps 7 digits
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((FX, FX, 610.0, 172.854))
    assert cam.doffs == pytest.approx(5.5)
    assert (cam.width, cam.height) == (1242, 375)


def test_calib_image_size_argument_overrides(tmp_path: Path) -> None:
    path = tmp_path / 'calib.txt'
    path.write_text(calib_text(tx2=0.0, tx3=-FX * 0.5, size=False))
    with pytest.raises(KittiError, match='S_rect_02'):
        kitti.read_calib(path)
    cam = kitti.read_calib(path, image_size=(1241, 376))
    assert (cam.width, cam.height) == (1241, 376)
    assert cam.baseline == pytest.approx(0.5)


def test_calib_missing_or_malformed_projection_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / 'bad.txt'
    path.write_text(calib_text(0.0, -300.0).replace('P_rect_03', 'P_rect_XX'))
    with pytest.raises(KittiError, match=r'bad\.txt has no P_rect_03'):
        kitti.read_calib(path)
    path.write_text('P_rect_02: 1 2 3\nP_rect_03: 1 2 3\n')
    with pytest.raises(KittiError, match='3 numbers, expected 12'):
        kitti.read_calib(path, image_size=(10, 10))
    with pytest.raises(KittiError, match='cannot read'):
        kitti.read_calib(tmp_path / 'absent.txt')
    # A right camera on the wrong side gives a negative baseline.
    path.write_text(calib_text(tx2=-FX * 0.5, tx3=0.0))
    with pytest.raises(KittiError, match='not positive'):
        kitti.read_calib(path)


# ---------------------------------------------------------------- codecs


def test_disparity_png_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    disp = rng.uniform(0.5, 250.0, size=(7, 11)).astype(np.float32)
    valid = rng.random((7, 11)) > 0.3
    disp[0, 0], valid[0, 0] = 1e-4, True  # tiny but valid must stay valid
    path = kitti.write_disparity_png(tmp_path / 'd' / 'x.png', disp, valid)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (7, 11)
    back, back_valid = kitti.read_disparity_png(path)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back_valid, valid)
    ok = valid.copy()
    ok[0, 0] = False
    assert np.abs(back[ok] - disp[ok]).max() <= 0.5 / 256 + 1e-6
    assert back[0, 0] == pytest.approx(1 / 256)
    assert np.all(back[~valid] == 0)


def test_disparity_nan_is_invalid_by_default(tmp_path: Path) -> None:
    disp = np.array([[1.0, np.nan], [np.inf, 2.5]], np.float32)
    back, valid = kitti.read_disparity_png(kitti.write_disparity_png(tmp_path / 'x.png', disp))
    np.testing.assert_array_equal(valid, [[True, False], [False, True]])
    assert back[1, 1] == 2.5


def test_flow_png_round_trip_and_channel_order(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    flow = rng.uniform(-300, 300, size=(5, 6, 2)).astype(np.float32)
    valid = rng.random((5, 6)) > 0.25
    path = kitti.write_flow_png(tmp_path / 'f.png', flow, valid)
    back, back_valid = kitti.read_flow_png(path)
    np.testing.assert_array_equal(back_valid, valid)
    assert np.abs(back[valid] - flow[valid]).max() <= 0.5 / 64 + 1e-6
    assert np.all(back[~valid] == 0)
    # OpenCV order B, G, R = valid, v, u.
    raw = np.zeros((1, 2, 3), np.uint16)
    raw[0, 0] = (1, 2**15 + 64 * 2, 2**15 - 64 * 3)
    raw[0, 1] = (0, 2**15 + 640, 2**15 + 640)
    cv2.imwrite(str(tmp_path / 'raw.png'), raw)
    f, v = kitti.read_flow_png(tmp_path / 'raw.png')
    np.testing.assert_array_equal(f[0, 0], [-3.0, 2.0])
    np.testing.assert_array_equal(v, [[True, False]])


def test_codecs_reject_wrong_formats(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / 'u8.png'), np.zeros((3, 3), np.uint8))
    with pytest.raises(KittiError, match=r'u8\.png is uint8'):
        kitti.read_disparity_png(tmp_path / 'u8.png')
    with pytest.raises(KittiError, match='3-channel uint16'):
        kitti.read_flow_png(tmp_path / 'u8.png')
    (tmp_path / 'junk.png').write_bytes(b'not a png')
    with pytest.raises(KittiError, match='could not be decoded'):
        kitti.read_disparity_png(tmp_path / 'junk.png')
    with pytest.raises(KittiError, match='does not exist'):
        kitti.read_flow_png(tmp_path / 'nope.png')
    with pytest.raises(KittiError, match=r'\(H, W, 2\)'):
        kitti.write_flow_png(tmp_path / 'x.png', np.zeros((3, 3)))


# ---------------------------------------------------------------- layout


def make_dataset(base: Path, ids: tuple[str, ...] = ('000007',), *, h: int = 6, w: int = 8, obj_map: bool = False) -> None:
    rng = np.random.default_rng(2)
    for fid in ids:
        for cam in ('image_2', 'image_3'):
            for t in ('10', '11'):
                (base / cam).mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(base / cam / f'{fid}_{t}.png'), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        (base / 'calib_cam_to_cam').mkdir(exist_ok=True)
        (base / 'calib_cam_to_cam' / f'{fid}.txt').write_text(calib_text(FX * 0.06, -FX * 0.48))
        disp = np.full((h, w), 20.0, np.float32)
        for key in ('disp_occ_0', 'disp_noc_0', 'disp_occ_1'):
            kitti.write_disparity_png(base / key / f'{fid}_10.png', disp, np.arange(w)[None, :].repeat(h, 0) > 1)
        kitti.write_flow_png(base / 'flow_occ' / f'{fid}_10.png', np.full((h, w, 2), 1.5, np.float32))
        if obj_map:
            (base / 'obj_map').mkdir(exist_ok=True)
            om = np.zeros((h, w), np.uint8)
            om[2:4, 3:5] = 1
            cv2.imwrite(str(base / 'obj_map' / f'{fid}_10.png'), om)


def test_load_frame_reads_everything_present(tmp_path: Path) -> None:
    make_dataset(tmp_path / 'training', ('000007', '000001'), obj_map=True)
    assert kitti.list_frames(tmp_path) == ['000001', '000007']
    frame = kitti.load_frame(tmp_path, '000007')
    bgr = cv2.imread(str(tmp_path / 'training' / 'image_2' / '000007_10.png'))
    np.testing.assert_array_equal(frame.left0, bgr[..., ::-1])  # RGB
    assert frame.left1.shape == frame.right1.shape == (6, 8, 3) and frame.left1.dtype == np.uint8
    assert (frame.camera.width, frame.camera.height) == (8, 6)
    assert frame.camera.baseline == pytest.approx(0.54)
    assert sorted(frame.gt) == ['disp_noc_0', 'disp_occ_0', 'disp_occ_1', 'flow_occ']
    assert frame.missing == ['disp_noc_1', 'flow_noc']
    d, v = frame.gt['disp_occ_0']
    assert d[0, 5] == 20.0 and not v[:, :2].any() and v[:, 2:].all()
    np.testing.assert_array_equal(frame.gt['flow_occ'][0][3, 3], [1.5, 1.5])
    assert frame.obj_map is not None and frame.obj_map.sum() == 4 and frame.obj_map.dtype == np.int32
    f0, f1 = frame.stereo_frames()
    assert f1.stamp - f0.stamp == pytest.approx(0.1)
    assert f0.left is frame.left0 and f1.right is frame.right1


def test_layout_without_training_folder_and_missing_files(tmp_path: Path) -> None:
    make_dataset(tmp_path)
    assert kitti.list_frames(tmp_path) == ['000007']
    frame = kitti.load_frame(tmp_path, '000007')
    assert 'obj_map' in frame.missing and frame.obj_map is None
    (tmp_path / 'image_3' / '000007_11.png').unlink()
    with pytest.raises(KittiError, match=r'image_3/000007_11\.png does not exist'):
        kitti.load_frame(tmp_path, '000007')
    with pytest.raises(KittiError, match='not a KITTI Scene Flow folder'):
        kitti.list_frames(tmp_path / 'elsewhere')


def test_load_frame_rejects_size_mismatch(tmp_path: Path) -> None:
    make_dataset(tmp_path)
    kitti.write_disparity_png(tmp_path / 'disp_occ_0' / '000007_10.png', np.ones((5, 8), np.float32))
    with pytest.raises(KittiError, match=r'disp_occ_0/000007_10\.png is 8x5 but the images are 8x6'):
        kitti.load_frame(tmp_path, '000007')


def test_write_submission_layout(tmp_path: Path) -> None:
    d0 = np.full((4, 5), 33.25, np.float32)
    d1 = np.full((4, 5), 30.5, np.float32)
    fl = np.zeros((4, 5, 2), np.float32)
    fl[..., 0] = -7.75
    valid = np.ones((4, 5), bool)
    valid[1, 2] = False
    out = kitti.write_submission(tmp_path / 'sub', '000002', d0, d1, fl, disp1_valid=valid)
    assert out == {
        'disp_0': tmp_path / 'sub' / 'disp_0' / '000002_10.png',
        'disp_1': tmp_path / 'sub' / 'disp_1' / '000002_10.png',
        'flow': tmp_path / 'sub' / 'flow' / '000002_10.png',
    }
    np.testing.assert_array_equal(kitti.read_disparity_png(out['disp_0'])[0], d0)
    back1, v1 = kitti.read_disparity_png(out['disp_1'])
    np.testing.assert_array_equal(v1, valid)
    assert back1[0, 0] == 30.5
    np.testing.assert_array_equal(kitti.read_flow_png(out['flow'])[0], fl)
    assert kitti.write_submission(tmp_path / 'only', '000003', d0, None, None) == {
        'disp_0': tmp_path / 'only' / 'disp_0' / '000003_10.png'
    }


# ---------------------------------------------------------------- the shared real frames


@needs_sf15
def test_real_calib_000002() -> None:
    cam = kitti.read_calib(SF15 / 'training' / 'calib_cam_to_cam' / '000002.txt')
    # (44.85728 + 339.5242) / 721.5377; P_rect_03 alone would give 0.4706 m.
    assert cam.baseline == pytest.approx(0.5327, abs=5e-4)
    assert cam.doffs == pytest.approx(0.0)
    assert (cam.fx, cam.cx, cam.cy) == pytest.approx((721.5377, 609.5593, 172.854))


@needs_sf15
def test_real_frames_load_with_plausible_ground_truth() -> None:
    ids = kitti.list_frames(SF15)
    assert ids == ['000002', '000003']
    frame = kitti.load_frame(SF15, '000002')
    assert frame.left0.shape == (375, 1242, 3)
    assert frame.camera.width == 1242 and frame.camera.height == 375
    assert frame.missing == []
    # The shared obj_map: one vehicle, 11 125 pixels (the data README).
    ids, counts = np.unique(frame.obj_map, return_counts=True)
    assert ids.tolist() == [0, 1] and counts[1] == 11125
    for key in ('disp_occ_0', 'disp_occ_1'):
        d, v = frame.gt[key]
        assert 0.1 < v.mean() < 0.6
        assert 1.0 < d[v].min() and d[v].max() < 230.0
        # Noc is the occ GT without the occluded pixels.
        noc_v = frame.gt[key.replace('occ', 'noc')][1]
        assert not (noc_v & ~v).any() and noc_v.sum() <= v.sum()
    f, v = frame.gt['flow_occ']
    mag = np.linalg.norm(f[v], axis=1)
    assert 0.1 < v.mean() < 0.6 and mag.max() < 300.0 and np.median(mag) > 0.5
    assert not (frame.gt['flow_noc'][1] & ~v).any()
