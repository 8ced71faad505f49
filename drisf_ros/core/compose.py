"""Final scene flow from the instance motions (paper §3.3, Eq. 10) and the motion outputs.

Conventions (docs/conventions.md): T_i maps cam0 points of instance i to cam1 (ego motion included);
the ego motion is E = T_0^-1 (pose of cam1 in cam0); an object's motion in the world is
T_i^world = E T_i. Dense outputs live on the t0 left grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from drisf_ros.core import fused
from drisf_ros.core.geometry import (
    MIN_DEPTH,
    StereoCamera,
    backproject,
    flat_nonzero,
    hat,
    pixel_grid,
    se3_inverse,
    so3_log,
    transform_points,
)
from drisf_ros.core.solver import FrameSolution, InstanceStatus

# Covariance (per unit) given to an output whose estimate is unusable.
UNKNOWN_VARIANCE = 1e6


@dataclass
class DenseSceneFlow:
    """(H, W) maps on the t0 left grid, NaN where ``valid`` is False.

    disparity0: D0 (px); disparity_warp: disparity at t1 of each t0 pixel's point (px);
    flow_rigid (H, W, 2): pi(T X0) - p (px); scene_flow (H, W, 3): X_cam1 - X_cam0 (m, in cam0
    axes, ego motion included, KITTI semantics); instances: the instance map used (int).
    ``motion_source`` (H, W) int: the instance whose motion each pixel took (a failed object
    takes the background's, as the paper does for a missed object; -1 where none).
    ``raw_kept`` (H, W) bool: pixels whose outputs are the raw cues (D0, D1 warped by the flow,
    the flow) because their instance's single rigid motion does not explain them, or because
    they have no depth and so no rigid flow (core.scene).
    """

    disparity0: torch.Tensor
    disparity_warp: torch.Tensor
    flow_rigid: torch.Tensor
    scene_flow: torch.Tensor
    valid: torch.Tensor
    instances: torch.Tensor
    motion_source: torch.Tensor
    raw_kept: torch.Tensor


@dataclass
class ObjectMotion:
    """One object (instance id > 0) between t0 and t1.

    motion: T_i (4, 4); world_motion: E T_i; motion_covariance (6, 6) in the left tangent of
    T_i; centroid (3,): mean of the object's points at t1 in cam1 (the published pose;
    orientation identity); linear (3,) m/s: centroid velocity with ego motion removed, in cam1;
    angular (3,) rad/s: angular velocity of T_i^world in cam1; twist_covariance (6, 6) of
    [linear, angular] (ego uncertainty included). ``ok`` False means every motion field is a
    placeholder with UNKNOWN_VARIANCE covariance; ``status`` says why.
    """

    instance_id: int
    ok: bool
    motion: torch.Tensor
    world_motion: torch.Tensor
    motion_covariance: torch.Tensor
    centroid: torch.Tensor
    linear: torch.Tensor
    angular: torch.Tensor
    twist_covariance: torch.Tensor
    pixels: int
    status: InstanceStatus


@dataclass
class EgoMotion:
    """E = T_0^-1, the pose of cam1 in cam0, with its covariance in E's right tangent
    (cam1 frame); the twist (linear, angular) in cam1 over dt and its covariance."""

    ok: bool
    motion: torch.Tensor
    covariance: torch.Tensor
    linear: torch.Tensor
    angular: torch.Tensor
    twist_covariance: torch.Tensor
    status: InstanceStatus


def dense_scene_flow(
    camera: StereoCamera,
    solution: FrameSolution,
    instance_map: torch.Tensor,
    disparity0: torch.Tensor,
    valid0: torch.Tensor,
    kernel: str = 'auto',
) -> DenseSceneFlow:
    """Eq. 10: D0, D_warp = z_K(T X0), F_rigid = pi(T X0) - p for every pixel of the t0 grid.

    ``kernel`` (core.fused): 'auto' composes with the compiled CPU kernel where it serves (on the
    CPU, no gradient recorded), eager torch otherwise."""
    h, w = instance_map.shape
    dtype, device = disparity0.dtype, disparity0.device
    ok = torch.tensor([s.ok for s in solution.statuses], dtype=torch.bool, device=device)
    ids = torch.tensor(solution.instance_ids, dtype=torch.long, device=device)
    bg = solution.index_of(0) if 0 in solution.instance_ids else -1
    # Map instance ids -> row in the solution; unknown or failed ids fall back to the background.
    lut_size = int(max(int(instance_map.max()) if instance_map.numel() else 0, int(ids.max()))) + 1
    lut = torch.full((lut_size,), bg, dtype=torch.long, device=device)
    rows = torch.arange(len(ids), device=device)
    lut[ids] = torch.where(ok, rows, torch.full_like(rows, bg))
    motions = solution.motions.to(dtype)
    if not fused.records_gradient(disparity0, motions) and fused.available(kernel, dtype, disparity0.device):
        # The same rows, looked up per id (not per pixel) and per pixel in the kernel's pass:
        # -1 where there is no motion, the failed background's row too.
        rows_of = lut if bg < 0 or bool(ok[bg]) else torch.where(lut == bg, torch.full_like(lut, -1), lut)
        d0, d_warp, flow, scene_flow, valid, source = fused.dense_compose(camera, instance_map, rows_of, motions, ids,
                                                                          disparity0, valid0)
        return DenseSceneFlow(disparity0=d0, disparity_warp=d_warp, flow_rigid=flow, scene_flow=scene_flow, valid=valid,
                              instances=instance_map, motion_source=source, raw_kept=torch.zeros_like(valid))
    source_row = lut[instance_map.clamp_min(0)]
    has_motion = source_row >= 0
    if bg >= 0 and not bool(ok[bg]):
        has_motion = has_motion & (source_row != bg)
    row = source_row.clamp_min(0)
    u, v = pixel_grid(h, w, dtype, device)
    x0, ok0 = backproject(camera, u, v, disparity0)
    # Each pixel's [R | t] rows gathered once, (H, W, 3, 4), applied by three multiply-adds
    # (a per-pixel 3x3 matmul over two (H, W, 4, 4) gathers took twice as long).
    rt = motions[:, :3, :].reshape(-1, 12)[row].view(h, w, 3, 4)
    x1 = torch.addcmul(rt[..., 3], rt[..., 0], x0[..., 0:1])
    x1 = x1.addcmul(rt[..., 1], x0[..., 1:2]).addcmul(rt[..., 2], x0[..., 2:3])
    z1 = x1[..., 2]
    front = z1 > MIN_DEPTH
    zs = torch.where(front, z1, torch.ones_like(z1))
    uv1 = torch.stack([camera.fx * x1[..., 0] / zs + camera.cx, camera.fy * x1[..., 1] / zs + camera.cy], dim=-1)
    valid = valid0 & ok0 & front & has_motion
    nan = torch.tensor(float('nan'), dtype=dtype, device=device)
    source_id = torch.where(has_motion, ids[row], torch.full_like(row, -1))
    return DenseSceneFlow(
        disparity0=torch.where(valid0 & ok0, disparity0, nan),
        disparity_warp=torch.where(valid, camera.fxb / zs, nan),
        flow_rigid=torch.where(valid[..., None], uv1 - torch.stack([u, v], dim=-1), nan),
        scene_flow=torch.where(valid[..., None], x1 - x0, nan),
        valid=valid,
        instances=instance_map,
        motion_source=source_id,
        raw_kept=torch.zeros_like(valid),
    )


def warp_disparity(disparity1: torch.Tensor, valid1: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """The t1 disparity read bilinearly at p + F(p) for every t0 pixel p (NaN where the target
    leaves the image, the flow is not finite, or any of the four t1 neighbours is invalid)."""
    h, w = disparity1.shape
    u, v = pixel_grid(h, w, disparity1.dtype, disparity1.device)
    return sample_disparity(disparity1, valid1, u + flow[..., 0], v + flow[..., 1])


def sample_disparity(disparity1: torch.Tensor, valid1: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The (H, W) t1 disparity read bilinearly at the points (x, y) (any shape, px), NaN where a
    point leaves the image or is not finite, or any of its four neighbours is invalid."""
    if x.shape == y.shape and fused.serves_cpu_float32(disparity1, x, y):
        return fused.sample_disparity(disparity1, valid1, x, y)  # the same values, without full-image temporaries
    h, w = disparity1.shape
    ok = torch.isfinite(x) & torch.isfinite(y) & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    xs, ys = torch.where(ok, x, torch.zeros_like(x)), torch.where(ok, y, torch.zeros_like(y))
    x0 = xs.floor().long().clamp(0, max(w - 2, 0))
    y0 = ys.floor().long().clamp(0, max(h - 2, 0))
    x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
    fx, fy = xs - x0, ys - y0
    good = valid1 & torch.isfinite(disparity1)
    d = torch.where(good, disparity1, torch.zeros_like(disparity1))
    ok = ok & good[y0, x0] & good[y0, x1] & good[y1, x0] & good[y1, x1]
    out = (1 - fy) * ((1 - fx) * d[y0, x0] + fx * d[y0, x1]) + fy * ((1 - fx) * d[y1, x0] + fx * d[y1, x1])
    return torch.where(ok, out, torch.full_like(out, float('nan')))


