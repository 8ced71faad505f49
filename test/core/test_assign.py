"""Masks that follow the solved motions (core.assign) and the solve stage around them (core.scene)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from drisf_ros.core.assign import AssignConfig, DenseCues, fill_object_disparity, refine_instances, rigid_agreement
from drisf_ros.core.compose import dense_scene_flow, keep_raw_cues, warp_disparity
from drisf_ros.core.geometry import se3_exp
from drisf_ros.core.scene import EGO_INCONSISTENT, NOT_RIGID, EgoCheck, MeasuredBackground, ego_agreement, solve_scene
from drisf_ros.core.sparse_ego import SPARSE_EGO
from drisf_ros.core.solver import SolverConfig
from drisf_ros.synthetic import make_pair
from solver_scenes import cues_from_pair


@pytest.fixture(scope='module')
def pair():
    return make_pair(width=416, height=128, seed=2, n_cars=4, car_distance=(10.0, 22.0))


def _cues(pair) -> tuple[DenseCues, torch.Tensor]:
    raw = cues_from_pair(pair)
    ids = raw.pop('instance_map')
    return DenseCues(**raw), ids


def _moving_car(pair) -> int:
    """The largest car whose motion differs from the background's by > 0.3 m at its pixels."""
    best, best_n = None, 0
    for inst, motion in pair.instance_motions.items():
        if inst == 0:
            continue
        n = int((pair.instances == inst).sum())
        moved = np.linalg.norm((motion - pair.instance_motions[0])[:3, 3])
        if moved > 0.3 and n > best_n:
            best, best_n = inst, n
    assert best is not None, 'the synthetic scene has no moving car'
    return best


def _leaked_mask(truth: torch.Tensor, car: int, *, shrink: bool) -> tuple[np.ndarray, np.ndarray]:
    """(instance map, the car's wrong mask): the car's mask leaking as far as an object may reach
    onto everything to its left; ``shrink`` also drops its lowest ``reach`` rows (the wheels)."""
    ids = truth.numpy()
    exact = ids == car
    _, reach = AssignConfig().scaled(exact.shape[1])
    rows, cols = np.nonzero(exact)
    wrong = exact.copy()
    if shrink:
        wrong[rows.max() - reach + 1:, :] = False
    wrong[rows.min():rows.max() + 1, max(0, cols.min() - reach):cols.min()] = True
    start = np.where(exact, 0, ids)
    start[wrong] = car
    return start, wrong


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_leaked_and_shrunk_mask_snaps_back_to_the_car(pair) -> None:
    cues, truth = _cues(pair)
    car = _moving_car(pair)
    exact = truth.numpy() == car
    # A first mask that misses the car's lowest rows (its wheels: as far as the object may
    # reach) and leaks as far onto everything to its left.
    start, wrong = _leaked_mask(truth, car, shrink=True)
    motions = {i: torch.as_tensor(m, dtype=torch.float64) for i, m in pair.instance_motions.items() if i in (0, car)}
    assert _iou(wrong, exact) < 0.85, _iou(wrong, exact)
    result = refine_instances(cues, torch.as_tensor(start), motions, AssignConfig())
    new, counts = result.instance_map, result.counts
    got = new.numpy() == car
    assert _iou(got, exact) > 0.95, _iou(got, exact)
    assert counts[car] == int(got.sum())


def test_static_structure_is_not_claimed_and_a_parked_object_keeps_its_mask(pair) -> None:
    cues, truth = _cues(pair)
    ids = torch.where(truth == 0, 0, -1)
    patch = torch.zeros_like(ids, dtype=torch.bool)
    patch[10:40, 5:60] = True
    patch &= truth == 0
    ids[patch] = 99  # a patch of the static world, "moving" exactly as the background does
    bg = torch.as_tensor(pair.instance_motions[0], dtype=torch.float64)
    result = refine_instances(cues, ids, {0: bg, 99: bg}, AssignConfig())
    new, counts = result.instance_map, result.counts
    assert torch.equal(new == 99, patch)  # neither grown into the static world nor dissolved
    assert counts[99] == int(patch.sum())


