"""Covariance consistency, degenerate instances and differentiability of the solver."""

import numpy as np
import torch

from drisf_ros.core.compose import dense_scene_flow, motion_outputs
from drisf_ros.core.gauss_newton import GaussNewtonConfig, solve
from drisf_ros.core.geometry import StereoCamera, backproject, se3_exp, se3_inverse, se3_log, transform_points
from drisf_ros.core.problem import InstanceProblem
from drisf_ros.core.solver import SolverConfig, solve_frame
from drisf_ros.synthetic import make_pair

from solver_scenes import cues_from_pair, motion_errors

DT = torch.float64
CAM = StereoCamera(fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854, baseline=0.5327, width=1242, height=375)


def noisy_instance(seed: int, n: int = 1500, size_px: tuple[float, float] = (120.0, 60.0),
                   depth: float = 20.0) -> tuple[InstanceProblem, torch.Tensor]:
    """One patch (default car-sized, 20-22 m ahead) with 1 px flow noise and 0.5 px noise on D1."""
    g = torch.Generator().manual_seed(seed)
    u = 500 + size_px[0] * torch.rand(n, generator=g, dtype=DT)
    v = 150 + size_px[1] * torch.rand(n, generator=g, dtype=DT)
    z = depth + 0.1 * depth * torch.rand(n, generator=g, dtype=DT)
    x0, _ = backproject(CAM, u, v, CAM.fxb / z)
    truth = se3_exp(torch.tensor([0.3, -0.02, 0.9, 0.002, 0.03, -0.004], dtype=DT))
    x1 = transform_points(truth, x0[None])[0]
    uv1 = torch.stack([CAM.fx * x1[:, 0] / x1[:, 2] + CAM.cx, CAM.fy * x1[:, 1] / x1[:, 2] + CAM.cy], dim=-1)
    pixels = torch.stack([u, v], dim=-1)
    flow = uv1 - pixels + torch.randn(n, 2, generator=g, dtype=DT)
    q = pixels + flow
    p1, _ = backproject(CAM, q[:, 0], q[:, 1], CAM.fxb / x1[:, 2] + 0.5 * torch.randn(n, generator=g, dtype=DT))
    ones = torch.ones(1, n, dtype=torch.bool)
    prob = InstanceProblem(
        instance_ids=torch.tensor([1]), chunk_instance=torch.tensor([0]), pixels=pixels[None], points0=x0[None],
        points1=p1[None], flow=flow[None], intensity0=torch.zeros(1, n, dtype=DT), valid=ones, flow_valid=ones,
        rigid_valid=ones, image1=torch.zeros(1, 3, 4, 4, dtype=DT), camera=CAM,
    )
    return prob, truth


def test_covariance_is_consistent_over_noisy_trials():
    """NEES of the rigid + flow solve averages 6 (the tangent dimension) within 30 %.

    D0 is exact here: noise on D0 makes X0 an errors-in-variables regressor whose bias no
    covariance of the estimate can describe (the solver averages D0 within surfaces for that).
    """
    values = []
    for seed in range(200):
        prob, truth = noisy_instance(seed)
        res = solve(prob, truth[None], torch.ones(1, prob.points0.shape[1], dtype=DT), torch.tensor([[0.0, 1.0, 1.0]], dtype=DT),
                    torch.tensor([True]), GaussNewtonConfig())
        assert res.ok[0]
        err = se3_log(res.motion[0] @ se3_inverse(truth))
        values.append(float(err @ torch.linalg.solve(res.covariance[0], err)))
    mean = float(np.mean(values))
    assert 6 * 0.7 < mean < 6 * 1.3, mean