def keep_raw_cues(
    camera: StereoCamera,
    dense: DenseSceneFlow,
    raw: torch.Tensor,
    disparity1: torch.Tensor,
    valid1: torch.Tensor,
    flow: torch.Tensor,
    *,
    in_place: bool = False,
) -> DenseSceneFlow:
    """``dense`` with the raw cues at the ``raw`` (H, W) pixels: the measured flow wherever it is
    finite, D1 warped by it, and the scene flow between the two back-projected points where both
    disparities exist (each output NaN where its own cues are missing). Computed at the ``raw``
    pixels only: every pair has some (pixels without depth). ``in_place``: written into
    ``dense``'s own maps (a caller that replaces its ``dense``, recording no gradient), not copies."""
    if not bool(raw.any()):
        return dense
    dtype = dense.disparity0.dtype
    # Flat indices and index_select / index_copy_: a third of the cost of (rows, cols) indexing.
    h, w = raw.shape
    at = flat_nonzero(raw)
    rows, cols = at // w, at % w
    f = flow.reshape(h * w, 2).index_select(0, at).to(dtype)
    u, v = cols.to(dtype), rows.to(dtype)
    d_warp = sample_disparity(disparity1.to(dtype), valid1, u + f[:, 0], v + f[:, 1])
    d0 = dense.disparity0.reshape(-1).index_select(0, at)
    x0, ok0 = backproject(camera, u, v, d0)
    x1, ok1 = backproject(camera, u + f[:, 0], v + f[:, 1], d_warp)
    flow_ok = torch.isfinite(f).all(-1)
    warp_ok = flow_ok & torch.isfinite(d_warp)
    sf_ok = warp_ok & torch.isfinite(d0) & ok0 & ok1
    nan = torch.tensor(float('nan'), dtype=dtype, device=raw.device)
    # Written through flat views: contiguous maps (dense's own where in_place and they are).
    own = (lambda t: t.contiguous()) if in_place else (lambda t: t.clone(memory_format=torch.contiguous_format))  # noqa: E731
    disparity_warp, flow_rigid, scene_flow = own(dense.disparity_warp), own(dense.flow_rigid), own(dense.scene_flow)
    valid, source = own(dense.valid), own(dense.motion_source)
    disparity_warp.view(-1).index_copy_(0, at, torch.where(warp_ok, d_warp, nan))
    flow_rigid.view(h * w, 2).index_copy_(0, at, torch.where(flow_ok[:, None], f, nan))
    scene_flow.view(h * w, 3).index_copy_(0, at, torch.where(sf_ok[:, None], x1 - x0, nan))
    valid.view(-1).index_copy_(0, at, sf_ok)
    source.view(-1).index_fill_(0, at, -1)
    return DenseSceneFlow(
        disparity0=dense.disparity0,
        disparity_warp=disparity_warp,
        flow_rigid=flow_rigid,
        scene_flow=scene_flow,
        valid=valid,
        instances=dense.instances,
        motion_source=source,
        raw_kept=dense.raw_kept | raw,
    )