def test_pixels_a_car_encloses_join_it_even_with_the_walls_depth(pair) -> None:
    """A hole in a car's mask whose stereo matched the wall behind (a textureless panel): the car
    takes it back, the hole's depth is marked for filling, and the solve stage gives it the car's
    flow; without ``fill_enclosed`` it keeps the background's motion at the wrong depth."""
    cues, truth = _cues(pair)
    car = _moving_car(pair)
    exact = truth.numpy() == car
    rows, cols = np.nonzero(exact)
    r0, c0 = (rows.min() + rows.max()) // 2, (cols.min() + cols.max()) // 2
    hole = np.zeros_like(exact)
    hole[r0 - 4:r0 + 4, c0 - 6:c0 + 6] = True
    assert (hole & exact).sum() == hole.sum(), 'the hole must lie inside the car'
    hole_t = torch.as_tensor(hole)
    far = float(cues.disparity0[truth == 0].quantile(0.05))
    walled = DenseCues(**{**cues.__dict__, 'disparity0': torch.where(hole_t, far, cues.disparity0)})
    start = torch.where(hole_t, 0, truth)
    motions = {i: torch.as_tensor(m, dtype=torch.float64) for i, m in pair.instance_motions.items() if i in (0, car)}
    result = refine_instances(walled, start, motions, AssignConfig())
    assert bool((result.instance_map[hole_t] == car).all())
    assert result.depth_outliers is not None and torch.equal(result.depth_outliers & hole_t, hole_t)
    assert not bool(result.depth_outliers[~hole_t].any())
    off = refine_instances(walled, start, motions, AssignConfig(fill_enclosed=False))
    assert not bool((off.instance_map[hole_t] == car).any())

    true_flow = torch.as_tensor(np.nan_to_num(pair.flow))[hole_t]
    for config, close in ((AssignConfig(), True), (AssignConfig(fill_enclosed=False), False)):
        dense = solve_scene(cues.camera, start, walled, SolverConfig(), config).dense
        err = (dense.flow_rigid[hole_t] - true_flow).norm(dim=-1)
        assert bool((err < 0.5).all()) == close, (config.fill_enclosed, float(err.max()))
    # D0 stays the stereo's (the method's input); the scene flow there is not known.
    dense = solve_scene(cues.camera, start, walled, SolverConfig(), AssignConfig()).dense
    assert torch.equal(dense.disparity0[hole_t], walled.disparity0[hole_t].to(dense.disparity0.dtype))
    assert not bool(dense.valid[hole_t].any()) and bool(torch.isnan(dense.scene_flow[hole_t]).all())