def test_motion_the_data_barely_fix_is_reported_degenerate():
    """A 4 x 3 px patch 80 m away passes the eigenvalue test, but its rotation is known only to
    tens of degrees: reported 'degenerate' (kept at its start), unless the test is switched off."""
    alpha = torch.ones(1, 30, dtype=DT)
    weights = torch.tensor([[0.0, 1.0, 1.0]], dtype=DT)
    for seed in range(3):
        prob, truth = noisy_instance(seed, n=30, size_px=(4.0, 3.0), depth=80.0)
        init = se3_exp(torch.tensor([[0.02, 0.0, 0.05, 0.0, 0.001, 0.0]], dtype=DT)) @ truth
        res = solve(prob, init, alpha, weights, torch.tensor([True]), GaussNewtonConfig())
        assert res.reasons == ['degenerate'] and not res.ok[0]
        assert torch.equal(res.motion, init) and res.covariance[0].diagonal().min() >= 1e6
        untested = solve(prob, init, alpha, weights, torch.tensor([True]), GaussNewtonConfig(max_rotation_sigma_deg=None))
        assert untested.ok[0]
        rotation_sigma_deg = untested.covariance[0].diagonal()[3:].sqrt().rad2deg()
        assert float(rotation_sigma_deg.max()) > 10.0, rotation_sigma_deg


def degenerate_scene():
    pair = make_pair(width=416, height=128, seed=2, n_cars=4, car_distance=(10.0, 22.0))
    cues = cues_from_pair(pair)
    inst = cues['instance_map'].clone()
    inst[100:104, 10:14] = 7  # 16 pixels: too few
    inst[110, 120:300] = 8  # one image row of road: collinear 3D points
    inst[90:100, 340:380] = 9  # flow sends every pixel out of the image: all occluded
    flow = cues['flow'].clone()
    flow[90:100, 340:380, 0] = 500.0
    cues['instance_map'] = inst
    cues['flow'] = flow
    return pair, cues


def test_degenerate_instances_fail_cleanly_without_touching_the_others():
    pair, cues = degenerate_scene()
    config = SolverConfig(foreground_weights=(0.0, 1.0, 1.0), background_weights=(0.0, 1.0, 1.0))
    sol = solve_frame(config=config, **cues)
    status = {s.instance_id: s for s in sol.statuses}
    assert status[7].reason == 'too_few_points' and not status[7].ok
    assert status[8].reason == 'degenerate' and not status[8].ok
    assert status[9].reason == 'occluded' and not status[9].ok
    assert torch.isfinite(sol.motions).all() and torch.isfinite(sol.covariances).all()
    for bad in (7, 8, 9):
        assert torch.equal(sol.motions[sol.index_of(bad)], torch.eye(4, dtype=DT))
        assert sol.covariances[sol.index_of(bad)].diagonal().min() >= 1e6
    errors = motion_errors(sol, pair)
    for good in (0, 2, 4):
        assert status[good].ok
        assert errors[good][0] < 1e-4 and errors[good][1] < 1e-4, (good, errors[good])
    dense = dense_scene_flow(pair.camera, sol, cues['instance_map'], cues['disparity0'], cues['valid0'])
    for field in (dense.disparity_warp, dense.flow_rigid, dense.scene_flow):
        assert torch.isfinite(field[dense.valid]).all()
    # A failed object's pixels take the background motion (the paper's rule for a missed object).
    assert (dense.motion_source[cues['instance_map'] == 8] == 0).all()
    ego, objects = motion_outputs(sol, 0.1)
    assert ego.ok
    for obj in objects:
        for value in (obj.motion, obj.world_motion, obj.linear, obj.angular, obj.twist_covariance, obj.centroid):
            assert torch.isfinite(value).all()
        assert obj.ok == (obj.instance_id not in (7, 8, 9))


def test_gradients_reach_flow_and_disparity():
    pair = make_pair(width=320, height=96, seed=0, n_cars=2, car_distance=(8.0, 14.0))
    cues = cues_from_pair(pair, flow_sigma=0.3, disparity_sigma=0.2, seed=1)
    leaves = {name: cues[name].clone().requires_grad_(True) for name in ('disparity0', 'disparity1', 'flow')}
    cues.update(leaves)
    config = SolverConfig(foreground_weights=(1.0, 1.0, 1.0), gauss_newton=GaussNewtonConfig(max_iterations=5))
    sol = solve_frame(config=config, **cues)
    assert all(s.ok for s in sol.statuses if s.points >= 200)
    loss = se3_log(sol.motions).square().sum()
    loss.backward()
    for name, leaf in leaves.items():
        assert leaf.grad is not None and torch.isfinite(leaf.grad).all(), name
        assert leaf.grad.abs().sum() > 0, name
