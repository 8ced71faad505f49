"""Ground-truth self-consistency of the synthetic stereo sequences."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from drisf_ros.core.geometry import backproject, project, rotation_angle, transform_points
from drisf_ros.core.stereo_set import to_grey
from drisf_ros.synthetic import (
    CAMERA_HEIGHT,
    DT,
    KITTI_CAMERA,
    SyntheticError,
    SyntheticPair,
    SyntheticSequence,
    kitti_camera,
    make_pair,
    make_sequence,
)


@pytest.fixture(scope='module')
def seq() -> SyntheticSequence:
    return make_sequence(4, width=320, height=96, seed=2, n_cars=5, n_parked=2)


@pytest.fixture(scope='module')
def pair(seq: SyntheticSequence) -> SyntheticPair:
    return seq.pair(0)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return cv2.remap(img.astype(np.float32), x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float64)


def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return u, v


def test_kitti_camera_scaling() -> None:
    assert kitti_camera() == KITTI_CAMERA
    cam = kitti_camera(621, 375)
    assert cam.fx == pytest.approx(KITTI_CAMERA.fx / 2)
    assert cam.fy == pytest.approx(KITTI_CAMERA.fy)
    assert cam.cx == pytest.approx((KITTI_CAMERA.cx + 0.5) / 2 - 0.5)
    assert cam.baseline == KITTI_CAMERA.baseline
    with pytest.raises(SyntheticError):
        kitti_camera(0, 10)


def test_pair_layout(pair: SyntheticPair) -> None:
    h, w = 96, 320
    assert pair.frame0.left.shape == (h, w, 3) and pair.frame0.left.dtype == np.uint8
    assert pair.frame1.right.shape == (h, w, 3)
    assert pair.frame0.stamp == 0.0 and pair.frame1.stamp == pytest.approx(DT)
    assert pair.frame0.instances is None
    for name in ('disparity0', 'disparity1', 'disparity_warp', 'occluded', 'instances', 'instances1'):
        assert getattr(pair, name).shape == (h, w), name
    assert pair.flow.shape == (h, w, 2) and pair.scene_flow.shape == (h, w, 3)
    assert pair.instances.dtype == np.int32 and pair.occluded.dtype == bool
    # Every ray hits a surface, so D0 is dense and positive.
    assert np.all(np.isfinite(pair.disparity0)) and pair.disparity0.min() > 0
    visible = set(np.unique(pair.instances).tolist()) - {0}
    assert visible and set(pair.object_motions) == visible == set(pair.object_world_motions)


def test_flow_and_warped_disparity_follow_the_motions(pair: SyntheticPair) -> None:
    cam = pair.camera
    h, w = pair.disparity0.shape
    u, v = (torch.from_numpy(a) for a in _grid(h, w))
    pts, valid = backproject(cam, u, v, torch.from_numpy(pair.disparity0))
    assert bool(valid.all())
    moved = torch.empty_like(pts)
    ids = torch.from_numpy(pair.instances)
    for i, motion in pair.instance_motions.items():
        m = ids == i
        moved[m] = transform_points(torch.from_numpy(motion), pts[m])
    px, disp, _ = project(cam, moved, check_bounds=False)
    finite = np.isfinite(pair.flow[..., 0])
    assert finite.mean() > 0.99
    np.testing.assert_allclose(pair.flow[..., 0][finite], (px[..., 0] - u).numpy()[finite], atol=1e-6)
    np.testing.assert_allclose(pair.flow[..., 1][finite], (px[..., 1] - v).numpy()[finite], atol=1e-6)
    np.testing.assert_allclose(pair.disparity_warp[finite], disp.numpy()[finite], atol=1e-6)
    np.testing.assert_allclose(pair.scene_flow, (moved - pts).numpy(), atol=1e-9)
    # The background moves by E^-1: forward ego motion brings points closer (disparity grows).
    bg = (pair.instances == 0) & finite
    assert np.median(pair.disparity_warp[bg] - pair.disparity0[bg]) > 0


def test_instance_map_matches_the_boxes(seq: SyntheticSequence, pair: SyntheticPair) -> None:
    cam = seq.camera
    h, w = pair.disparity0.shape
    u, v = _grid(h, w)
    z = cam.fxb / pair.disparity0
    pts = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z, np.ones_like(z)], -1)
    world = pts @ seq.poses[0].T
    inside_any = np.zeros((h, w), dtype=bool)
    for j, car in enumerate(seq.cars):
        local = (world @ np.linalg.inv(seq.car_poses[0, j]).T)[..., :3]
        lo, hi = car.lower(), car.upper()
        tol = 1e-6
        in_box = np.all((local >= lo - tol) & (local <= hi + tol), axis=-1)
        on_face = in_box & np.any((np.abs(local - lo) < tol) | (np.abs(local - hi) < tol), axis=-1)
        mine = pair.instances == car.id
        # Every pixel labelled with this car lies on its box surface, and no other pixel touches the box.
        assert np.all(on_face[mine]), car.id
        assert not np.any(in_box & ~mine), car.id
        inside_any |= in_box
    assert (seq.camera_height, seq.street_half_width) == (CAMERA_HEIGHT, 9.0)
    bg = pair.instances == 0
    on_plane = (
        (np.abs(world[..., 1] - seq.camera_height) < 1e-6)
        | (np.abs(np.abs(world[..., 0]) - seq.street_half_width) < 1e-6)
        | (np.abs(world[..., 2] - seq.z_far) < 1e-6)
    )
    assert np.all(on_plane[bg]) and not np.any(inside_any[bg])


def test_disparity1_at_flow_equals_warped_disparity(pair: SyntheticPair) -> None:
    h, w = pair.disparity0.shape
    u, v = _grid(h, w)
    vis = ~pair.occluded
    assert 0.5 < vis.mean() < 0.98
    d1 = _bilinear(pair.disparity1, u + pair.flow[..., 0], v + pair.flow[..., 1])
    err = np.abs(d1 - pair.disparity_warp)[vis]
    # Disparity is affine in (u, v) on a plane, so bilinear sampling is exact away from edges.
    assert np.median(err) < 1e-3
    assert np.quantile(err, 0.9) < 0.05
    # And it is not trivially so: at t0 positions the same comparison is off by pixels.
    assert np.median(np.abs(pair.disparity1 - pair.disparity_warp)[vis]) > 0.1


def test_occluded_points_are_out_of_view_or_hidden() -> None:
    # Cars close and moving across produce hidden background.
    p = make_pair(width=320, height=96, seed=2, n_cars=6, n_parked=1, car_distance=(8.0, 20.0))
    h, w = p.disparity0.shape
    u, v = _grid(h, w)
    u1, v1 = u + p.flow[..., 0], v + p.flow[..., 1]
    with np.errstate(invalid='ignore'):
        inside = np.isfinite(u1) & (u1 >= 0) & (u1 <= w - 1) & (v1 >= 0) & (v1 <= h - 1)
    assert np.all(p.occluded[~inside])
    hidden = p.occluded & inside
    assert hidden.sum() > 50
    # A hidden point is behind what the t1 camera sees there: the t1 disparity is larger.
    nearest = p.disparity1[np.clip(np.rint(v1[hidden]).astype(int), 0, h - 1),
                           np.clip(np.rint(u1[hidden]).astype(int), 0, w - 1)]
    assert np.mean(nearest > p.disparity_warp[hidden] + 0.05) > 0.9


def test_left_images_agree_along_the_flow(pair: SyntheticPair) -> None:
    h, w = pair.disparity0.shape
    u, v = _grid(h, w)
    vis = ~pair.occluded
    g0, g1 = to_grey(pair.frame0.left), to_grey(pair.frame1.left)
    err = np.abs(_bilinear(g1, u + pair.flow[..., 0], v + pair.flow[..., 1]) - g0)[vis]
    assert np.median(err) < 0.02
    # A flow off by 2 px is clearly worse, so the check can fail.
    off = np.abs(_bilinear(g1, u + pair.flow[..., 0] + 2.0, v + pair.flow[..., 1]) - g0)[vis]
    assert np.median(off) > 3 * np.median(err)
    for i in pair.object_motions:
        m = (pair.instances == i)[vis]
        if m.sum() > 100:
            assert np.median(err[m]) < 0.03, i


def test_right_image_agrees_with_disparity(pair: SyntheticPair) -> None:
    h, w = pair.disparity0.shape
    u, v = _grid(h, w)
    g0, r0 = to_grey(pair.frame0.left), to_grey(pair.frame0.right)
    ok = u - pair.disparity0 >= 0
    err = np.abs(_bilinear(r0, u - pair.disparity0, v) - g0)[ok]
    assert np.median(err) < 0.01
    off = np.abs(_bilinear(r0, u - pair.disparity0 - 1.0, v) - g0)[ok]
    assert np.median(off) > 3 * np.median(err)


def test_ego_motion_composes_into_the_poses(seq: SyntheticSequence) -> None:
    n = len(seq)
    assert n == 4 and seq.poses.shape == (4, 4, 4) and seq.ego_motions.shape == (3, 4, 4)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-15)
    acc = np.eye(4)
    for k in range(n - 1):
        acc = acc @ seq.ego_motions[k]
        np.testing.assert_allclose(acc, seq.poses[k + 1], atol=1e-12)
        # About 1 m forward per frame at 10 m/s, camera height kept, small rotation.
        step = seq.ego_motions[k]
        assert step[2, 3] == pytest.approx(1.0, abs=0.01)
        assert abs(seq.poses[k + 1][1, 3]) < 1e-12
        assert 0 < float(rotation_angle(torch.from_numpy(step))) < 0.05
    np.testing.assert_allclose(seq.stamps, np.arange(n) * DT)
    assert [f.stamp for f in seq.frames] == pytest.approx(list(np.arange(n) * DT))
    p1 = seq.pair(1)
    np.testing.assert_allclose(p1.ego_motion, seq.ego_motions[1])
    np.testing.assert_allclose(p1.instance_motions[0] @ p1.ego_motion, np.eye(4), atol=1e-12)
    with pytest.raises(IndexError):
        seq.pair(n - 1)


def test_object_motions_match_the_car_trajectories(seq: SyntheticSequence) -> None:
    parked = [c for c in seq.cars if c.parked]
    moving = [c for c in seq.cars if not c.parked]
    assert len(parked) == 2 and len(moving) == 3
    for k in range(len(seq) - 1):
        e = seq.ego_motions[k]
        for car in seq.cars:
            t_i = seq.object_motions[k][car.id]
            t_w = seq.object_world_motions[k][car.id]
            np.testing.assert_allclose(t_w, e @ t_i, atol=1e-12)
            if car.parked:
                np.testing.assert_allclose(t_w, np.eye(4), atol=1e-12)
                np.testing.assert_allclose(t_i, np.linalg.inv(e), atol=1e-12)
            else:
                # World motion is the car's arc seen from cam_k: rotation by yaw_rate dt, and its body
                # origin moves along the chord of that arc.
                angle = float(rotation_angle(torch.from_numpy(t_w)))
                assert angle == pytest.approx(abs(car.yaw_rate) * DT, abs=1e-9)
                j = seq.cars.index(car)
                origin = (np.linalg.inv(seq.poses[k]) @ seq.car_poses[k, j])[:3, 3]
                moved = t_w[:3, :3] @ origin + t_w[:3, 3]
                chord = abs(2 * car.speed / car.yaw_rate * math.sin(car.yaw_rate * DT / 2))
                assert np.linalg.norm(moved - origin) == pytest.approx(chord, rel=1e-9)
                assert chord > 0.3
    p = seq.pair(0)
    assert p.parked_ids == {c.id for c in parked if c.id in p.object_motions}


def test_deterministic_with_a_seed() -> None:
    a = make_pair(width=160, height=48, seed=7, n_cars=3)
    b = make_pair(width=160, height=48, seed=7, n_cars=3)
    c = make_pair(width=160, height=48, seed=8, n_cars=3)
    np.testing.assert_array_equal(a.frame0.left, b.frame0.left)
    np.testing.assert_array_equal(a.frame1.right, b.frame1.right)
    np.testing.assert_array_equal(a.flow, b.flow)
    np.testing.assert_array_equal(a.instances, b.instances)
    assert not np.array_equal(a.frame0.left, c.frame0.left)
    assert not np.array_equal(a.disparity0, c.disparity0)


def test_image_options() -> None:
    p = make_pair(width=96, height=32, seed=1, n_cars=2, colour=False, float_images=True, supersample=2,
                  frame_instances=True, noise_std=0.01)
    assert p.frame0.left.shape == (32, 96) and p.frame0.left.dtype == np.float32
    assert 0.0 <= p.frame0.left.min() and p.frame0.left.max() <= 1.0
    np.testing.assert_array_equal(p.frame0.instances, p.instances)
    np.testing.assert_array_equal(p.frame1.instances, p.instances1)
    cam = kitti_camera(96, 32)
    q = make_pair(camera=cam, seed=1, n_cars=2, colour=False, float_images=True)
    # Same scene, so the ground truth ignores the rendering options.
    np.testing.assert_array_equal(p.disparity0, q.disparity0)
    assert np.median(np.abs(p.frame0.left - q.frame0.left)) < 0.03


def test_no_cars_and_bad_options() -> None:
    p = make_pair(width=64, height=24, seed=0, n_cars=0)
    assert p.object_motions == {} and not p.instances.any()
    with pytest.raises(SyntheticError):
        make_sequence(2, n_cars=2, n_parked=3)
    with pytest.raises(SyntheticError):
        make_sequence(2, camera=kitti_camera(64, 24), width=65)
    with pytest.raises(SyntheticError):
        make_sequence(0)
    with pytest.raises(SyntheticError, match='could not place'):
        make_sequence(2, width=64, height=24, n_cars=30, car_distance=(10.0, 12.0))