def test_a_mask_two_pixels_too_wide_is_trimmed_at_its_edge(pair) -> None:
    """The regional window puts an edge up to half its side off the silhouette; the edge band,
    decided again pixel by pixel, takes the mask back to the car's outline."""
    cues, truth = _cues(pair)
    car = _moving_car(pair)
    exact = truth.numpy() == car
    wide = cv2.dilate(exact.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    start = torch.as_tensor(np.where(wide, car, np.where(exact, 0, truth.numpy())))
    motions = {i: torch.as_tensor(m, dtype=torch.float64) for i, m in pair.instance_motions.items() if i in (0, car)}
    extra = {}
    for edge_px in (0, 3):
        got = refine_instances(cues, start, motions, AssignConfig(edge_px=edge_px)).instance_map.numpy() == car
        assert not (exact & ~got).any(), edge_px  # nothing of the car lost either way
        extra[edge_px] = int((got & ~exact).sum())
    assert extra[3] <= 0.4 * extra[0], extra


def _notched(pair, notch_disparity: str) -> tuple[DenseCues, torch.Tensor, torch.Tensor, int]:
    """(cues, start map, notch, car): a 6 x 3 px notch cut into the car's roof edge, its stereo
    a facade's 2.5 times as far as the car (a textureless roof matched behind it) or, ``'front'``,
    at 60 % of the car's distance (a pole before it)."""
    cues, truth = _cues(pair)
    car = _moving_car(pair)
    exact = truth.numpy() == car
    rows, cols = np.nonzero(exact)
    top, mid = rows.min(), (cols.min() + cols.max()) // 2
    notch = np.zeros_like(exact)
    notch[top:top + 3, mid - 3:mid + 3] = True
    notch &= exact
    notch_t = torch.as_tensor(notch)
    car_disparity = cues.disparity0[torch.as_tensor(exact)].median()
    value = 0.4 * car_disparity if notch_disparity == 'wall' else 1.6 * car_disparity
    cues = DenseCues(**{**cues.__dict__, 'disparity0': torch.where(notch_t, value, cues.disparity0),
                        'flow_valid': cues.flow_valid & ~notch_t})
    return cues, torch.where(notch_t, 0, truth), notch_t, car


def test_a_notch_with_the_walls_depth_joins_the_car_but_one_in_front_does_not(pair) -> None:
    """A car's silhouette has no narrow notches: where its roof's stereo matched the wall behind,
    the car takes the notch back (its depth marked for filling); with notch_fraction 0 it does
    not. A notch in front of the car (a pole) is not the car's."""
    cues, start, notch, car = _notched(pair, 'wall')
    motions = {i: torch.as_tensor(m, dtype=torch.float64) for i, m in pair.instance_motions.items() if i in (0, car)}
    assert int(notch.sum()) == 18
    result = refine_instances(cues, start, motions, AssignConfig())
    taken = notch & (result.instance_map == car)
    # The closing rounds the notch's two top corners off (a disc of radius 4 px here): 12 of 18.
    assert int(taken.sum()) >= 12, int(taken.sum())
    assert result.depth_outliers is not None and torch.equal(result.depth_outliers & notch, taken)
    off = refine_instances(cues, start, motions, AssignConfig(notch_fraction=0.0))
    assert not bool((off.instance_map[notch] == car).any())

    cues, start, notch, car = _notched(pair, 'front')
    result = refine_instances(cues, start, motions, AssignConfig())
    assert not bool((result.instance_map[notch] == car).any())


def test_a_given_road_is_the_one_refine_would_compute_and_refine_uses_it(pair) -> None:
    """DenseCues.road (the pipeline computes it with the cues): the same map as refine's own, and
    a road everywhere keeps the wall-depth notch off the car (notches never take road pixels)."""
    from drisf_ros.core.assign import road_pixels

    cues, start, notch, car = _notched(pair, 'wall')
    motions = {i: torch.as_tensor(m, dtype=torch.float64) for i, m in pair.instance_motions.items() if i in (0, car)}
    road = torch.as_tensor(road_pixels(cues.camera, cues.disparity0.numpy(), cues.valid0.numpy(), AssignConfig()))
    assert 0.05 < float(road.float().mean()) < 0.95
    computed = refine_instances(cues, start, motions, AssignConfig())
    given = refine_instances(replace(cues, road=road), start, motions, AssignConfig())
    assert torch.equal(given.instance_map, computed.instance_map)
    assert int((computed.instance_map[notch] == car).sum()) >= 12
    everywhere = refine_instances(replace(cues, road=torch.ones_like(road)), start, motions, AssignConfig())
    assert not bool((everywhere.instance_map[notch] == car).any())



def test_the_compiled_road_band_is_numpy_s(pair, monkeypatch) -> None:
    """road_pixels' last step (fused.road_band) against numpy's, to the pixel: a synthetic road
    scene, and one with no depth (0 and NaN), infinite depth and depths on the band's edge."""
    from drisf_ros.core import fused
    from drisf_ros.core.assign import road_pixels

    cues, _ = _cues(pair)
    d0 = cues.disparity0.numpy().astype(np.float32)
    rng = np.random.default_rng(1)
    holes = d0.copy()
    holes[rng.random(d0.shape) < 0.1] = 0.0
    holes[rng.random(d0.shape) < 0.05] = np.nan
    holes[rng.random(d0.shape) < 0.05] = np.float32(1e-30)  # depth past any float32
    cases = [(d0, cues.valid0.numpy()), (holes, rng.random(d0.shape) < 0.9)]
    got = [road_pixels(cues.camera, d, v, AssignConfig()) for d, v in cases]
    assert fused.road_band(d0, np.ones(d0.shape, bool), np.zeros(d0.shape[1], np.float32),
                           np.zeros(d0.shape[0], np.float32), 1.0, 1.0, 0.0, 1.0) is not None  # the kernel serves here
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    want = [road_pixels(cues.camera, d, v, AssignConfig()) for d, v in cases]
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    assert 0.05 < got[0].mean() < 0.95 and got[1].any()
    # On the band's edge: depths whose distance to the plane is the tolerance, one float32 step
    # either side.
    h, w = 4, 6
    ray_x, ray_y = np.zeros(w, np.float32), np.zeros(h, np.float32)
    tol = np.float32(0.25)
    z = np.array([np.nextafter(tol, np.float32(0)), tol, np.nextafter(tol, np.float32(1))], np.float32)
    disp = np.tile(np.float32(2.0) / z, (h, 2))  # z = fxb / D with fxb 2, ray 1, offset 0
    monkeypatch.delenv('DRISF_KERNEL')
    band = fused.road_band(disp, np.ones((h, w), bool), ray_x, ray_y, 1.0, 2.0, 0.0, float(tol))
    ref = np.abs(np.float32(2.0) / disp * ((ray_x[None, :] + ray_y[:, None]) + np.float32(1.0)) - np.float32(0.0)) < tol
    np.testing.assert_array_equal(band, ref)
    assert ref.any() and not ref.all()

def test_refine_needs_the_background_motion(pair) -> None:
    cues, truth = _cues(pair)
    with pytest.raises(ValueError, match='background motion'):
        refine_instances(cues, truth, {1: torch.eye(4, dtype=torch.float64)}, AssignConfig())


def test_rigid_agreement_counts_kitti_inliers() -> None:
    flow = torch.zeros(4, 5, 2, dtype=torch.float64)
    flow[..., 0] = 100.0
    rigid = flow.clone()
    rigid[0, :, 0] += 4.0   # 4 px off a 100 px flow: within 5 %, an inlier
    rigid[1, :, 0] += 10.0  # 10 px off: an outlier
    mask = torch.ones(4, 5, dtype=torch.bool)
    mask[3] = False
    share, n = rigid_agreement(rigid, flow, mask)
    assert n == 15
    assert share == pytest.approx(10 / 15)
    assert rigid_agreement(rigid, flow, torch.zeros_like(mask)) == (0.0, 0)


def test_keep_raw_cues_gives_the_measured_flow_and_warped_d1(pair) -> None:
    cues, truth = _cues(pair)
    from drisf_ros.core.solver import solve_frame
    sol = solve_frame(camera=cues.camera, instance_map=truth, disparity0=cues.disparity0, valid0=cues.valid0,
                      disparity1=cues.disparity1, valid1=cues.valid1, flow=cues.flow, flow_valid=cues.flow_valid,
                      grey0=cues.grey0, grey1=cues.grey1, config=SolverConfig())
    dense = dense_scene_flow(cues.camera, sol, truth, cues.disparity0, cues.valid0)
    fake_flow = cues.flow + 7.0
    raw = torch.zeros_like(truth, dtype=torch.bool)
    raw[20:40, 100:200] = True
    out = keep_raw_cues(cues.camera, dense, raw, cues.disparity1, cues.valid1, fake_flow)
    assert torch.equal(out.raw_kept, raw)
    fin = torch.isfinite(out.flow_rigid).all(-1)
    assert torch.allclose(out.flow_rigid[raw & fin], fake_flow[raw & fin])
    assert torch.equal(out.flow_rigid[~raw].nan_to_num(-1), dense.flow_rigid[~raw].nan_to_num(-1))
    warped = warp_disparity(cues.disparity1, cues.valid1, fake_flow)
    ok = raw & torch.isfinite(warped)
    assert torch.allclose(out.disparity_warp[ok], warped[ok])
    assert bool((out.motion_source[raw] == -1).all())
    # In place: the same maps, written into dense's own (which the copy above left as they were).
    assert not bool((dense.motion_source[raw] == -1).any())
    mine = replace(dense)
    in_place = keep_raw_cues(cues.camera, mine, raw, cues.disparity1, cues.valid1, fake_flow, in_place=True)
    assert in_place.scene_flow is mine.scene_flow and in_place.motion_source is mine.motion_source
    for name in ('disparity_warp', 'flow_rigid', 'scene_flow', 'valid', 'motion_source', 'raw_kept'):
        assert torch.equal(getattr(in_place, name).nan_to_num(-9), getattr(out, name).nan_to_num(-9)), name


def test_object_holes_get_depth_from_the_object_only() -> None:
    d = torch.full((20, 30), 10.0, dtype=torch.float64)
    d[:, 15:] = 40.0  # the background next to the object is much nearer
    valid = torch.ones(20, 30, dtype=torch.bool)
    ids = torch.zeros(20, 30, dtype=torch.long)
    ids[5:15, 2:15] = 3
    valid[8:12, 6:10] = False  # a stereo hole inside the object
    filled, where = fill_object_disparity(d, valid, ids)
    assert bool(where[8:12, 6:10].all()) and int(where.sum()) == 16
    assert torch.allclose(filled[8:12, 6:10], torch.full((4, 4), 10.0, dtype=torch.float64))


def test_a_non_rigid_instance_keeps_its_raw_cues(pair) -> None:
    cues, truth = _cues(pair)
    car = _moving_car(pair)
    # Bend the car: each third of its columns moves by a different extra flow (not one rigid motion).
    mask = truth == car
    cols = torch.nonzero(mask)[:, 1]
    lo, hi = int(cols.min()), int(cols.max())
    bent = cues.flow.clone()
    third = (hi - lo + 1) / 3
    for k, shift in enumerate((0.0, 9.0, -9.0)):
        part = mask.clone()
        part[:, : lo + int(k * third)] = False
        part[:, lo + int((k + 1) * third):] = False
        bent[part, 0] += shift
    bent_cues = DenseCues(**{**cues.__dict__, 'flow': bent})
    scene = solve_scene(cues.camera, truth, bent_cues, SolverConfig(), AssignConfig(enabled=False))
    status = {s.instance_id: s for s in scene.solution.statuses}[car]
    assert car in scene.raw_objects, scene.explained
    assert status.reason == NOT_RIGID and not status.ok
    assert scene.explained[car] < 0.5
    assert bool(scene.dense.raw_kept[mask].all())
    fin = mask & torch.isfinite(scene.dense.flow_rigid).all(-1)
    assert torch.allclose(scene.dense.flow_rigid[fin], bent[fin])


def test_a_rigid_scene_keeps_every_motion(pair) -> None:
    cues, truth = _cues(pair)
    scene = solve_scene(cues.camera, truth, cues, SolverConfig(), AssignConfig())
    assert scene.raw_objects == []
    moving = [s for s in scene.solution.statuses if s.instance_id > 0 and s.reason == 'ok']
    assert moving, [s.reason for s in scene.solution.statuses]
    assert all(scene.explained[s.instance_id] > 0.9 for s in moving), scene.explained
    # The ego check passed, and by a wide margin: the motion explains the images, no motion does not.
    assert scene.ego is not None and scene.ego.consistent(EgoCheck())
    assert scene.ego.residual < 0.5 * scene.ego.still_residual, scene.ego


def test_ego_agreement_compares_the_motion_with_standing_still() -> None:
    rng = np.random.default_rng(0)
    grey0 = torch.from_numpy(rng.random((40, 60))).float()
    grey1 = torch.roll(grey0, shifts=4, dims=1)  # everything moved 4 px right
    mask = torch.ones(40, 60, dtype=torch.bool)
    mask[:, :8] = False
    shift = torch.zeros(40, 60, 2)
    shift[..., 0] = 4.0
    right = ego_agreement(grey0, grey1, shift, mask)
    assert right.residual == pytest.approx(0.0, abs=1e-6) and right.consistent(EgoCheck())
    still = ego_agreement(grey0, grey1, torch.zeros(40, 60, 2), mask)
    assert still.residual == pytest.approx(still.still_residual, abs=1e-5) and still.residual > 0.2
    assert not still.consistent(EgoCheck())
    parked = ego_agreement(grey0, grey0.clone(), torch.zeros(40, 60, 2), mask)  # a car standing still
    assert parked.residual == 0.0 and parked.consistent(EgoCheck())
    assert ego_agreement(grey0, grey1, shift, torch.zeros_like(mask)).pixels == 0


def test_two_sets_with_nothing_in_common_fail_the_ego_check(pair) -> None:
    cues, truth = _cues(pair)
    # t1's image from another street: the flow and disparities still say the car moved as before.
    unrelated = _cues(make_pair(width=416, height=128, seed=9, n_cars=2))[0].grey1
    scene = solve_scene(cues.camera, truth, DenseCues(**{**cues.__dict__, 'grey1': unrelated}), SolverConfig(),
                        AssignConfig(enabled=False))
    bg = {s.instance_id: s for s in scene.solution.statuses}[0]
    assert (bg.ok, bg.reason) == (False, EGO_INCONSISTENT), scene.ego
    assert not bool(scene.dense.valid[truth == 0].any())  # no rigid output from a rejected motion
    off = solve_scene(cues.camera, truth, DenseCues(**{**cues.__dict__, 'grey1': unrelated}), SolverConfig(),
                      AssignConfig(enabled=False), ego_check=EgoCheck(enabled=False))
    assert off.ego is None and {s.instance_id: s for s in off.solution.statuses}[0].reason != EGO_INCONSISTENT


def test_an_object_that_only_follows_a_wrong_flow_is_static(pair) -> None:
    # A patch of the static world whose flow is wrong in the way a smeared flow is (it moves like
    # a car): its own motion fits that flow, but brightness and t1 disparity side with the background.
    cues, truth = _cues(pair)
    patch = torch.zeros_like(truth, dtype=torch.bool)
    patch[60:100, 20:90] = True
    patch &= truth == 0
    ids = truth.clone()
    ids[patch] = 42
    wrong = cues.flow.clone()
    wrong[patch, 0] += 6.0
    scene = solve_scene(cues.camera, ids, DenseCues(**{**cues.__dict__, 'flow': wrong}), SolverConfig(), AssignConfig())
    status = {s.instance_id: s for s in scene.solution.statuses}[42]
    assert status.reason == 'static', status
    bg = scene.solution.index_of(0)
    assert torch.equal(scene.solution.motions[scene.solution.index_of(42)], scene.solution.motions[bg])


def test_the_resolve_solves_again_only_the_objects_whose_masks_changed(pair, monkeypatch) -> None:
    from drisf_ros.core import scene as scene_module
    from drisf_ros.core.solver import solve_frame

    cues, truth = _cues(pair)
    car = _moving_car(pair)
    start = torch.as_tensor(_leaked_mask(truth, car, shrink=False)[0])  # leaks to its left
    kwargs = {k: getattr(cues, k) for k in ('disparity0', 'valid0', 'disparity1', 'valid1', 'flow', 'flow_valid', 'grey0', 'grey1')}
    first = solve_frame(camera=cues.camera, instance_map=start, config=SolverConfig(), **kwargs)
    calls: list[dict] = []

    def spy(**kw):
        calls.append(kw)
        return solve_frame(**kw)

    monkeypatch.setattr(scene_module, 'solve_frame', spy)
    scene = solve_scene(cues.camera, start, cues, SolverConfig(), AssignConfig())
    assert scene.timings_ms['resolve'] > 0 and not torch.equal(scene.instance_map, start)
    sol = scene.solution
    # The re-solve has no background of its own: its objects' unturned hypotheses get the solved
    # background's rotation.
    assert len(calls) == 2 and calls[0]['instance_ids'] is None and car in calls[1]['instance_ids']
    assert calls[0]['background_rotation'] is None
    torch.testing.assert_close(calls[1]['background_rotation'], first.motions[first.index_of(0)][:3, :3])
    # The background kept its first solution exactly; the leaked car was solved again.
    assert torch.equal(sol.motions[sol.index_of(0)], first.motions[first.index_of(0)])
    assert not torch.equal(sol.motions[sol.index_of(car)], first.motions[first.index_of(car)])
    errors = {i: np.linalg.norm(sol.motions[sol.index_of(i)].numpy()[:3, 3] - pair.instance_motions[i][:3, 3]) for i in (0, car)}
    assert errors[car] < 0.05 and errors[0] < 0.01, errors
    assert sorted(sol.instance_ids) == sorted(int(i) for i in torch.unique(scene.instance_map).tolist())


def test_background_pixels_without_depth_keep_their_measured_flow(pair) -> None:
    cues, truth = _cues(pair)
    h, w = truth.shape
    hole = torch.zeros(h, w, dtype=torch.bool)
    hole[h // 8: h // 3, w // 16: w // 4] = True
    hole &= truth == 0
    checked = hole.clone()
    checked[:, w // 6:] = False  # the left part of the hole passed the forward-backward check
    unchecked = hole & ~checked
    holed = DenseCues(**{**cues.__dict__, 'valid0': cues.valid0 & ~hole, 'flow_valid': cues.flow_valid & ~unchecked})
    scene = solve_scene(cues.camera, truth, holed, SolverConfig(), AssignConfig())
    dense = scene.dense
    assert int(checked.sum()) > 100 and int(unchecked.sum()) > 100
    assert torch.equal(dense.flow_rigid[checked], holed.flow[checked].to(dense.flow_rigid.dtype))
    assert bool(dense.raw_kept[checked].all()) and bool((dense.motion_source[checked] == -1).all())
    # Without depth there is no scene flow, and a flow that failed its check is not used.
    assert not bool(dense.valid[hole].any()) and bool(torch.isnan(dense.scene_flow[hole]).all())
    assert bool(torch.isnan(dense.flow_rigid[unchecked]).all()) and not bool(dense.raw_kept[unchecked].any())
    assert scene.raw_objects == []
    off = solve_scene(cues.camera, truth, holed, SolverConfig(), AssignConfig(raw_flow_without_depth=False)).dense
    assert bool(torch.isnan(off.flow_rigid[hole]).all()) and not bool(off.raw_kept[hole].any())


def _measured(pair, offset: float = 0.0) -> MeasuredBackground:
    """The background's true motion (or one ``offset`` m off sideways) as a measurement."""
    truth = torch.as_tensor(np.linalg.inv(pair.ego_motion))
    motion = se3_exp(torch.tensor([offset, 0, 0, 0, 0, 0], dtype=torch.float64)) @ truth
    return MeasuredBackground(motion, torch.eye(6, dtype=torch.float64) * 1e-4, 300, 250)


def test_a_measured_background_stands_in_where_the_ego_check_rejects_the_solve(pair) -> None:
    cues, truth = _cues(pair)
    unrelated = _cues(make_pair(width=416, height=128, seed=9, n_cars=2))[0].grey1
    measured = _measured(pair, offset=0.02)
    scene = solve_scene(cues.camera, truth, DenseCues(**{**cues.__dict__, 'grey1': unrelated}), SolverConfig(),
                        AssignConfig(enabled=False), measured_background=measured)
    bg = scene.solution.index_of(0)
    status = scene.solution.statuses[bg]
    assert (status.ok, status.reason, status.points, status.inliers) == (True, SPARSE_EGO, 300, 250)
    torch.testing.assert_close(scene.solution.motions[bg], measured.motion)
    torch.testing.assert_close(scene.solution.covariances[bg], measured.covariance)
    # The background's dense outputs are that motion's.
    assert bool(scene.dense.valid[truth == 0].any())


def test_a_measured_background_stands_in_where_the_solve_has_no_points(pair) -> None:
    cues, truth = _cues(pair)
    no_flow = DenseCues(**{**cues.__dict__, 'flow_valid': cues.flow_valid & (truth != 0)})  # no background flow at all
    plain = solve_scene(cues.camera, truth, no_flow, SolverConfig(), AssignConfig(enabled=False))
    assert not plain.solution.statuses[plain.solution.index_of(0)].ok
    scene = solve_scene(cues.camera, truth, no_flow, SolverConfig(), AssignConfig(enabled=False),
                        measured_background=_measured(pair))
    status = scene.solution.statuses[scene.solution.index_of(0)]
    assert status.ok and status.reason == SPARSE_EGO and scene.ego is None  # not judged by the photometric check
    # The cars are solved as without it; with the background known, the parked ones are found static.
    for inst in scene.solution.instance_ids:
        if inst > 0:
            got, alone = scene.solution.statuses[scene.solution.index_of(inst)], plain.solution.statuses[plain.solution.index_of(inst)]
            assert got.ok == alone.ok and got.reason in (alone.reason, 'static')
            if got.reason != 'static':
                torch.testing.assert_close(scene.solution.motions[scene.solution.index_of(inst)],
                                           plain.solution.motions[plain.solution.index_of(inst)])


def test_the_compiled_motion_costs_are_the_eager_ones(pair, monkeypatch) -> None:
    """assign._costs by core/fused_layout.c against its eager code, to the bit: pixels gathered
    one by one and as a box, under the true motion and under ones that send points behind the
    camera and out of the image, with NaN and infinite flows and t1 disparities, invalid flags;
    and refine_instances decides the same with either."""
    from drisf_ros.core import assign
    from drisf_ros.core.assign import _costs, _costs_eager, _Pixels

    raw = cues_from_pair(pair, torch.float32)  # the kernel's dtype (the other tests solve in float64)
    ids = raw.pop('instance_map')
    cues = DenseCues(**raw)
    gen = torch.Generator().manual_seed(12)
    h, w = cues.disparity0.shape
    flow = cues.flow.clone()
    flow[torch.rand(h, w, generator=gen) < 0.03] = float('nan')
    flow[torch.rand(h, w, generator=gen) < 0.01] = float('inf')
    d1 = cues.disparity1.clone()
    d1[torch.rand(h, w, generator=gen) < 0.03] = float('nan')
    d1[torch.rand(h, w, generator=gen) < 0.01] = float('inf')
    hostile = replace(cues, flow=flow, disparity1=d1, valid1=cues.valid1 & (torch.rand(h, w, generator=gen) > 0.1))
    rows, cols = torch.randint(0, h, (5000,), generator=gen), torch.randint(0, w, (5000,), generator=gen)
    background = torch.as_tensor(pair.instance_motions[0], dtype=torch.float32)
    behind = background.clone()
    behind[2, 3] -= 25.0  # most points behind the camera
    aside = background.clone()
    aside[0, 3] += 12.0  # most targets off the image
    cfg = AssignConfig()
    for px in (_Pixels.at(hostile, rows, cols), _Pixels.of_box(hostile, slice(10, 90), slice(30, 300))):
        for motion in (background, behind, aside):
            got, want = _costs(hostile, px, motion, cfg), _costs_eager(hostile, px, motion, cfg)
            assert torch.equal(got.view(torch.int32), want.view(torch.int32))
            assert 0.05 < float((want == 0.5 * (1 + 1 + 0.5) / 2.5).float().mean()) < 1.0 or motion is background
    # An image of under four pixels (the kernel reads the t1 flags as 32-bit words), standing still.
    strip = DenseCues(cues.camera, *(getattr(hostile, f)[100:101, 400:403].contiguous() for f in (
        'disparity0', 'valid0', 'disparity1', 'valid1', 'flow', 'flow_valid', 'grey0', 'grey1')))
    strip = replace(strip, valid1=torch.tensor([[True, False, True]]))
    px = _Pixels.of_box(strip, slice(0, 1), slice(0, 3))
    got, want = _costs(strip, px, torch.eye(4), cfg), _costs_eager(strip, px, torch.eye(4), cfg)
    assert torch.equal(got.view(torch.int32), want.view(torch.int32))
    car = _moving_car(pair)
    start, _ = _leaked_mask(ids, car, shrink=False)
    motions = {k: torch.as_tensor(m, dtype=torch.float32) for k, m in pair.instance_motions.items()}
    compiled = refine_instances(cues, torch.as_tensor(start), motions, cfg)
    monkeypatch.setattr(assign, '_costs', _costs_eager)
    eager = refine_instances(cues, torch.as_tensor(start), motions, cfg)
    assert torch.equal(compiled.instance_map, eager.instance_map) and compiled.counts == eager.counts



def test_the_compiled_motion_costs_treat_a_point_exactly_on_the_hidden_bound_as_seen(pair) -> None:
    """A point is hidden at t1 only when the disparity there is nearer by more than disparity_px:
    on the bound itself (d1 - predicted == disparity_px exactly, in float32) its disparity and
    brightness still count. Built so that many pixels sit exactly on the bound, the compiled
    costs must be the eager ones there too (a `>` turned into `>=` in either fails this)."""
    from drisf_ros.core.assign import _costs, _costs_eager, _Pixels, rigid_flow

    raw = cues_from_pair(pair, torch.float32)
    raw.pop('instance_map')
    cues = DenseCues(**raw)
    h, w = cues.disparity0.shape
    cfg = AssignConfig()
    motion = torch.as_tensor(pair.instance_motions[0], dtype=torch.float32)
    px = _Pixels.of_box(cues, slice(0, h), slice(0, w))
    pred, pred_disp, front = rigid_flow(cues.camera, motion, px.x0, px.u, px.v)
    target = torch.stack([px.u, px.v], dim=-1) + pred
    tu = target[..., 0].nan_to_num(0.0).round().clamp(0, w - 1).long()
    tv = target[..., 1].nan_to_num(0.0).round().clamp(0, h - 1).long()
    usable = px.ok0 & front & (target[..., 0] >= 0) & (target[..., 0] <= w - 1) & (target[..., 1] >= 0) \
        & (target[..., 1] <= h - 1) & (pred_disp >= 2.0) & (pred_disp < 1e6)
    # Each t1 pixel that one usable point lands on (alone) gets exactly that point's predicted
    # disparity plus disparity_px; the point is then on the bound where the float32 sum is exact.
    flat = (tv * w + tu)[usable]
    counts = torch.bincount(flat, minlength=h * w)
    alone = usable & (counts[(tv * w + tu).clamp(0, h * w - 1)] == 1)
    d1 = cues.disparity1.clone()
    d1[tv[alone], tu[alone]] = pred_disp[alone] + np.float32(cfg.disparity_px)
    on_bound = alone & (d1[tv, tu] - pred_disp == np.float32(cfg.disparity_px))
    assert int(on_bound.sum()) > 500
    hostile = replace(cues, disparity1=d1, valid1=torch.ones_like(cues.valid1))
    got, want = _costs(hostile, px, motion, cfg), _costs_eager(hostile, px, motion, cfg)
    assert torch.equal(got.view(torch.int32), want.view(torch.int32))
    # Seen on the bound: the disparity term costs |predicted - d1| / disparity_px = 1, not the 0.5
    # of a hidden point, so these pixels cost more than they would hidden.
    hidden_cost = _costs_eager(replace(hostile, disparity1=d1 + 1.0), px, motion, cfg)
    assert bool((want[on_bound] > hidden_cost[on_bound]).all())


def test_is_one_of_matches_numpys_isin_for_few_and_many_ids():
    from drisf_ros.core.assign import _is_one_of

    rng = np.random.default_rng(4)
    for dtype in (np.int64, np.int32):
        ids = rng.integers(-3, 60, (37, 53)).astype(dtype)
        for wanted in ([], [0], [5, 7, 99], list(range(0, 60, 3)), [-3, 2]):
            got = _is_one_of(ids, wanted)
            assert got.dtype == bool and got.shape == ids.shape
            np.testing.assert_array_equal(got, np.isin(ids, wanted))


def test_object_boxes_are_each_ids_bounding_box(monkeypatch):
    from drisf_ros.core.assign import bounding_box, object_boxes

    rng = np.random.default_rng(4)
    ids = rng.integers(-1, 6, (40, 70)).astype(np.int64)
    ids[ids == 3] = 0  # id 3 is wanted but holds no pixel
    ids[5, 60] = 9
    wanted = [1, 2, 3, 4, 5, 9, 0, -1]
    expected = {k: bounding_box(ids == k, 0) for k in wanted if k > 0 and (ids == k).any()}
    assert set(expected) == {1, 2, 4, 5, 9} and expected[9] == (slice(5, 6), slice(60, 61))
    for dtype in (np.int64, np.int32):
        assert object_boxes(ids.astype(dtype), wanted) == expected
    monkeypatch.setenv('DRISF_KERNEL', 'eager')  # a pass per id then
    assert object_boxes(ids, wanted) == expected
    assert object_boxes(ids, [1 << 20]) == {}
