"""One pair's whole solve stage: rigid motions, instance masks that follow them, dense outputs.

1. ``solve_frame`` on the instance map the cues gave (RANSAC + IRLS Gauss-Newton per instance);
2. ``refine_instances``: pixels near each solved object go to whichever motion explains their
   cues best (the background's or the object's), so a mask that leaked onto the road or missed
   the wheels is corrected; objects whose masks changed are solved again on the new masks;
3. dense composition (paper Eq. 10);
4. never worse than the cues: an object whose motion failed, or whose single rigid motion does
   not explain most of its own pixels' flow (mis-segmented or not rigid), keeps the raw cues on
   its pixels, and its status says why ('not_rigid', or the failure's reason); a pixel without
   depth (so without a rigid flow) keeps its measured flow where that passed the
   forward-backward check;
5. the ego check (:class:`EgoCheck`): a background motion that explains the images no better
   than no motion at all (two sets too far apart to share anything: the flow failed and the
   solve settled near standing still) fails with status 'ego_inconsistent', so no odometry is
   made of it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import torch

from drisf_ros.core import fused
from drisf_ros.core.assign import (AssignConfig, DenseCues, fill_object_disparity, mean_costs_at, object_boxes, refine_instances,
                                   rigid_agreement, rigid_flow)
from drisf_ros.core.compose import DenseSceneFlow, dense_scene_flow, keep_raw_cues
from drisf_ros.core.gauss_newton import STATIC
from drisf_ros.core.geometry import MAX_DEPTH, MIN_DEPTH, StereoCamera, backproject, finite_vectors, flat_nonzero, lower_median
from drisf_ros.core.problem import photometric_image, sample_image
from drisf_ros.core.solver import FrameSolution, SolverConfig, grid_at, grid_stride, pair_masks, present_ids, solve_frame
from drisf_ros.core.sparse_ego import SPARSE_EGO

NOT_RIGID = 'not_rigid'
EGO_INCONSISTENT = 'ego_inconsistent'


@dataclass(frozen=True)
class EgoCheck:
    """The background's motion must explain the images: over the background pixels it keeps in
    view, the median |L1(p + F_rigid) - L0(p)| (grey in [0, 1]) must be at most ``still_ratio``
    times the same median with no motion (L1(p)), unless it is under ``residual_floor`` (noise
    and illumination change: a car standing still passes). On the shared odometry sequence
    (docs/node.md) solved spans of up to 18 frames had ratios <= 0.57 and the failed ones,
    whose motions were metres off, >= 0.78; consecutive frames ~0.2.

    ``unmatched_still_ratio``: the ratio for a pair that skipped sets whose sparse matches gave
    no motion (core.sparse_ego: too few matches or inliers, PnP failed), i.e. whose two views
    share little: there a dense motion must explain the images clearly better than no motion.
    Under a 30 Hz live input a pair 34 frames (40 m) apart on that sequence was accepted with
    a ratio just under 0.75 and a motion of 1 m (``for_unmatched``)."""

    enabled: bool = True
    still_ratio: float = 0.75
    residual_floor: float = 0.05
    min_pixels: int = 500
    max_pixels: int | None = 20_000  # measured on a regular grid of about this many (None: all)
    unmatched_still_ratio: float = 0.6

    def for_unmatched(self) -> EgoCheck:
        """This check for a pair whose sparse ego motion failed (the stricter ratio)."""
        return replace(self, still_ratio=min(self.still_ratio, self.unmatched_still_ratio))


@dataclass(frozen=True)
class EgoAgreement:
    """What :func:`ego_agreement` measured: the two medians and over how many pixels."""

    residual: float
    still_residual: float
    pixels: int

    def consistent(self, check: EgoCheck) -> bool:
        if self.pixels < check.min_pixels or self.residual <= check.residual_floor:
            return True
        return self.residual <= check.still_ratio * self.still_residual


def ego_samples(grey0: torch.Tensor, grey1: torch.Tensor, flow_rigid: torch.Tensor, mask: torch.Tensor,
                max_pixels: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """What :func:`ego_agreement` measures, per pixel: |grey1(p + F(p)) - grey0(p)| and
    |grey1(p) - grey0(p)| at the ``mask`` pixels of a regular grid of about ``max_pixels`` (None:
    all) whose rigid-flow target is inside the image, in row-major order. In one compiled pass
    where the kernel serves (fused.ego_samples, these values to the bit)."""
    stride = 1 if max_pixels is None else grid_stride(int(mask.sum()), max_pixels)
    compiled = fused.ego_samples(grey0, grey1, flow_rigid, mask, stride)
    if compiled is not None:
        return compiled
    mask = mask & grid_at(mask, stride)
    h, w = mask.shape
    at = flat_nonzero(mask)  # flat indices: index_select is ~3x faster than (rows, cols) indexing
    rows, cols = at // w, at % w
    target = torch.stack([cols.to(flow_rigid.dtype), rows.to(flow_rigid.dtype)], dim=-1)
    target += flow_rigid.reshape(h * w, 2).index_select(0, at)
    inside = torch.isfinite(target).all(-1) & (target[:, 0] >= 0) & (target[:, 0] <= w - 1)
    inside &= (target[:, 1] >= 0) & (target[:, 1] <= h - 1)
    at, target = at[inside], target[inside]
    warped = sample_image(grey1[None, None].to(flow_rigid.dtype), target)[:, 0]
    before = grey0.reshape(-1).index_select(0, at).to(warped.dtype)
    return (warped - before).abs(), (grey1.reshape(-1).index_select(0, at).to(warped.dtype) - before).abs()


def ego_agreement(grey0: torch.Tensor, grey1: torch.Tensor, flow_rigid: torch.Tensor, mask: torch.Tensor,
                  max_pixels: int | None = None) -> EgoAgreement:
    """Photometric agreement of the ``mask`` pixels' rigid flow against no motion (EgoCheck),
    measured on at most about ``max_pixels`` of them (a regular grid; None: all): the medians of
    :func:`ego_samples` (torch's, the lower middle value)."""
    moved, still = ego_samples(grey0, grey1, flow_rigid, mask, max_pixels)
    if not moved.numel():
        return EgoAgreement(float('nan'), float('nan'), 0)
    if moved.device.type == 'cpu':
        return EgoAgreement(lower_median(moved.numpy()), lower_median(still.numpy()), int(moved.numel()))
    return EgoAgreement(float(moved.median()), float(still.median()), int(moved.numel()))


@dataclass(frozen=True)
class MeasuredBackground:
    """The background's motion (X1 = T X0, (4, 4)) and its (6, 6) left-tangent covariance
    measured another way (core.sparse_ego, from ``matches`` with ``inliers`` agreeing): the
    background's solve starts from it, and where that solve fails or the ego check rejects it,
    it is the background's motion (status reason ``sparse_ego``), the dense outputs composed
    with it."""

    motion: torch.Tensor
    covariance: torch.Tensor
    matches: int
    inliers: int


def _with_measured_background(solution: FrameSolution, measured: MeasuredBackground) -> FrameSolution:
    bg = solution.index_of(0)
    motions, cov = solution.motions.clone(), solution.covariances.clone()
    motions[bg] = measured.motion.to(motions.dtype)
    cov[bg] = measured.covariance.to(cov.dtype)
    statuses = list(solution.statuses)
    statuses[bg] = replace(statuses[bg], ok=True, converged=True, iterations=0, energy=0.0, reason=SPARSE_EGO,
                           points=measured.matches, inliers=measured.inliers)
    return replace(solution, motions=motions, covariances=cov, statuses=statuses)


@dataclass
class SceneSolution:
    """The final solution, its dense outputs, the map it was solved on and what the stage did.

    ``explained``: per object id, the share of its pixels its rigid flow explains (None where
    not measured); ``ego``: the ego check's measurement (None when not run); ``raw_objects``:
    ids whose pixels kept the raw cues; ``timings_ms``: 'refine' (the pixel assignment) and 'resolve' (the second solve, 0 when the masks did not change) of the solve stage's time.
    """

    solution: FrameSolution
    dense: DenseSceneFlow
    instance_map: torch.Tensor
    explained: dict[int, float | None]
    raw_objects: list[int]
    timings_ms: dict[str, float] = field(default_factory=dict)
    ego: EgoAgreement | None = None


def solve_scene(
    camera: StereoCamera,
    instance_map: torch.Tensor,
    cues: DenseCues,
    solver: SolverConfig,
    assign: AssignConfig,
    matches: torch.Tensor | None = None,
    ego_check: EgoCheck | None = None,
    measured_background: MeasuredBackground | None = None,
) -> SceneSolution:
    """Dense cues (tensors in ``cues``) and a first instance map -> the whole solve stage's result.

    ``measured_background``: the background's motion measured another way; its solve starts from
    it instead of its RANSAC winner, and it stands where that solve fails (MeasuredBackground)."""

    # The occlusion mask and the smoothed t1 disparity, once for the first solve and the re-solve.
    if cues.occluded is not None and cues.smoothed_disparity1 is not None:
        occluded, smoothed1 = cues.occluded, cues.smoothed_disparity1
    else:
        occluded, smoothed1 = pair_masks(cues.disparity0, cues.disparity1, cues.valid1, cues.flow, solver)
    image1 = photometric_image(cues.grey1)

    def solve(ids: torch.Tensor, only: list[int] | None = None, given: dict[int, torch.Tensor] | None = None,
              background_rotation: torch.Tensor | None = None, smoothed0: torch.Tensor | None = None) -> FrameSolution:
        return solve_frame(
            camera=camera, instance_map=ids, disparity0=cues.disparity0, valid0=cues.valid0,
            disparity1=cues.disparity1, valid1=cues.valid1, flow=cues.flow, flow_valid=cues.flow_valid,
            grey0=cues.grey0, grey1=cues.grey1, config=solver, matches=matches, instance_ids=only,
            occluded=occluded, smoothed_disparity1=smoothed1, image1=image1, given=given,
            background_rotation=background_rotation, smoothed_disparity0=smoothed0,
        )

    # The cues' smoothed D0 is on the first map (cues' instances): the first solve's only.
    first = solve(instance_map, given=None if measured_background is None else {0: measured_background.motion},
                  smoothed0=cues.smoothed_disparity0)
    if measured_background is not None and not first.statuses[first.index_of(0)].ok:
        first = _with_measured_background(first, measured_background)
    solution = _merge_static(camera, first, instance_map, cues, assign)
    timings = {'refine': 0.0, 'resolve': 0.0}
    depth_outliers = torch.zeros_like(cues.valid0)
    if assign.enabled:
        motions = _usable_motions(solution)
        if 0 in motions and len(motions) > 1:
            start = time.perf_counter()
            assignment = refine_instances(cues, instance_map, motions, assign)
            new_map = assignment.instance_map
            if assignment.depth_outliers is not None:
                depth_outliers = assignment.depth_outliers
            timings['refine'] = (time.perf_counter() - start) * 1e3
            if not torch.equal(new_map, instance_map):
                start = time.perf_counter()
                # Only the objects whose masks changed are solved again; the background (it
                # gave or took a few pixels at object edges) and the others keep their motions.
                # (An object's mask changed where the maps differ and either names it: one pass
                # over the image, not two per object.)
                moved = new_map != instance_map
                touched = set(torch.cat([new_map[moved], instance_map[moved]]).unique().tolist())
                changed = [k for k in motions if k > 0 and k in touched]
                present = set(present_ids(new_map))
                # Their unturned hypotheses take the solved background's rotation.
                resolve = [k for k in changed if k in present]
                resolved = solve(new_map, resolve, background_rotation=motions[0][:3, :3]) if resolve else None
                instance_map = new_map
                # Only the re-solved objects can change their static verdict (the others kept
                # their masks and motions, so the test would give what it gave).
                solution = _merge_static(camera, _splice(solution, resolved, present), instance_map, cues, assign,
                                         only=set(resolved.instance_ids) if resolved is not None else set())
                timings['resolve'] = (time.perf_counter() - start) * 1e3
    # Object pixels without depth get their object's flow and D1-warp at a depth filled from the
    # object's own pixels (one composition for all pixels); their D0 and scene flow stay unknown.
    if assign.fill_without_depth:
        fill, filled = fill_object_disparity(cues.disparity0, cues.valid0 & ~depth_outliers, instance_map)
        disparity0 = torch.where(filled, fill, cues.disparity0)  # measured values (and their gradients) kept
    else:
        disparity0, filled = cues.disparity0, torch.zeros_like(cues.valid0)
    dense = _depth_unknown(dense_scene_flow(camera, solution, instance_map, disparity0, cues.valid0 | filled,
                                                   solver.gauss_newton.kernel), filled)
    ego = None
    check = ego_check or EgoCheck()
    bg_index = solution.index_of(0) if 0 in solution.instance_ids else None
    # (A measured motion standing in for a failed solve is not checked: over the spans where the
    # dense solve fails, the photometric check rejects the true motion too.)
    if (check.enabled and bg_index is not None and solution.statuses[bg_index].ok
            and solution.statuses[bg_index].reason != SPARSE_EGO):
        ego = ego_agreement(cues.grey0, cues.grey1, dense.flow_rigid, (instance_map == 0) & dense.valid, check.max_pixels)
        if not ego.consistent(check):
            if measured_background is not None:
                solution = _with_measured_background(solution, measured_background)
            else:
                statuses = list(solution.statuses)
                statuses[bg_index] = replace(statuses[bg_index], ok=False, converged=False, reason=EGO_INCONSISTENT)
                solution = replace(solution, statuses=statuses)
            dense = _depth_unknown(dense_scene_flow(camera, solution, instance_map, disparity0, cues.valid0 | filled,
                                                   solver.gauss_newton.kernel), filled)

    solution, raw, explained, raw_objects = _not_rigid(solution, dense, instance_map, cues, filled, assign)
    if assign.raw_flow_without_depth:
        # A pixel without depth has no rigid flow although its instance has a motion; its
        # measured flow, where it passed the forward-backward check, is the best estimate there
        # is (and D1 warped by it). A rejected motion's pixels stay without output.
        if (fused.serves_cpu_float32(dense.flow_rigid, cues.flow) and dense.motion_source.dtype == torch.int64
                and raw.dtype == torch.bool and raw.is_contiguous()):
            fused.raw_without_depth(raw, dense.motion_source, dense.flow_rigid, cues.flow_valid, cues.flow)
        else:
            no_rigid = (dense.motion_source >= 0) & ~finite_vectors(dense.flow_rigid)
            raw |= no_rigid & cues.flow_valid & finite_vectors(cues.flow)
    # (This pair's dense maps are composed above for it alone.)
    dense = keep_raw_cues(camera, dense, raw, cues.disparity1, cues.valid1, cues.flow,
                          in_place=not fused.records_gradient(dense.scene_flow, dense.flow_rigid, dense.disparity_warp))
    if bool(depth_outliers.any()):
        # D0 stays the stereo cue's everywhere it has one (the method's D0 is its input); only
        # the motion was applied at the object's depth there, so their scene flow stays unknown.
        measured = depth_outliers & cues.valid0
        dense = replace(dense, disparity0=torch.where(measured, cues.disparity0.to(dense.disparity0.dtype), dense.disparity0))
    return SceneSolution(solution, dense, instance_map, explained, raw_objects, timings, ego)


def _not_rigid(solution: FrameSolution, dense: DenseSceneFlow, instance_map: torch.Tensor, cues: DenseCues,
               filled: torch.Tensor, assign: AssignConfig) -> tuple[FrameSolution, torch.Tensor, dict[int, float | None], list[int]]:
    """Objects whose single rigid motion does not explain most of their own flow -> (solution
    with their status 'not_rigid', (H, W) their pixels, per object the share explained, their ids)."""
    explained: dict[int, float | None] = {}
    raw_objects: list[int] = []
    raw = torch.zeros_like(instance_map, dtype=torch.bool)
    statuses = list(solution.statuses)
    bg_ok = any(s.instance_id == 0 and s.ok for s in statuses)
    for index, status in enumerate(statuses):
        inst = status.instance_id
        if inst <= 0 or status.reason == STATIC:
            continue
        mask = (instance_map == inst) & cues.flow_valid & ~filled
        # The motion its pixels took (its own, or the background's when its solve failed) must
        # explain most of its own flow; otherwise the raw cues are the better answer there.
        share, n = rigid_agreement(dense.flow_rigid, cues.flow, mask)
        explained[inst] = share if n else None
        if not n or share >= assign.min_explained or not bg_ok:
            continue
        raw |= instance_map == inst
        raw_objects.append(inst)
        if status.ok:
            statuses[index] = replace(status, ok=False, converged=False, reason=NOT_RIGID)
    if raw_objects:
        solution = replace(solution, statuses=statuses)
    return solution, raw, explained, raw_objects


def _unsupported(cues: DenseCues, own: torch.Tensor, background: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor,
                 assign: AssignConfig) -> bool:
    """True when the evidence that does not come from the flow (brightness and t1 disparity where
    each motion sends the object's pixels (rows[i], cols[i])) favours the background's motion:
    the object's own motion then only follows a flow that is wrong there (smeared across an
    occlusion boundary)."""
    no_flow = replace(assign, weights=(0.0, assign.weights[1], assign.weights[2]))
    c_own, c_bg = mean_costs_at(cues, [own, background], rows, cols, no_flow)
    return bool(c_bg <= c_own)


def _pixels_of(mask: torch.Tensor, box: tuple[slice, slice]) -> tuple[torch.Tensor, torch.Tensor]:
    """(rows, cols) in the whole image of the True pixels of ``mask`` (on ``box``), row-major."""
    at = flat_nonzero(mask)
    width = mask.shape[1]
    return at // width + box[0].start, at % width + box[1].start


def _merge_static(camera: StereoCamera, solution: FrameSolution, instance_map: torch.Tensor, cues: DenseCues,
                  assign: AssignConfig, only: set[int] | None = None) -> FrameSolution:
    """Objects whose solved motion moves their own points within ``static_flow_px`` (median, in
    flow and t1 disparity) of where the background's motion moves them are static: they take
    the background's motion and covariance, reason 'static', as the solver's own test does. A
    motion no image can tell from the background's is not evidence of a moving object.
    ``only``: test just these ids (None: every object)."""
    if 0 not in solution.instance_ids or not solution.statuses[solution.index_of(0)].ok:
        return solution
    bg = solution.index_of(0)
    statuses = list(solution.statuses)
    motions, cov = solution.motions.clone(), solution.covariances.clone()
    changed = False
    tested = [index for index, status in enumerate(statuses) if status.instance_id > 0 and status.ok
              and status.reason != STATIC and (only is None or status.instance_id in only)]
    boxes = object_boxes(instance_map.cpu().numpy(), [statuses[index].instance_id for index in tested])
    for index in tested:
        status = statuses[index]
        box = boxes.get(status.instance_id)
        if box is None:
            continue
        # On the object's box: the same pixels in the same (row-major) order as on the whole map.
        own = instance_map[box] == status.instance_id
        sel = own & cues.valid0[box]
        rows, cols = _pixels_of(sel, box)
        pu, pv = cols.to(cues.disparity0.dtype), rows.to(cues.disparity0.dtype)
        apart = _apart(camera, pu, pv, cues.disparity0[box][sel], solution.motions[index], solution.motions[bg])
        if apart is None:
            continue
        if apart < assign.static_flow_px or _unsupported(
                cues, solution.motions[index], solution.motions[bg], *_pixels_of(own, box), assign):
            statuses[index] = replace(status, reason=STATIC)
            motions[index], cov[index] = solution.motions[bg], solution.covariances[bg]
            changed = True
    if not changed:
        return solution
    return replace(solution, statuses=statuses, motions=motions, covariances=cov)


def _apart(camera: StereoCamera, pu: torch.Tensor, pv: torch.Tensor, disparity: torch.Tensor, motion: torch.Tensor,
           background: torch.Tensor) -> float | None:
    """The median over pixels (pu, pv) with a t0 point of how far ``motion`` moves it from where
    ``background`` does: the larger of the two rigid flows' difference and of the two t1
    disparities' (px); None where no pixel has a point. By the compiled kernel where it serves."""
    if fused.serves_cpu_float32(disparity, motion, background, pu, pv):
        apart = fused.static_apart(camera, pu, pv, disparity, motion, background, camera.fxb / MAX_DEPTH, MIN_DEPTH)
        return lower_median(apart.numpy()) if apart.numel() else None
    pts, ok = backproject(camera, pu, pv, disparity)
    if not bool(ok.any()):
        return None
    pts, pu, pv = pts[ok], pu[ok], pv[ok]
    f_k, d_k, _ = rigid_flow(camera, motion, pts, pu, pv)
    f_0, d_0, _ = rigid_flow(camera, background, pts, pu, pv)
    return float(torch.maximum((f_k - f_0).norm(dim=-1), (d_k - d_0).abs()).median())


def _splice(first: FrameSolution, resolved: FrameSolution | None, present: set[int]) -> FrameSolution:
    """``first`` with the instances of ``resolved`` replaced by their new solutions and the ids
    no longer ``present`` in the map dropped. ``problem``, ``initial_motions`` and ``inliers``
    stay those of ``first`` (its full solve)."""
    keep = [i for i in first.instance_ids if i == 0 or i in present]
    rows: list[tuple[FrameSolution, int]] = []
    for i in keep:
        if resolved is not None and i in resolved.instance_ids:
            rows.append((resolved, resolved.index_of(i)))
        else:
            rows.append((first, first.index_of(i)))
    return replace(
        first,
        instance_ids=keep,
        motions=torch.stack([sol.motions[j] for sol, j in rows]),
        covariances=torch.stack([sol.covariances[j] for sol, j in rows]),
        statuses=[sol.statuses[j] for sol, j in rows],
    )


def _usable_motions(solution: FrameSolution) -> dict[int, torch.Tensor]:
    """id -> motion for the solved background and the solved, moving objects."""
    out = {}
    for index, status in enumerate(solution.statuses):
        if status.ok and (status.instance_id == 0 or status.reason != STATIC):
            out[status.instance_id] = solution.motions[index]
    return out


def _depth_unknown(dense: DenseSceneFlow, filled: torch.Tensor) -> DenseSceneFlow:
    """``dense`` with D0, the scene flow and validity unknown at the ``filled`` pixels (their
    depth was filled in, not measured); their flow and D1-warp stay."""
    if not bool(filled.any()):
        return dense
    # Written at the filled pixels only (a where over the (H, W, 3) scene flow broadcasts the mask, ~3 ms).
    at = flat_nonzero(filled)
    disparity0 = dense.disparity0.clone(memory_format=torch.contiguous_format)
    scene_flow = dense.scene_flow.clone(memory_format=torch.contiguous_format)
    disparity0.view(-1).index_fill_(0, at, float('nan'))
    scene_flow.view(-1, 3).index_fill_(0, at, float('nan'))
    return replace(dense, disparity0=disparity0, scene_flow=scene_flow, valid=dense.valid & ~filled)
