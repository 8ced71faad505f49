"""KITTI Scene Flow 2015 metrics on constructed cases with known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drisf_ros.core.geometry import StereoCamera
from drisf_ros.eval import kitti
from drisf_ros.eval.metrics import (
    MetricsError,
    SceneFlowEstimate,
    SceneFlowScores,
    frame_scores,
    interpolate_background,
    rigid_motion_errors,
)

H, W = 10, 20


def disp_gt(value: float = 50.0, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    v = np.ones((H, W), bool) if valid is None else valid
    d = np.where(v, value, 0.0).astype(np.float32)
    return d, v


def flow_gt(u: float = 30.0, v: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    f = np.zeros((H, W, 2), np.float32)
    f[..., 0], f[..., 1] = u, v
    return f, np.ones((H, W), bool)


def full_gt() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {'disp_occ_0': disp_gt(50.0), 'disp_occ_1': disp_gt(40.0), 'flow_occ': flow_gt()}


def perfect(gt: dict) -> SceneFlowEstimate:
    return SceneFlowEstimate(disp0=gt['disp_occ_0'][0].copy(), disp1=gt['disp_occ_1'][0].copy(), flow=gt['flow_occ'][0].copy())


# ---------------------------------------------------------------- a literal port of the devkit's loops


def devkit_interpolate(values: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Line-by-line port of DisparityImage/FlowImage::interpolateBackground (per channel min)."""
    vals = values.astype(np.float32).copy().reshape(values.shape[0], values.shape[1], -1)
    ok = valid.copy()
    h, w = ok.shape
    for v in range(h):
        count = 0
        for u in range(w):
            if ok[v, u]:
                if count >= 1:
                    u1, u2 = u - count, u - 1
                    if u1 > 0 and u2 < w - 1:
                        ipol = np.minimum(vals[v, u1 - 1], vals[v, u2 + 1])
                        for uc in range(u1, u2 + 1):
                            vals[v, uc] = ipol
                            ok[v, uc] = True
                count = 0
            else:
                count += 1
        for u in range(w):
            if ok[v, u]:
                vals[v, :u] = vals[v, u]
                ok[v, :u] = True
                break
        for u in range(w - 1, -1, -1):
            if ok[v, u]:
                vals[v, u + 1 :] = vals[v, u]
                ok[v, u + 1 :] = True
                break
    for u in range(w):
        for v in range(h):
            if ok[v, u]:
                vals[:v, u] = vals[v, u]
                ok[:v, u] = True
                break
        for v in range(h - 1, -1, -1):
            if ok[v, u]:
                vals[v + 1 :, u] = vals[v, u]
                ok[v + 1 :, u] = True
                break
    return vals.reshape(values.shape), ok


# ---------------------------------------------------------------- interpolation


def test_interpolation_row_runs_take_the_smaller_neighbour() -> None:
    n = np.nan
    values = np.array([[5, n, n, 3, n, 7, n], [n, n, 4, n, 6, n, n]], np.float32)
    filled = interpolate_background(values, np.isfinite(values))
    np.testing.assert_array_equal(filled, [[5, 3, 3, 3, 3, 7, 7], [4, 4, 4, 4, 6, 6, 6]])


def test_interpolation_columns_and_unreachable_rows() -> None:
    n = np.nan
    values = np.array(
        [
            [n, n, n],  # above the first valid row: copies it
            [n, 2, n],
            [n, n, n],  # between valid rows: the devkit leaves it alone
            [1, n, 9],
            [n, n, n],  # below the last valid row: copies it
        ],
        np.float32,
    )
    filled = interpolate_background(values, np.isfinite(values), invalid_value=-1.0)
    np.testing.assert_array_equal(filled, [[2, 2, 2], [2, 2, 2], [-1, -1, -1], [1, 1, 9], [1, 1, 9]])
    empty = interpolate_background(np.zeros((2, 3)), np.zeros((2, 3), bool), invalid_value=-1.0)
    np.testing.assert_array_equal(empty, -np.ones((2, 3)))