def _centroid(solution: FrameSolution, index: int) -> tuple[torch.Tensor, int]:
    """Mean of the instance's usable t0 points (cam0) and their number."""
    prob = solution.problem
    sel = prob.chunk_instance == index
    pts = prob.points0[sel]
    mask = prob.valid[sel].to(pts.dtype)
    n = float(mask.sum())
    if n == 0:
        return torch.zeros(3, dtype=pts.dtype, device=pts.device), 0
    return (pts * mask[..., None]).sum(dim=(0, 1)) / n, int(n)


def _velocity_jacobian(point_t1: torch.Tensor, dt: float) -> torch.Tensor:
    """d [v, w] / d delta for a left perturbation delta of a motion that carries a point to ``point_t1``."""
    eye = torch.eye(3, dtype=point_t1.dtype, device=point_t1.device)
    zero = torch.zeros_like(eye)
    top = torch.cat([eye, -hat(point_t1)], dim=1)
    bottom = torch.cat([zero, eye], dim=1)
    return torch.cat([top, bottom], dim=0) / dt


def ego_from_background(motion: torch.Tensor, covariance: torch.Tensor, dt: float, status: InstanceStatus) -> EgoMotion:
    """The (successful) ego motion from the background's motion T_0 (X1 = T_0 X0) and its
    left-tangent covariance over ``dt`` seconds."""
    zero3 = torch.zeros(3, dtype=motion.dtype, device=motion.device)
    ego_motion = se3_inverse(motion)
    # E = T_0^-1; T_0 <- exp(d) T_0 gives E <- E exp(-d): the right-tangent covariance is T_0's.
    # cam1's origin sits at t_E in cam0, i.e. -t_0 = R_E^T t_E in cam1 axes.
    twist_jac = _velocity_jacobian(zero3, dt)
    return EgoMotion(
        ok=True,
        motion=ego_motion,
        covariance=covariance,
        linear=-motion[:3, 3] / dt,
        angular=so3_log(ego_motion[:3, :3]) / dt,
        twist_covariance=twist_jac @ covariance @ twist_jac.T,
        status=status,
    )


