"""One frame's rigid-instance solve: occlusion test -> RANSAC -> IRLS Gauss-Newton (paper §3.3).

Instance 0 is the static background, whose motion is the inverse ego motion; every other id
is an object. All instances are solved together in one batch.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, field

import numpy as np
import torch

from drisf_ros.core import fused
from drisf_ros.core.assign import bounding_box
from drisf_ros.core.energies import EnergyEvaluator
from drisf_ros.core.gauss_newton import (
    ALL_OCCLUDED,
    RANSAC_FAILED,
    STATIC,
    TOO_FEW_POINTS,
    GaussNewtonConfig,
    solve,
)
from drisf_ros.core.geometry import StereoCamera, from_rotation_translation
from drisf_ros.core.problem import DEFAULT_CHUNK, InstanceProblem, build_problem, is_one_of, smooth_disparity
from drisf_ros.core.ransac import RansacConfig, occlusion_mask, ransac, with_given_motions, with_unturned_objects


@dataclass(frozen=True)
class SolverConfig:
    """Paper defaults: foreground uses all three energies with weight 1, background the
    photometric term only; occlusion threshold 30 px; RANSAC 5 restarts; up to 50 GN steps."""

    foreground_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)  # photometric, rigid, flow
    background_weights: tuple[float, float, float] = (1.0, 0.0, 0.0)
    occlusion_threshold: float = 30.0
    # Edge-preserving disparity averaging before backprojection (see problem.smooth_disparity).
    smooth_radius: int = 2
    smooth_tolerance_px: float = 2.0
    min_points: int = 50
    # The background's points for RANSAC and Gauss-Newton: at most about this many, on a regular
    # pixel grid (every s-th row and column); None: all. Its motion has six unknowns and the
    # background hundreds of thousands of pixels, so a uniform subsample gives the same motion
    # for a fraction of the time; the dense outputs still cover every pixel.
    background_points: int | None = None
    chunk: int = DEFAULT_CHUNK
    ransac: RansacConfig = field(default_factory=RansacConfig)
    gauss_newton: GaussNewtonConfig = field(default_factory=GaussNewtonConfig)


def grid_stride(count: int, target: int) -> int:
    """The step s of the coarsest regular grid (every s-th row and column) that keeps >= ``target``
    of ``count`` evenly spread pixels."""
    if target < 1:
        msg = f'background_points must be >= 1 (or None for all); got {target}'
        raise ValueError(msg)
    return max(1, int(math.sqrt(count / target)))


def grid_at(background: torch.Tensor, stride: int) -> torch.Tensor:
    """(H, W) bool: every pixel outside ``background``, and of its pixels those on every
    ``stride``-th row and column from the first."""
    if stride == 1:
        return torch.ones_like(background)
    h, w = background.shape
    rows = torch.zeros(h, dtype=torch.bool, device=background.device)
    cols = torch.zeros(w, dtype=torch.bool, device=background.device)
    rows[::stride] = True
    cols[::stride] = True
    return ~background | (rows[:, None] & cols[None, :])


def background_grid(background: torch.Tensor, usable: torch.Tensor, target: int) -> torch.Tensor:
    """(H, W) bool: every pixel outside ``background``, and of the ``usable`` background pixels
    those on the coarsest regular grid (every s-th row and column) that keeps >= ``target``."""
    return grid_at(background, grid_stride(int((background & usable).sum()), target))


def _explained_by_background(problem, gn, weights, bg: int | None, active, config: SolverConfig) -> torch.Tensor:
    """(B,) bool: solved objects whose pixels the background motion explains as well.

    Each object's energy (its own term weights, over all its N usable pixels, not only its RANSAC
    inliers) is compared at its solved motion and at the background's. The object is static when
    its own motion does not beat the background's by more than the 12 / N share that six free
    parameters gain by fitting noise alone (AIC). This catches parked cars (whose own fit only
    absorbs noise) and local minima worse than "not moving" that Gauss-Newton can settle in from
    a poor RANSAC start; they are reported as moving with the background (reason 'static').
    """
    b = problem.n_instances
    none = torch.zeros(b, dtype=torch.bool, device=active.device)
    if bg is None or not bool(gn.ok[bg]):
        return none
    candidates = active & gn.ok
    candidates[bg] = False
    if not bool(candidates.any()):
        return none
    objects = problem.select_chunks(candidates[problem.chunk_instance])
    gcfg = config.gauss_newton
    evaluator = EnergyEvaluator(
        objects, objects.valid.to(objects.points0.dtype), weights, gcfg.robust, alpha_on_flow=gcfg.alpha_on_flow,
        kernel=gcfg.kernel,
    )
    own = evaluator.evaluate(gn.motion).energy
    still = evaluator.evaluate(gn.motion[bg].expand(b, 4, 4)).energy
    # Fitting 6 free parameters lowers an energy by about 2 * 6 / N of itself even when they
    # only fit noise (Akaike's penalty), so the object's own motion must beat that margin.
    n_points = objects.counts(objects.valid).clamp_min(1)
    return candidates & (still <= own * (1 + 12 / n_points))


@dataclass
class InstanceStatus:
    instance_id: int
    ok: bool
    converged: bool
    iterations: int
    energy: float
    reason: str
    points: int
    inliers: int


@dataclass
class FrameSolution:
    """instance_ids (B,), motions (B, 4, 4) with X_cam1 = T_i X_cam0, covariances (B, 6, 6)
    in the left tangent [tau, phi] of T_i, statuses per instance, the problem it came from,
    and the RANSAC initial motions (B, 4, 4)."""

    instance_ids: list[int]
    motions: torch.Tensor
    covariances: torch.Tensor
    statuses: list[InstanceStatus]
    problem: InstanceProblem
    initial_motions: torch.Tensor
    inliers: torch.Tensor

    def index_of(self, instance_id: int) -> int:
        return self.instance_ids.index(instance_id)


def solve_frame(
    *,
    camera: StereoCamera,
    instance_map: torch.Tensor,
    disparity0: torch.Tensor,
    valid0: torch.Tensor,
    disparity1: torch.Tensor,
    valid1: torch.Tensor,
    flow: torch.Tensor,
    flow_valid: torch.Tensor,
    grey0: torch.Tensor,
    grey1: torch.Tensor,
    config: SolverConfig,
    instance_ids: list[int] | None = None,
    matches: torch.Tensor | None = None,
    occluded: torch.Tensor | None = None,
    smoothed_disparity1: torch.Tensor | None = None,
    image1: torch.Tensor | None = None,
    given: dict[int, torch.Tensor] | None = None,
    background_rotation: torch.Tensor | None = None,
    smoothed_disparity0: torch.Tensor | None = None,
) -> FrameSolution:
    """Dense (H, W) cues of one pair -> a motion, covariance and status per instance.

    All float tensors share dtype and device; gradients flow back to the disparities and
    flow. ``instance_ids`` defaults to the ids present in ``instance_map`` (0 always first).
    ``matches`` (N, 4) [u0, v0, u1, v1] are optional sparse correspondences (see build_problem).
    ``occluded`` and ``smoothed_disparity1`` (:func:`pair_masks`) and ``image1``
    (problem.photometric_image of ``grey1``) depend on the pair, not on the instance map: a
    caller that solves one pair twice computes them once. ``given``: id -> (4, 4) motion the
    instance starts from instead of its RANSAC winner (ransac.with_given_motions).
    ``background_rotation`` (3, 3): the solved background's rotation, for the objects' unturned
    hypotheses when the background is not among ``instance_ids`` (a re-solve).
    ``smoothed_disparity0``: :func:`smoothed_disparity0` of these cues and ``instance_map``, where
    the caller has it (used when the background is among ``instance_ids``).
    """
    if instance_ids is None:
        instance_ids = [0] + [i for i in present_ids(instance_map) if i >= 0 and i != 0]
    if occluded is None or smoothed_disparity1 is None:
        occluded, smoothed_disparity1 = pair_masks(disparity0, disparity1, valid1, flow, config)
    keep = ~occluded
    if config.background_points is not None and 0 in instance_ids:
        keep &= background_grid(instance_map == 0, valid0 & keep, config.background_points)
    visible_before = _pixel_counts(instance_map, instance_ids, valid0)
    d0 = _smoothed_disparity0(disparity0, valid0, instance_map, instance_ids, config, smoothed_disparity0)
    d1 = smoothed_disparity1
    problem = build_problem(
        camera=camera,
        instance_map=instance_map,
        instance_ids=instance_ids,
        disparity0=d0,
        valid0=valid0,
        disparity1=d1,
        valid1=valid1,
        flow=flow,
        flow_valid=flow_valid,
        grey0=grey0,
        grey1=grey1,
        keep=keep,
        chunk=config.chunk,
        matches=matches,
        image1=image1,
    )
    return solve_problem(problem, config, pixels_before_occlusion=visible_before, given=given,
                         background_rotation=background_rotation)


def _pixel_counts(ids: torch.Tensor, wanted: list[int], where: torch.Tensor) -> dict[int, int]:
    """How many of the ``where`` pixels of ``ids`` equal each of ``wanted``: one pass, not one per
    id; by the compiled kernel where it serves (~0.5 ms at 1226 x 370), else one bincount, on the
    CPU numpy's (~1.3 against torch's ~4.7 ms)."""
    if not ids.numel():
        return dict.fromkeys(wanted, 0)
    if wanted and max(wanted) - min(wanted) < 1 << 16:
        counts = fused.id_counts(ids, where, min(wanted), max(wanted) - min(wanted) + 1)
        if counts is not None:
            return {i: counts[i - min(wanted)] for i in wanted}
    return (_pixel_counts_numpy if ids.device.type == 'cpu' else _pixel_counts_torch)(ids, wanted, where)


def _pixel_counts_numpy(ids: torch.Tensor, wanted: list[int], where: torch.Tensor) -> dict[int, int]:
    """_pixel_counts of CPU tensors, as the torch version: the other pixels go to a bin of their
    own (a multiplication by the mask, a third of the cost of gathering the kept ids)."""
    low = int(ids.min())
    counts = np.bincount((ids.numpy().reshape(-1) - (low - 1)) * where.numpy().reshape(-1)).tolist()
    return {i: counts[i - low + 1] if 0 <= i - low < len(counts) - 1 else 0 for i in wanted}


def _pixel_counts_torch(ids: torch.Tensor, wanted: list[int], where: torch.Tensor) -> dict[int, int]:
    """_pixel_counts on any device: the other pixels go to a bin of their own (cheaper than gathering)."""
    low = int(ids.min())
    counts = torch.bincount(torch.where(where, ids - (low - 1), 0).reshape(-1)).tolist()
    return {i: counts[i - low + 1] if 0 <= i - low < len(counts) - 1 else 0 for i in wanted}


def smoothed_disparity0(disparity0: torch.Tensor, valid0: torch.Tensor, instance_map: torch.Tensor,
                        config: SolverConfig) -> torch.Tensor:
    """D0 smoothed within each instance of ``instance_map`` (problem.smooth_disparity), as a solve
    of all its instances reads it."""
    return smooth_disparity(disparity0, valid0, config.smooth_radius, config.smooth_tolerance_px, instance_map,
                            kernel=config.gauss_newton.kernel)


def _smoothed_disparity0(disparity0: torch.Tensor, valid0: torch.Tensor, instance_map: torch.Tensor,
                         instance_ids: list[int], config: SolverConfig, given: torch.Tensor | None = None) -> torch.Tensor:
    """D0 smoothed within each instance (problem.smooth_disparity). Only the pixels of
    ``instance_ids`` are read afterwards: without the background (a re-solve of a few objects)
    only their box, grown by the window's radius so each of their windows is whole, is smoothed
    (the same values there; elsewhere D0 as it was). ``given``: :func:`smoothed_disparity0` of
    these cues and map where the caller has it, used where the whole map is smoothed."""
    r, kernel = config.smooth_radius, config.gauss_newton.kernel
    if 0 in instance_ids or r <= 0:
        return given if given is not None else smoothed_disparity0(disparity0, valid0, instance_map, config)
    wanted = is_one_of(instance_map, instance_ids)
    box = bounding_box(wanted.cpu().numpy(), r)
    if box is None:
        return disparity0
    out = disparity0.clone()
    out[box] = smooth_disparity(disparity0[box].contiguous(), valid0[box].contiguous(), r, config.smooth_tolerance_px,
                                instance_map[box].contiguous(), kernel=kernel)
    return out


def present_ids(instance_map: torch.Tensor) -> list[int]:
    """The ids in ``instance_map``, ascending. Runs first: a map's ids come in long runs, and
    sorting 450k ids took 23 ms (0.4 ms so)."""
    runs = torch.unique_consecutive(instance_map.flatten())
    return [int(i) for i in torch.unique(runs).tolist()]


def pair_masks(disparity0: torch.Tensor, disparity1: torch.Tensor, valid1: torch.Tensor, flow: torch.Tensor,
               config: SolverConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """What solve_frame takes from the pair alone: the occlusion mask and the smoothed t1 disparity."""
    occluded = occlusion_mask(disparity0.detach(), disparity1.detach(), flow.detach(), config.occlusion_threshold)
    smoothed = smooth_disparity(disparity1, valid1, config.smooth_radius, config.smooth_tolerance_px,
                                kernel=config.gauss_newton.kernel)
    return occluded, smoothed


def solve_problem(
    problem: InstanceProblem, config: SolverConfig, pixels_before_occlusion: dict[int, int] | None = None,
    given: dict[int, torch.Tensor] | None = None, background_rotation: torch.Tensor | None = None,
) -> FrameSolution:
    dtype, device = problem.points0.dtype, problem.points0.device
    b = problem.n_instances
    points = problem.counts(problem.valid).round().long()
    rigid_points = problem.counts(problem.rigid_valid).round().long()
    rs = ransac(problem, problem.rigid_valid, config.ransac)
    if config.ransac.unturned_objects:
        rs = with_unturned_objects(problem, problem.rigid_valid, rs, config.ransac, rotation=background_rotation)
    if given:
        rs = with_given_motions(problem, problem.rigid_valid, rs, given, config.ransac)
    init = from_rotation_translation(rs.rotation, rs.translation).detach()
    enough = rigid_points >= config.min_points
    active = enough & rs.ok
    is_bg = problem.instance_ids == 0
    weights = torch.where(
        is_bg[:, None],
        torch.tensor(config.background_weights, dtype=dtype, device=device),
        torch.tensor(config.foreground_weights, dtype=dtype, device=device),
    )
    # alpha_p: RANSAC inliers. For the photometric term, pixels without a 3D correspondence
    # (no flow or no D1) cannot be tested by RANSAC; they stay in when the instance uses
    # photometry only (the background default), so a flow hole does not blank a road region.
    photo_only = (weights[:, 1] == 0) & (weights[:, 2] == 0)
    untested = problem.valid & ~problem.rigid_valid & problem.per_chunk(photo_only)[:, None]
    alpha = (rs.inliers | untested).to(dtype)
    gn = solve(problem, init, alpha, weights, active, config.gauss_newton)
    bg = int(torch.nonzero(is_bg)[0, 0]) if bool(is_bg.any()) else None
    static = _explained_by_background(problem, gn, weights, bg, active, config)
    inlier_counts = rs.inlier_count.round().long()
    statuses = []
    for i in range(b):
        inst_id = int(problem.instance_ids[i])
        before = (pixels_before_occlusion or {}).get(inst_id, 0)
        if not bool(enough[i]) and before >= config.min_points and int(points[i]) < config.min_points:
            reason = ALL_OCCLUDED
        elif not bool(enough[i]):
            reason = TOO_FEW_POINTS
        elif not bool(rs.ok[i]):
            reason = RANSAC_FAILED
        elif bool(static[i]):
            reason = STATIC
        else:
            reason = gn.reasons[i]
        ok = bool(active[i]) and bool(gn.ok[i])
        statuses.append(
            InstanceStatus(
                instance_id=int(problem.instance_ids[i]),
                ok=ok,
                converged=bool(gn.converged[i]) and ok,
                iterations=int(gn.iterations[i]),
                energy=float(gn.energy[i].detach()) if bool(torch.isfinite(gn.energy[i])) else 0.0,
                reason=reason,
                points=int(points[i]),
                inliers=int(inlier_counts[i]),
            )
        )
    ok_mask = torch.tensor([s.ok for s in statuses], dtype=torch.bool, device=device)
    eye4 = torch.eye(4, dtype=dtype, device=device).expand(b, 4, 4)
    motions = torch.where(ok_mask[:, None, None], gn.motion, eye4)
    cov = torch.where(ok_mask[:, None, None], gn.covariance, torch.eye(6, dtype=dtype, device=device) * 1e6)
    if bool(static.any()):
        motions = torch.where(static[:, None, None], motions[bg], motions)
        cov = torch.where(static[:, None, None], cov[bg], cov)
    return FrameSolution(
        instance_ids=[int(i) for i in problem.instance_ids.tolist()],
        motions=motions,
        covariances=cov,
        statuses=statuses,
        problem=problem,
        initial_motions=init,
        inliers=rs.inliers,
    )
