"""bags/tools.py: the synthetic sequence generator and the KITTI converters (odometry, scene flow)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from bags.tools import (
    GT_POSE_TOPIC,
    ConvertError,
    convert_kitti_odometry,
    convert_kitti_scene_flow,
    load_ground_truth,
    main,
    stereo_topics,
    write_synthetic,
)
from drisf_ros.bag.io import open_bag
from msg_adapters.camera_info import stereo_intrinsics_from_infos
from msg_adapters.image import compressed_to_array, image_to_array
from msg_adapters.motion import matrix_from_pose
from msg_adapters.stamps import header_stamp_ns

from drisf_ros.paths import shared_data

FX, FY, CX, CY = 700.0, 690.0, 30.5, 14.0
# KITTI style: both colour projections carry a Tx (cam 2 is 6 cm right of cam 0, cam 3 47 cm left... of it).
P2_TX, P3_TX = 44.857, -339.524


def _calib_text(fx: float = FX) -> str:
    def p(tx: float, cx: float = CX) -> str:
        return ' '.join(f'{v:.6e}' for v in (fx, 0, cx, tx, 0, FY, CY, 0, 0, 0, 1, 0))

    return f'P0: {p(0.0)}\nP1: {p(-fx * 0.54)}\nP2: {p(P2_TX, CX + 2.0)}\nP3: {p(P3_TX, CX + 1.0)}\nTr: {" ".join(["0"] * 12)}\n'


def _sequence(root: Path, n: int = 4, w: int = 64, h: int = 32, colour: bool = False) -> tuple[list, np.ndarray]:
    rng = np.random.default_rng(5)
    names = ('image_2', 'image_3') if colour else ('image_0', 'image_1')
    imgs = []
    for k in range(n):
        pair = []
        for name in names:
            img = rng.integers(0, 256, (h, w, 3) if colour else (h, w), dtype=np.uint8)
            (root / name).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / name / f'{k:06d}.png'), img[..., ::-1] if colour else img)
            pair.append(img)
        imgs.append(pair)
    (root / 'calib.txt').write_text(_calib_text())
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n) * 1.2  # forward 1.2 m per frame
    poses[:, 0, 3] = np.arange(n) * 0.1
    (root / 'poses.txt').write_text(''.join(' '.join(f'{x:.9e}' for x in p[:3].reshape(-1)) + '\n' for p in poses))
    return imgs, poses


def _read_sets(path: Path, compressed: bool = False) -> list[dict]:
    topics = stereo_topics(compressed=compressed)
    by_stamp: dict[int, dict] = {}
    with open_bag(path) as bag:
        for m in bag.messages():
            msg = bag.deserialize(m)
            by_stamp.setdefault(header_stamp_ns(msg), {})[m.topic] = msg
            assert m.timestamp == header_stamp_ns(msg)
    out = []
    for stamp in sorted(by_stamp):
        d = by_stamp[stamp]
        to_array = compressed_to_array if compressed else image_to_array
        out.append({
            'stamp': stamp,
            'left': to_array(d[topics.left_image]),
            'right': to_array(d[topics.right_image]),
            'left_info': d[topics.left_info],
            'right_info': d[topics.right_info],
            'gt': matrix_from_pose(d[GT_POSE_TOPIC].pose) if GT_POSE_TOPIC in d else None,
        })
    return out


def test_kitti_odometry_grey_to_one_bag(tmp_path):
    imgs, poses = _sequence(tmp_path / 'seq')
    info = convert_kitti_odometry(tmp_path / 'seq', tmp_path / 'bag')
    assert info['frames'] == 4 and info['cameras'] == 'grey' and info['ground_truth']
    sets = _read_sets(tmp_path / 'bag')
    assert [s['stamp'] for s in sets] == [0, 100_000_000, 200_000_000, 300_000_000]
    for s, (left, right), pose in zip(sets, imgs, poses):
        np.testing.assert_array_equal(s['left'], left)
        np.testing.assert_array_equal(s['right'], right)
        assert s['left_info'].p[3] == 0.0
        assert s['right_info'].p[3] == pytest.approx(-FX * 0.54)
        cam = stereo_intrinsics_from_infos(s['left_info'], s['right_info'])
        assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (FX, FY, CX, CY, 64, 32)
        assert cam.baseline == pytest.approx(0.54)
        np.testing.assert_allclose(s['gt'], pose, atol=1e-6)


def test_kitti_colour_cameras_are_re_referenced_to_the_left_one(tmp_path):
    imgs, _ = _sequence(tmp_path / 'seq', n=2, colour=True)
    convert_kitti_odometry(tmp_path / 'seq', tmp_path / 'bag', cameras='colour', compressed='png')
    sets = _read_sets(tmp_path / 'bag', compressed=True)
    baseline = (P2_TX - P3_TX) / FX  # 0.5491 m; from the right Tx alone it would be 0.485 m
    for s, (left, right) in zip(sets, imgs):
        np.testing.assert_array_equal(s['left'], left)  # PNG: lossless, RGB order kept
        np.testing.assert_array_equal(s['right'], right)
        assert s['left_info'].p[3] == 0.0
        assert s['right_info'].p[3] == pytest.approx(-FX * baseline)
        cam = stereo_intrinsics_from_infos(s['left_info'], s['right_info'])
        assert cam.baseline == pytest.approx(baseline)
        assert cam.cx == pytest.approx(CX + 2.0) and cam.doffs == pytest.approx(1.0)


def test_kitti_odometry_range_and_scale(tmp_path):
    _, poses = _sequence(tmp_path / 'seq', n=5)
    info = convert_kitti_odometry(tmp_path / 'seq', tmp_path / 'bag', frames='2:4', scale=0.5, start_stamp=10.0)
    assert info['frames'] == 2
    sets = _read_sets(tmp_path / 'bag')
    assert [s['stamp'] for s in sets] == [10_200_000_000, 10_300_000_000]
    cam = stereo_intrinsics_from_infos(sets[0]['left_info'], sets[0]['right_info'])
    assert (cam.width, cam.height) == (32, 16) and sets[0]['left'].shape == (16, 32)
    assert cam.fx == pytest.approx(FX / 2) and cam.cx == pytest.approx((CX + 0.5) / 2 - 0.5)
    # Ground truth re-based on the first converted frame.
    np.testing.assert_allclose(sets[0]['gt'], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(sets[1]['gt'], np.linalg.inv(poses[2]) @ poses[3], atol=1e-6)


def test_kitti_odometry_errors(tmp_path):
    with pytest.raises(ConvertError, match='not a folder'):
        convert_kitti_odometry(tmp_path / 'none', tmp_path / 'bag')
    _sequence(tmp_path / 'seq', n=2)
    os.remove(tmp_path / 'seq' / 'image_1' / '000001.png')
    with pytest.raises(ConvertError, match='names differ'):
        convert_kitti_odometry(tmp_path / 'seq', tmp_path / 'bag')
    _sequence(tmp_path / 'seq2', n=2)
    (tmp_path / 'seq2' / 'calib.txt').write_text('P0: 1 2 3\n')
    with pytest.raises(ConvertError, match='no P0'):
        convert_kitti_odometry(tmp_path / 'seq2', tmp_path / 'bag2')
    with pytest.raises(ConvertError, match='selects no frames'):
        _sequence(tmp_path / 'seq3', n=2)
        convert_kitti_odometry(tmp_path / 'seq3', tmp_path / 'bag3', frames='5:9')


def _sf_folder(root: Path, sizes: dict[str, tuple[int, int]]) -> dict[str, list[np.ndarray]]:
    rng = np.random.default_rng(2)
    out = {}
    for fid, (w, h) in sizes.items():
        imgs = []
        for folder, suffix in (('image_2', '_10'), ('image_3', '_10'), ('image_2', '_11'), ('image_3', '_11')):
            img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            (root / folder).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / folder / f'{fid}{suffix}.png'), img[..., ::-1])
            imgs.append(img)
        calib = root / 'calib_cam_to_cam'
        calib.mkdir(exist_ok=True)
        p2 = ' '.join(f'{v:e}' for v in (FX, 0, CX, P2_TX, 0, FY, CY, 0, 0, 0, 1, 0))
        p3 = ' '.join(f'{v:e}' for v in (FX, 0, CX, P3_TX, 0, FY, CY, 0, 0, 0, 1, 0))
        (calib / f'{fid}.txt').write_text(f'calib_time: 09-Jan-2012 13:57:47\nP_rect_02: {p2}\nP_rect_03: {p3}\n')
        out[fid] = imgs
    return out


def test_kitti_scene_flow_gives_one_bag_per_pair_of_its_own_size(tmp_path):
    sizes = {'000002': (64, 24), '000007': (48, 20)}
    imgs = _sf_folder(tmp_path / 'sf' / 'training', sizes)
    paths = convert_kitti_scene_flow(tmp_path / 'sf', tmp_path / 'out')
    assert [p.name for p in paths] == ['000002', '000007']
    for path in paths:
        sets = _read_sets(path)
        assert [s['stamp'] for s in sets] == [0, 100_000_000]
        l0, r0, l1, r1 = imgs[path.name]
        np.testing.assert_array_equal(sets[0]['left'], l0)
        np.testing.assert_array_equal(sets[0]['right'], r0)
        np.testing.assert_array_equal(sets[1]['left'], l1)
        np.testing.assert_array_equal(sets[1]['right'], r1)
        cam = stereo_intrinsics_from_infos(sets[0]['left_info'], sets[0]['right_info'])
        assert (cam.width, cam.height) == sizes[path.name]
        assert sets[0]['left_info'].p[3] == 0.0
        assert sets[0]['right_info'].p[3] == pytest.approx(-(P2_TX - P3_TX))
    with pytest.raises(ConvertError, match='no frames'):
        convert_kitti_scene_flow(tmp_path / 'sf', tmp_path / 'out2', frames=['000099'])


def test_synthetic_bag_and_ground_truth_agree_with_the_generator(tmp_path):
    from drisf_ros.synthetic import make_sequence

    gt = write_synthetic(tmp_path / 'syn', n_frames=3, width=96, height=32, seed=4, n_cars=2, n_parked=1, dense='all')
    seq = make_sequence(3, width=96, height=32, seed=4, n_cars=2, n_parked=1)
    sets = _read_sets(tmp_path / 'syn', compressed=True)
    assert len(sets) == 3
    for k, s in enumerate(sets):
        np.testing.assert_array_equal(s['left'], seq.frames[k].left)
        np.testing.assert_array_equal(s['right'], seq.frames[k].right)
        np.testing.assert_allclose(s['gt'], seq.poses[k], atol=1e-9)
        cam = stereo_intrinsics_from_infos(s['left_info'], s['right_info'])
        assert cam.fx == pytest.approx(seq.camera.fx) and cam.baseline == pytest.approx(seq.camera.baseline)
    loaded = load_ground_truth(tmp_path / 'syn_gt')
    assert loaded['stamps_ns'] == [0, 100_000_000, 200_000_000] == gt['stamps_ns']
    for k, pair in enumerate(loaded['pairs']):
        np.testing.assert_allclose(pair['ego_motion'], seq.ego_motions[k], atol=1e-12)
        ids = sorted(int(i) for i in np.unique(seq.instances[k]) if i)
        assert [o['id'] for o in pair['objects']] == ids
        for o in pair['objects']:
            np.testing.assert_allclose(o['world_motion'], seq.object_world_motions[k][o['id']], atol=1e-12)
            assert o['pixels'] == int((seq.instances[k] == o['id']).sum())
            assert o['parked'] == (o['id'] == 1)
            if o['parked']:
                np.testing.assert_allclose(o['world_motion'], np.eye(4), atol=1e-9)
    inst = cv2.imread(str(tmp_path / 'syn_gt' / 'instances' / '000001.png'), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(inst, seq.instances[1])
    from drisf_ros.eval.kitti import read_disparity_png, read_flow_png

    disp, valid = read_disparity_png(tmp_path / 'syn_gt' / 'disparity' / '000000.png')
    assert valid.all() and np.abs(disp - seq.disparities[0]).max() <= 1 / 512 + 1e-6
    flow, fvalid = read_flow_png(tmp_path / 'syn_gt' / 'flow' / '000000.png')
    ref = seq.pair(0).flow
    ok = fvalid & np.isfinite(ref).all(-1)
    assert ok.mean() > 0.9 and np.abs(flow[ok] - ref[ok]).max() <= 1 / 128 + 1e-6
    assert json.loads((tmp_path / 'syn_gt' / 'gt.json').read_text())['generator']['seed'] == 4


def test_cli(tmp_path, capsys):
    _sequence(tmp_path / 'seq', n=2)
    assert main(['kitti-odometry', str(tmp_path / 'seq'), str(tmp_path / 'b'), '--compressed', 'jpeg']) == 0
    assert 'wrote' in capsys.readouterr().out
    assert main(['kitti-odometry', str(tmp_path / 'seq'), str(tmp_path / 'b')]) == 2
    assert 'exists already' in capsys.readouterr().err
    assert main(['kitti-odometry', str(tmp_path / 'seq'), str(tmp_path / 'b'), '--force', '--storage', 'sqlite3']) == 0
    with open_bag(tmp_path / 'b') as bag:
        assert bag.storage == 'sqlite3' and bag.counts[stereo_topics().left_image] == 2
    assert main(['kitti-odometry', str(tmp_path / 'seq'), str(tmp_path / 'b1.bag'), '--storage', 'ros1']) == 0
    sets = _read_sets(tmp_path / 'b1.bag')
    assert sets[1]['right_info'].P[3] == pytest.approx(-FX * 0.54)  # ROS 1 spells it P
    _sf_folder(tmp_path / 'sf', {'000001': (40, 16)})
    assert main(['kitti-sf', str(tmp_path / 'sf'), str(tmp_path / 'sfb')]) == 0
    assert main(['synthetic', str(tmp_path / 's'), '--frames', '2', '--width', '64', '--height', '24',
                 '--dense', 'none', '--compressed', 'none', '--cars', '1']) == 0
    with open_bag(tmp_path / 's') as bag:
        assert bag.topics[stereo_topics().left_image] == 'sensor_msgs/msg/Image'
    assert main(['kitti-sf', str(tmp_path / 'nothing'), str(tmp_path / 'x')]) == 2


def test_shared_kitti_sequence_converts_with_its_baseline(tmp_path):
    seq = shared_data() / 'kitti_odometry' / 'sequences' / 's1'
    if not seq.is_dir():
        pytest.skip(f'shared KITTI odometry data not found at {seq} (set DRISF_SHARED_DATA)')
    info = convert_kitti_odometry(seq, tmp_path / 'bag', frames='0:2')
    assert info['frames'] == 2
    sets = _read_sets(tmp_path / 'bag')
    cam = stereo_intrinsics_from_infos(sets[0]['left_info'], sets[0]['right_info'])
    assert (cam.width, cam.height) == (1226, 370)
    assert cam.baseline == pytest.approx(379.8145 / 707.0912, rel=1e-6)  # 0.537 m
    assert sets[1]['gt'][2, 3] > 0.5  # the car drives forward