def test_interpolation_flow_channels_separately() -> None:
    flow = np.zeros((1, 3, 2), np.float32)
    flow[0, 0] = (1.0, 9.0)
    flow[0, 2] = (4.0, -2.0)
    valid = np.array([[True, False, True]])
    np.testing.assert_array_equal(interpolate_background(flow, valid)[0, 1], [1.0, -2.0])


@pytest.mark.parametrize('seed', range(6))
def test_interpolation_matches_the_devkit_loops(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = rng.integers(1, 9), rng.integers(1, 12)
    values = rng.normal(size=(h, w, 2)).astype(np.float32)
    valid = rng.random((h, w)) < rng.uniform(0.05, 0.9)
    valid[rng.integers(0, h)] = False  # an all-invalid row somewhere
    ref, ref_ok = devkit_interpolate(values, valid)
    got = interpolate_background(values, valid, invalid_value=123.0)
    np.testing.assert_array_equal(got[ref_ok], ref[ref_ok])
    assert np.all(got[~ref_ok] == 123.0)
    got1 = interpolate_background(values[..., 0], valid, invalid_value=123.0)
    np.testing.assert_array_equal(got1[ref_ok], ref[..., 0][ref_ok])


# ---------------------------------------------------------------- outliers


def test_perfect_estimate_scores_zero() -> None:
    gt = full_gt()
    s = frame_scores(perfect(gt), gt)
    for m in ('D1', 'D2', 'Fl', 'SF'):
        assert s[f'{m}-all'] == 0.0 and s[f'est/{m}-all'] == 0.0 and s[f'density/{m}'] == 100.0
    for m in ('D1', 'D2', 'Fl'):
        assert s[f'EPE/{m}'] == 0.0
    assert 'D1-bg' not in s and 'noc/D1-all' not in s
    assert s['frames'] == 1.0


def test_known_fraction_off_by_ten_pixels() -> None:
    gt = full_gt()
    est = perfect(gt)
    est.disp0[:3, :] += 10.0  # 3 of 10 rows: 30 %
    est.flow[:, :5, 0] += 10.0  # 5 of 20 columns: 25 %
    s = frame_scores(est, gt)
    assert s['D1-all'] == pytest.approx(30.0)
    assert s['EPE/D1'] == pytest.approx(3.0)
    assert s['D2-all'] == 0.0
    assert s['Fl-all'] == pytest.approx(25.0)
    assert s['EPE/Fl'] == pytest.approx(2.5)
    # SF: union of the two sets: 60 + 50 - 15 = 95 of 200.
    assert s['SF-all'] == pytest.approx(47.5)


@pytest.mark.parametrize(
    ('gt_value', 'error', 'outlier'),
    [
        (100.0, 4.0, False),   # 4 px > 3 px but 4 % < 5 %
        (20.0, 3.5, True),     # 3.5 px and 17.5 %
        (10.0, 3.0, False),    # exactly 3 px is not > 3 px
        (80.0, 3.875, False),  # > 3 px but 4.84 % < 5 %
        (60.0, 3.125, True),   # > 3 px and 5.2 %
        (100.0, 5.5, True),    # 5.5 %
    ],
)
def test_disparity_outlier_thresholds(gt_value: float, error: float, outlier: bool) -> None:
    gt = {'disp_occ_0': disp_gt(gt_value)}
    for sign in (1.0, -1.0):
        est = SceneFlowEstimate(disp0=gt['disp_occ_0'][0] + np.float32(sign * error))
        assert frame_scores(est, gt)['D1-all'] == (100.0 if outlier else 0.0)


def test_threshold_cases_spelled_out() -> None:
    gt = {'disp_occ_0': disp_gt(100.0)}
    assert frame_scores(SceneFlowEstimate(disp0=gt['disp_occ_0'][0] + 4.0), gt)['D1-all'] == 0.0
    gt = {'disp_occ_0': disp_gt(20.0)}
    assert frame_scores(SceneFlowEstimate(disp0=gt['disp_occ_0'][0] - 3.5), gt)['D1-all'] == 100.0


def test_flow_threshold_uses_end_point_error_against_true_length() -> None:
    gt = {'flow_occ': flow_gt(60.0, 80.0)}  # |f| = 100
    est = gt['flow_occ'][0].copy()
    est[..., 0] += 2.4
    est[..., 1] += 3.2  # EPE 4 px = 4 %
    assert frame_scores(SceneFlowEstimate(flow=est), gt)['Fl-all'] == 0.0
    gt = {'flow_occ': flow_gt(12.0, 16.0)}  # |f| = 20
    est = gt['flow_occ'][0].copy()
    est[..., 1] -= 3.5
    s = frame_scores(SceneFlowEstimate(flow=est), gt)
    assert s['Fl-all'] == 100.0 and s['EPE/Fl'] == pytest.approx(3.5)


def test_invalid_ground_truth_is_ignored() -> None:
    valid = np.ones((H, W), bool)
    valid[:, :10] = False
    gt = {'disp_occ_0': disp_gt(50.0, valid)}
    est = np.full((H, W), 50.0, np.float32)
    est[:, :10] = 500.0  # wrong only where the GT is invalid
    est[0, 15] = 1.0     # one wrong valid pixel of 100
    s = frame_scores(SceneFlowEstimate(disp0=est), gt)
    assert s['D1-all'] == pytest.approx(1.0)
    assert s['EPE/D1'] == pytest.approx(0.49)


def test_missing_estimates_are_interpolated_before_scoring() -> None:
    gt = {'disp_occ_0': disp_gt(50.0)}
    est = np.full((H, W), 50.0, np.float32)
    valid = np.ones((H, W), bool)
    # Row 0: a hole between 50 and 20 takes min = 20 -> outlier; row 1: a hole between 50s -> fine.
    est[0, 10] = 20.0
    valid[0, 4:10] = False
    valid[1, 4:10] = False
    est[0, 4:10] = est[1, 4:10] = -999.0  # what sits under invalid pixels must not matter
    s = frame_scores(SceneFlowEstimate(disp0=est, disp0_valid=valid), gt)
    assert s['D1-all'] == pytest.approx(100.0 * 7 / 200)   # 6 filled + the 20 itself
    assert s['est/D1-all'] == pytest.approx(100.0 * 1 / 188)
    assert s['density/D1'] == pytest.approx(100.0 * 188 / 200)


def test_no_valid_estimate_at_all_counts_everything_wrong() -> None:
    gt = {'disp_occ_0': disp_gt(50.0)}
    s = frame_scores(SceneFlowEstimate(disp0=np.zeros((H, W)), disp0_valid=np.zeros((H, W), bool)), gt)
    assert s['D1-all'] == 100.0 and s['density/D1'] == 0.0 and s['est/D1-all'] == 0.0
    assert s['EPE/D1'] == pytest.approx(51.0)  # the devkit's -1 placeholder


def test_scene_flow_combination_and_est_keyed_on_d0() -> None:
    gt = full_gt()
    v = np.ones((H, W), bool)
    v[9, :] = False  # one row without flow GT: not part of SF
    gt['flow_occ'] = (np.where(v[..., None], gt['flow_occ'][0], 0.0).astype(np.float32), v)
    est = perfect(gt)
    est.disp0[0, :4] += 10   # D1 outliers: (0, 0..3)
    est.disp1[0, 2:6] -= 10  # D2 outliers: (0, 2..5)
    est.flow[1, :3] += 10    # Fl outliers: (1, 0..2)
    est.disp0[9, :] += 10    # outside the SF mask
    d1_valid = np.ones((H, W), bool)
    d1_valid[1, 5:15] = False  # D2 holes (filled from 40 px neighbours) do not change SF's est mask
    est.disp1_valid = d1_valid
    est.disp1[1, 5:15] = 0.0
    s = frame_scores(est, gt)
    # Union over rows 0..8: row 0 columns 0..5 and row 1 columns 0..2 = 9 of 180 pixels.
    assert s['SF-all'] == pytest.approx(100.0 * 9 / 180)
    assert s['D1-all'] == pytest.approx(100.0 * 24 / 200)
    assert s['density/SF'] == 100.0
    assert s['density/D2'] == pytest.approx(100.0 * 190 / 200)
    assert s['est/SF-all'] == s['SF-all']
    d0_valid = np.ones((H, W), bool)
    d0_valid[0, :] = False   # now SF's est variant drops row 0
    est.disp0_valid = d0_valid
    s = frame_scores(est, gt)
    assert s['density/SF'] == pytest.approx(100.0 * 160 / 180)
    assert s['est/SF-all'] == pytest.approx(100.0 * 3 / 160)


def test_pooling_over_frames_divides_counts_once() -> None:
    scores = SceneFlowScores()
    small = np.ones((2, 5), bool)
    gt_a = {'disp_occ_0': (np.full((2, 5), 50.0, np.float32), small)}
    est_a = np.full((2, 5), 50.0, np.float32)
    est_a[0, 0] = 80.0  # 1 of 10 -> 10 %
    scores.add(SceneFlowEstimate(disp0=est_a), gt_a)
    gt_b = {'disp_occ_0': disp_gt(50.0)}
    est_b = np.full((H, W), 50.0, np.float32)
    est_b[:6, :5] = 10.0  # 30 of 200 -> 15 %
    scores.add(SceneFlowEstimate(disp0=est_b), gt_b)
    s = scores.summary()
    assert s['D1-all'] == pytest.approx(100.0 * 31 / 210)  # not (10 + 15) / 2
    assert s['frames'] == 2.0
    assert scores.counts()[('occ', 'D1', 'all')] == (31, 210, 31, 210)


def test_background_foreground_split_and_noc() -> None:
    gt = full_gt()
    noc_valid = np.ones((H, W), bool)
    noc_valid[:, -4:] = False
    gt['disp_noc_0'] = disp_gt(50.0, noc_valid)
    obj = np.zeros((H, W), np.int32)
    obj[:, :5] = 3  # 50 foreground pixels
    est = perfect(gt)
    est.disp0[:2, :] += 10  # 10 fg + 30 bg outliers
    s = frame_scores(est, gt, obj)
    assert s['D1-fg'] == pytest.approx(100.0 * 10 / 50)
    assert s['D1-bg'] == pytest.approx(100.0 * 30 / 150)
    assert s['D1-all'] == pytest.approx(20.0)
    assert s['noc/D1-all'] == pytest.approx(100.0 * 32 / 160)
    assert s['noc/D1-fg'] == pytest.approx(20.0)
    assert 'noc/D2-all' not in s  # no noc GT for D2
    # A second frame without obj_map: bg/fg are no longer reported.
    scores = SceneFlowScores()
    scores.add(est, gt, obj)
    scores.add(est, gt)
    s2 = scores.summary()
    assert 'D1-bg' not in s2 and s2['D1-all'] == pytest.approx(20.0)


def test_quantized_scores_equal_scores_of_the_written_submission(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    gt = full_gt()
    est = SceneFlowEstimate(
        disp0=(gt['disp_occ_0'][0] + rng.normal(0, 3, (H, W))).astype(np.float32),
        disp1=(gt['disp_occ_1'][0] + rng.normal(0, 3, (H, W))).astype(np.float32),
        flow=(gt['flow_occ'][0] + rng.normal(0, 3, (H, W, 2))).astype(np.float32),
        disp0_valid=rng.random((H, W)) > 0.2,
    )
    paths = kitti.write_submission(tmp_path, '000000', est.disp0, est.disp1, est.flow, disp0_valid=est.disp0_valid)
    d0, v0 = kitti.read_disparity_png(paths['disp_0'])
    d1, v1 = kitti.read_disparity_png(paths['disp_1'])
    fl, vf = kitti.read_flow_png(paths['flow'])
    read = SceneFlowEstimate(d0, d1, fl, v0, v1, vf)
    assert frame_scores(est, gt) == frame_scores(read, gt, quantize=False)
    assert 0 < frame_scores(est, gt)['SF-all'] < 100


def test_shape_mismatch_raises() -> None:
    gt = {'disp_occ_0': disp_gt()}
    with pytest.raises(MetricsError, match=r'disp0 has shape \(3, 3\), expected \(10, 20\)'):
        frame_scores(SceneFlowEstimate(disp0=np.zeros((3, 3))), gt)
    with pytest.raises(MetricsError, match='flow has shape'):
        frame_scores(SceneFlowEstimate(flow=np.zeros((H, W))), {'flow_occ': flow_gt()})


# ---------------------------------------------------------------- rigid motions


def yaw(deg: float, t: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    a = np.radians(deg)
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    m[:3, 3] = t
    return m


def test_rigid_motion_errors_known_answers() -> None:
    t_gt = yaw(30.0, (1.0, 0.0, 5.0))
    assert rigid_motion_errors(t_gt, t_gt) == pytest.approx((0.0, 0.0), abs=1e-9)
    # Same rotation, translation off by (0.3, 0, 0.4): 0.5 m.
    t_err, r_err = rigid_motion_errors(yaw(30.0, (1.3, 0.0, 5.4)), t_gt)
    assert (t_err, r_err) == pytest.approx((0.5, 0.0), abs=1e-9)
    # Rotation off by 2 degrees about the same axis, same translation.
    t_err, r_err = rigid_motion_errors(yaw(32.0, (1.0, 0.0, 5.0)), t_gt)
    assert r_err == pytest.approx(2.0, abs=1e-9) and t_err == pytest.approx(0.0, abs=1e-9)
    # Tiny angles stay accurate (atan2 form), batches work.
    t_b, r_b = rigid_motion_errors(np.stack([yaw(1e-5), yaw(179.0)]), np.stack([np.eye(4), np.eye(4)]))
    np.testing.assert_allclose(r_b, [1e-5, 179.0], rtol=1e-6)
    with pytest.raises(MetricsError):
        rigid_motion_errors(np.eye(3), np.eye(4))


def devkit_counts(est_d0, ok_d0, est_d1, ok_d1, est_f, ok_f, gt, obj):
    """Per-pixel loops of disparityErrorsOutlier / flowErrorsOutlier / sceneFlowErrorsOutlier (occ)."""
    d0, _ = devkit_interpolate(np.where(ok_d0, est_d0, -1), ok_d0)
    d1, _ = devkit_interpolate(np.where(ok_d1, est_d1, -1), ok_d1)
    fl, _ = devkit_interpolate(np.where(ok_f[..., None], est_f, 0), ok_f)
    d0 = np.where(_reached(ok_d0), d0, -1)
    d1 = np.where(_reached(ok_d1), d1, -1)
    fl = np.where(_reached(ok_f)[..., None], fl, 0)
    f32 = np.float32
    out = {}
    for metric in ('D1', 'D2', 'Fl', 'SF'):
        for region in ('bg', 'fg', 'all'):
            out[(metric, region)] = [0, 0, 0, 0]
    h, w = obj.shape
    for v in range(h):
        for u in range(w):
            errs = {}
            for m, est, key in (('D1', d0, 'disp_occ_0'), ('D2', d1, 'disp_occ_1')):
                g = f32(gt[key][0][v, u])
                e = abs(g - f32(est[v, u]))
                errs[m] = bool(e > 3.0 and float(e / abs(g)) > 0.05) if g != 0 else bool(e > 3.0)
            fu = f32(gt['flow_occ'][0][v, u, 0]) - f32(fl[v, u, 0])
            fv = f32(gt['flow_occ'][0][v, u, 1]) - f32(fl[v, u, 1])
            dist = np.sqrt(fu * fu + fv * fv)
            mag = np.sqrt(f32(gt['flow_occ'][0][v, u, 0]) ** 2 + f32(gt['flow_occ'][0][v, u, 1]) ** 2)
            errs['Fl'] = bool(dist > 3.0 and (mag == 0 or float(dist / mag) > 0.05))
            errs['SF'] = errs['D1'] or errs['D2'] or errs['Fl']
            gv = {'D1': gt['disp_occ_0'][1][v, u], 'D2': gt['disp_occ_1'][1][v, u], 'Fl': gt['flow_occ'][1][v, u]}
            gv['SF'] = gv['D1'] and gv['D2'] and gv['Fl']
            ev = {'D1': ok_d0[v, u], 'D2': ok_d1[v, u], 'Fl': ok_f[v, u], 'SF': ok_d0[v, u]}
            for m in ('D1', 'D2', 'Fl', 'SF'):
                if not gv[m]:
                    continue
                for region in ('fg' if obj[v, u] > 0 else 'bg', 'all'):
                    c = out[(m, region)]
                    c[0] += errs[m]
                    c[1] += 1
                    c[2] += errs[m] and ev[m]
                    c[3] += bool(ev[m])
    return {k: tuple(v) for k, v in out.items()}


def _reached(valid: np.ndarray) -> np.ndarray:
    return devkit_interpolate(np.zeros(valid.shape, np.float32), valid)[1]


@pytest.mark.parametrize('seed', range(3))
def test_counts_match_the_devkit_loops_on_random_frames(seed: int) -> None:
    rng = np.random.default_rng(10 + seed)
    h, w = 8, 12

    def gt_disp() -> tuple[np.ndarray, np.ndarray]:
        valid = rng.random((h, w)) > 0.3
        return np.where(valid, rng.uniform(5, 80, (h, w)), 0).astype(np.float32), valid

    gt = {'disp_occ_0': gt_disp(), 'disp_occ_1': gt_disp()}
    fv = rng.random((h, w)) > 0.3
    gt['flow_occ'] = (np.where(fv[..., None], rng.uniform(-40, 40, (h, w, 2)), 0).astype(np.float32), fv)
    noise = lambda shape: rng.choice([0.0, 1.0, 4.0, 30.0], size=shape) * rng.choice([-1, 1], size=shape)  # noqa: E731
    est_d0 = (gt['disp_occ_0'][0] + noise((h, w))).astype(np.float32)
    est_d1 = (gt['disp_occ_1'][0] + noise((h, w))).astype(np.float32)
    est_f = (gt['flow_occ'][0] + noise((h, w, 2))).astype(np.float32)
    ok_d0, ok_d1, ok_f = (rng.random((h, w)) > 0.25 for _ in range(3))
    ok_d1[3] = False  # an unreachable row
    obj = (rng.random((h, w)) > 0.6).astype(np.int32)
    scores = SceneFlowScores(quantize=False)
    scores.add(SceneFlowEstimate(est_d0, est_d1, est_f, ok_d0, ok_d1, ok_f), gt, obj)
    got = {(m, r): c for (kind, m, r), c in scores.counts().items() if kind == 'occ'}
    assert got == devkit_counts(est_d0, ok_d0, est_d1, ok_d1, est_f, ok_f, gt, obj)


def test_add_frame_uses_the_frames_ground_truth_and_obj_map() -> None:
    gt = full_gt()
    obj = np.zeros((H, W), np.int32)
    obj[0, :] = 1
    img = np.zeros((H, W, 3), np.uint8)
    cam = StereoCamera(fx=700.0, fy=700.0, cx=10.0, cy=5.0, baseline=0.54, width=W, height=H)
    frame = kitti.KittiFrame('000000', img, img, img, img, cam, gt, obj, [])
    est = perfect(gt)
    est.disp0[0, :] += 10.0
    scores = SceneFlowScores()
    scores.add_frame(est, frame)
    s = scores.summary()
    assert s['D1-fg'] == 100.0 and s['D1-bg'] == 0.0 and s['D1-all'] == pytest.approx(10.0)


def test_normalised_error_is_the_error_in_units_of_the_covariance():
    import torch

    from drisf_ros.core.geometry import se3_exp
    from drisf_ros.eval.metrics import normalised_error

    gt = se3_exp(torch.tensor([0.1, 0.0, 1.2, 0.0, 0.01, 0.0], dtype=torch.float64)).numpy()
    err = np.array([0.02, -0.01, 0.03, 0.001, -0.002, 0.0005])
    est = gt @ se3_exp(torch.as_tensor(err)).numpy()
    sigma = np.array([0.01, 0.01, 0.01, 0.001, 0.001, 0.001])
    nees, z = normalised_error(est, gt, np.diag(sigma**2))
    np.testing.assert_allclose(z, np.abs(err) / sigma, rtol=1e-9)
    assert nees == pytest.approx(float(((err / sigma) ** 2).sum()), rel=1e-9)
    with pytest.raises(MetricsError, match=r'a \(6, 6\) covariance'):
        normalised_error(est, gt, np.eye(3))