def systematic_covariance(motion: torch.Tensor, fraction: float, deg_per_m: float) -> torch.Tensor:
    """(6, 6) covariance [tau, phi] of the errors that grow with the step and that no residual
    shows: calibration and rectification, a depth bias shared by every pixel, the flow's drift.
    Per axis, a standard deviation of ``fraction`` of the step's length in translation and
    ``deg_per_m`` degrees per metre of it in rotation."""
    step = torch.linalg.vector_norm(motion[:3, 3])
    sd = torch.cat([(fraction * step).expand(3), (math.radians(deg_per_m) * step).expand(3)])
    return torch.diag(sd * sd)


def motion_outputs(solution: FrameSolution, dt: float,
                   systematic: tuple[float, float] = (0.0, 0.0)) -> tuple[EgoMotion, list[ObjectMotion]]:
    """Ego motion from the background (instance 0) and each object's world motion and twist.

    ``systematic`` (fraction of the step, degrees per metre): added to the ego motion's
    covariance (:func:`systematic_covariance`); (0, 0) adds nothing.

    Twist about the centroid c (docs/conventions.md): with c0 the centroid at t0 (cam0), the object's
    centroid at t1 is c1 = T_i c0, and where a static point at c0 would appear is T_0 c0, so
    v = (T_i c0 - T_0 c0) / dt in cam1; omega is the rotation of T_i^world = E T_i (a rotation
    vector in cam0 axes) expressed in cam1: omega = R_E^T log(R_E R_i) / dt.
    """
    if not dt > 0:
        msg = f'time step must be positive to form velocities, got {dt} s'
        raise ValueError(msg)
    dtype = solution.motions.dtype
    device = solution.motions.device
    eye4 = torch.eye(4, dtype=dtype, device=device)
    unknown6 = torch.eye(6, dtype=dtype, device=device) * UNKNOWN_VARIANCE
    zero3 = torch.zeros(3, dtype=dtype, device=device)

    bg = solution.index_of(0) if 0 in solution.instance_ids else None
    if bg is not None and solution.statuses[bg].ok:
        t0 = solution.motions[bg]
        cov0 = solution.covariances[bg]
        if any(systematic):
            cov0 = cov0 + systematic_covariance(t0, *systematic).to(cov0)
        ego = ego_from_background(t0, cov0, dt, solution.statuses[bg])
        bg_ok = True
    else:
        t0, cov0 = eye4, unknown6
        status = solution.statuses[bg] if bg is not None else InstanceStatus(0, False, False, 0, 0.0, 'no_background', 0, 0)
        ego = EgoMotion(False, eye4, unknown6, zero3, zero3, unknown6, status)
        bg_ok = False

    objects = []
    for index, inst_id in enumerate(solution.instance_ids):
        if inst_id == 0:
            continue
        status = solution.statuses[index]
        c0, n = _centroid(solution, index)
        ok = status.ok and bg_ok
        if not ok:
            objects.append(ObjectMotion(inst_id, False, eye4, eye4, unknown6, zero3, zero3, zero3, unknown6, n, status))
            continue
        ti = solution.motions[index]
        cov_i = solution.covariances[index]
        ego_motion = ego.motion
        world = ego_motion @ ti
        c1 = transform_points(ti, c0[None])[0]
        static_c1 = transform_points(t0, c0[None])[0]
        linear = (c1 - static_c1) / dt
        r_e = ego_motion[:3, :3]
        angular = r_e.T @ so3_log(world[:3, :3]) / dt
        j_i = _velocity_jacobian(c1, dt)
        j_0 = -_velocity_jacobian(static_c1, dt)
        twist_cov = j_i @ cov_i @ j_i.T + j_0 @ cov0 @ j_0.T
        objects.append(ObjectMotion(inst_id, True, ti, world, cov_i, c1, linear, angular, twist_cov, n, status))
    return ego, objects
