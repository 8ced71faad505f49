"""Geometric + motion instance proposals: the built-in instance cue (no Mask R-CNN weights here).

Steps, all from D0, D1 and the flow of one pair:
1. ground plane: RANSAC plane through the 3D points of the lower image half;
2. ego motion: the dominant rigid motion of all 3D-3D correspondences (core RANSAC, one
   instance covering the whole image) — the static world; or, where the pair has one, the
   static world's motion measured another way (``InstanceContext.static_motion``);
3. motion evidence: the residual between the measured flow / t1 disparity and what the ego
   motion predicts for each pixel; pixels above ground with a large residual move on their own;
4. candidates: connected components of moving, non-ground pixels, cut at depth discontinuities,
   then grown over neighbouring non-ground pixels of similar disparity (a car's weakly textured
   panels carry little flow evidence but share the car's depth); and whole above-ground
   segments (cut at depth edges) whose *median* residual is above a lower threshold, which finds
   cars moving slowly relative to the camera;
5. each candidate gets its own RANSAC motion; a candidate whose motion predicts the same flow
   as the ego motion is static after all and merges back into the background.

External masks (``InstanceContext.external``) are kept as they are; motion proposals are added
only where no external instance lies, so a moving car the detector missed is still found
(the paper's stated failure: a missed car is given the ego motion).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from drisf_ros.core import fused
from drisf_ros.core.geometry import backproject, from_rotation_translation, ground_pixels, lower_median, pixel_grid
from drisf_ros.core.problem import build_problem
from drisf_ros.core.ransac import RansacConfig, ransac
from drisf_ros.cues.base import InstanceContext, InstanceMap


# A t1 disparity this much above the one the ego motion predicts means something nearer hides the point.
HIDDEN_DISPARITY_PX = 2.0


def components(mask: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """The 4-connected components of a uint8 ``mask``: their count (the background included),
    int32 labels and (n, 5) statistics as cv2.connectedComponentsWithStats gives them (CC_STAT_*
    columns; callers read rows 1 .. n - 1). OpenCV's labelling, and the compiled statistics where
    they serve: OpenCV's own statistics pass costs ~6x its labelling."""
    n, labels = cv2.connectedComponents(mask, connectivity=4, ltype=cv2.CV_32S)
    stats = fused.component_stats(labels, n)
    if stats is None:
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=4)
    return n, labels, stats


def _part_window(width: int) -> int:
    """The odd blur window of ``MotionProposals._moving_parts``: ~15 px at KITTI's 1242 px width."""
    return max(3, int(round(15 * width / 1242.0)) | 1)


@dataclass(frozen=True)
class ProposalConfig:
    ground_tolerance_m: float = 0.25
    max_object_height_m: float = 3.0
    flow_residual_px: float = 3.0
    disparity_residual_px: float = 2.0
    min_area_fraction: float = 0.002
    depth_edge_px: float = 2.0
    grow_iterations: int = 8
    grow_disparity_px: float = 1.5
    static_flow_px: float = 1.5
    segment_flow_residual_px: float = 1.0
    segment_disparity_residual_px: float = 0.5
    max_segment_fraction: float = 0.1
    ego_stride: int = 2
    # RANSAC restarts of the ego motion and of each candidate's motion (the fast profile: 2).
    ransac_restarts: int = 5
    seed: int = 0


class MotionProposals:
    """Instance provider 'proposals': external masks (if any) plus moving-object proposals."""

    name = 'proposals'

    def __init__(self, **options) -> None:
        self.config = ProposalConfig(**options)
        self._constants: dict[tuple[int, int], tuple[np.ndarray, torch.Tensor, torch.Tensor]] = {}

    def instances(self, context: InstanceContext) -> InstanceMap:
        """Motion proposals for one pair (the module docstring lists the steps).

        Why one function (~115 lines): the five steps (ground plane, ego motion, motion evidence,
        candidates, per-candidate motion) share the back-projected points, validity masks and the
        ego fit; they run in the module docstring's order.
        """
        cfg = self.config
        cam = context.camera
        h, w = context.disparity0.shape
        dt = torch.float32
        d0 = torch.as_tensor(context.disparity0, dtype=dt)
        # The problems' gather keeps only finite, positive D0 itself, and ok0 (finite, above the
        # far limit) implies both: the valid flags go as they are.
        v0 = torch.as_tensor(context.valid0).to(torch.bool)
        d1 = torch.as_tensor(context.disparity1, dtype=dt)
        v1 = torch.as_tensor(context.valid1)
        flow = torch.as_tensor(context.flow, dtype=dt)
        fv = torch.as_tensor(context.flow_valid)
        u, v = pixel_grid(h, w, dt)
        x0, ok0 = backproject(cam, u, v, d0)
        ok0 = ok0 & v0

        ids = np.zeros((h, w), np.int32)
        classes: dict[int, str] = {}
        taken = np.zeros((h, w), bool)
        if context.external is not None:
            ext = np.asarray(context.external).astype(np.int64)
            ids = np.where(ext > 0, ext, 0).astype(np.int32)
            taken = ids > 0
            for i in np.unique(ids[taken]):
                classes[int(i)] = 'external'

        ground = ground_pixels(x0, ok0, cfg.ground_tolerance_m, cfg.seed)
        above = ok0 & ~ground & (self._height_above(x0, ground, ok0) < cfg.max_object_height_m)
        sparse, no_grey, no_image = self._constant_maps(h, w)
        cues = dict(camera=cam, disparity0=d0, valid0=v0, disparity1=d1, valid1=v1, flow=flow, flow_valid=fv,
                    grey0=no_grey, grey1=no_grey, image1=no_image)
        if context.static_motion is not None:
            # Measured another way (the sparse ego motion of a pair that skipped sets): over such
            # spans most of the dense flow is wrong and a RANSAC on it settles near standing still.
            ego_inv = torch.as_tensor(np.asarray(context.static_motion), dtype=dt)
        else:
            grid = np.where(taken, -1, sparse) if context.external is not None else sparse
            bg_problem = build_problem(instance_map=torch.as_tensor(grid), instance_ids=[0], **cues)
            rs = ransac(bg_problem, bg_problem.rigid_valid, RansacConfig(restarts=cfg.ransac_restarts, seed=cfg.seed))
            if not bool(rs.ok[0]):
                return InstanceMap(ids, classes)
            ego_inv = from_rotation_translation(rs.rotation[0], rs.translation[0])

        # The residuals are read only above the ground: elsewhere they are 0 and mostly not computed.
        flow_res, disp_res = self._ego_residuals(cam, ego_inv, x0, u, v, flow, d1, v1, wanted=above)
        moving = above & fv & ((flow_res > cfg.flow_residual_px) | (disp_res > cfg.disparity_residual_px))
        moving_np = moving.numpy() & ~taken

        # Cut the moving mask at depth discontinuities so touching objects separate.
        d0_np = np.where(ok0.numpy(), context.disparity0, 0).astype(np.float32, copy=False)
        gx = np.abs(cv2.Sobel(d0_np, cv2.CV_32F, 1, 0, ksize=3)) / 4
        gy = np.abs(cv2.Sobel(d0_np, cv2.CV_32F, 0, 1, ksize=3)) / 4
        edge = np.maximum(gx, gy) > cfg.depth_edge_px
        mask = (moving_np & ~edge).astype(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        n, labels, stats = components(mask)
        min_area = max(20, int(cfg.min_area_fraction * h * w))
        grow_ok = above.numpy() & ~taken
        next_id = int(ids.max()) + 1
        candidates = []
        for label in range(1, n):
            if stats[label, cv2.CC_STAT_AREA] < min_area:
                continue
            region = self._grow(labels == label, d0_np, grow_ok, cfg)
            candidates.append(region)
        # Objects moving slowly relative to the camera (a car ahead at the ego's speed) leave
        # per-pixel residuals under the thresholds; their median over a whole above-ground
        # segment still stands out from the static world's.
        covered = np.zeros((h, w), bool)
        for region in candidates:
            covered |= region
        candidates += self._slow_movers(grow_ok & ~edge & ~covered, flow_res.numpy(), disp_res.numpy(), fv.numpy(),
                                        min_area, cfg)
        if not candidates:
            return InstanceMap(ids, classes)

        # A pixel in several candidates goes to the first: written last to first.
        cand_map = np.zeros((h, w), np.int64)
        for k in range(len(candidates), 0, -1):
            cand_map[candidates[k - 1]] = k
        cand_problem = build_problem(instance_map=torch.as_tensor(cand_map), instance_ids=list(range(1, len(candidates) + 1)),
                                     **cues)
        crs = ransac(cand_problem, cand_problem.rigid_valid, RansacConfig(restarts=cfg.ransac_restarts, seed=cfg.seed + 1))
        chunk_count = torch.bincount(cand_problem.chunk_instance, minlength=len(candidates))
        chunk_start = torch.cumsum(chunk_count, 0) - chunk_count
        for k in range(len(candidates)):
            if not bool(crs.ok[k]):
                continue
            motion = from_rotation_translation(crs.rotation[k], crs.translation[k])
            # The candidate's back-projected points are its problem's valid points (x0 under
            # region & ok0, in the same order), without another full-image mask; its chunks are
            # one contiguous run.
            first = int(chunk_start[k])
            chunks = slice(first, first + int(chunk_count[k]))
            if self._same_as_ego(cam, motion, ego_inv, cand_problem.points0[chunks], cand_problem.valid[chunks], cfg):
                continue
            region = cand_map == k + 1
            ids[region] = next_id
            classes[next_id] = 'moving'
            next_id += 1
        return InstanceMap(ids, classes)

    def _constant_maps(self, h: int, w: int) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
        """For (h, w) images, built once (read only): the ego problem's pixel grid (0 on every
        ``ego_stride``-th pixel each way, -1 elsewhere: the ego motion only seeds the motion test,
        so that is plenty) and the zero brightness both problems are given (3D-3D
        correspondences only: RANSAC needs no brightness)."""
        key = (h, w)
        if key not in self._constants:
            sparse = np.full((h, w), -1, np.int64)
            sparse[:: self.config.ego_stride, :: self.config.ego_stride] = 0
            self._constants = {key: (sparse, torch.zeros(h, w), torch.zeros(1, 3, h, w))}
        return self._constants[key]

    @staticmethod
    def _height_above(x0: torch.Tensor, ground: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
        """Approximate height (m) above the ground: camera y of the median ground point minus y.
        (torch's median, the lower one, by numpy's mask and partial sort: the same value in half
        the time; the ground points are finite.)"""
        if bool(ground.any()):
            ys = x0.cpu().numpy()[..., 1][ground.cpu().numpy()]
            ground_y = torch.tensor(lower_median(ys), dtype=x0.dtype, device=x0.device)
        else:
            ground_y = torch.tensor(1.65, dtype=x0.dtype)
        return ground_y - x0[..., 1]

    @staticmethod
    def _ego_residuals(cam, ego_inv, x0, u, v, flow, d1, v1, wanted: torch.Tensor | None = None, kernel: str = 'auto'):
        """Flow (px) and t1-disparity (px) disagreement with the ego-motion prediction, where
        ``wanted`` (everywhere without it; 0 elsewhere); by the compiled kernel
        (core/fused_residuals.c) where it serves, else eager torch."""
        if fused.available(kernel, x0.dtype, x0.device) and x0.dtype == torch.float32:
            return fused.ego_residuals(cam, ego_inv, x0, flow, d1, v1, HIDDEN_DISPARITY_PX, wanted)
        flow_res, disp_res = MotionProposals._ego_residuals_eager(cam, ego_inv, x0, u, v, flow, d1, v1)
        if wanted is None:
            return flow_res, disp_res
        return (torch.where(wanted, flow_res, torch.zeros_like(flow_res)),
                torch.where(wanted, disp_res, torch.zeros_like(disp_res)))

    @staticmethod
    def _ego_residuals_eager(cam, ego_inv, x0, u, v, flow, d1, v1):
        xp = x0 @ ego_inv[:3, :3].T + ego_inv[:3, 3]
        z = xp[..., 2].clamp_min(0.1)
        pu = cam.fx * xp[..., 0] / z + cam.cx
        pv = cam.fy * xp[..., 1] / z + cam.cy
        flow_res = torch.hypot(pu - u - flow[..., 0], pv - v - flow[..., 1])
        h, w = u.shape
        qu = (u + flow[..., 0]).round().clamp(0, w - 1).long()
        qv = (v + flow[..., 1]).round().clamp(0, h - 1).long()
        d1q = d1[qv, qu]
        disp_res = torch.where(v1[qv, qu], (cam.fxb / z - d1q).abs(), torch.zeros_like(z))
        # Where the ego motion sends a static point behind something nearer at t1, the point is
        # hidden: its measured flow is a guess (often the occluder's), not evidence that it moves.
        eu = pu.nan_to_num(-1.0).round().long()
        ev = pv.nan_to_num(-1.0).round().long()
        inside = (eu >= 0) & (eu < w) & (ev >= 0) & (ev < h)
        d1e = d1[ev.clamp(0, h - 1), eu.clamp(0, w - 1)]
        hidden = inside & v1[ev.clamp(0, h - 1), eu.clamp(0, w - 1)] & (d1e - cam.fxb / z > HIDDEN_DISPARITY_PX)
        flow_res = torch.where(hidden, torch.zeros_like(flow_res), flow_res)
        disp_res = torch.where(hidden, torch.zeros_like(disp_res), disp_res)
        return flow_res.nan_to_num(0.0), disp_res.nan_to_num(0.0)

    @staticmethod
    def _grow(seed: np.ndarray, disparity: np.ndarray, allowed: np.ndarray, cfg: ProposalConfig) -> np.ndarray:
        """Geodesic growth of ``seed`` into allowed pixels whose disparity is close to the seed's."""
        region = seed.copy()
        ref = float(np.median(disparity[seed]))
        similar = allowed & (np.abs(disparity - ref) < cfg.grow_disparity_px + 0.1 * ref)
        kernel = np.ones((3, 3), np.uint8)
        for _ in range(cfg.grow_iterations):
            grown = cv2.dilate(region.astype(np.uint8), kernel).astype(bool) & similar
            grown |= region
            if grown.sum() == region.sum():
                break
            region = grown
        return region

    def _slow_movers(self, allowed: np.ndarray, flow_res: np.ndarray, disp_res: np.ndarray, flow_valid: np.ndarray,
                     min_area: int, cfg: ProposalConfig) -> list[np.ndarray]:
        """Above-ground segments (``allowed``, cut at depth edges) whose median flow or t1
        disparity residual is above the segment thresholds; a segment too large to be an object
        is searched for compact parts that stand out (``_moving_parts``)."""
        h, w = allowed.shape
        n_seg, seg_labels, seg_stats = components(allowed.astype(np.uint8))
        max_area = cfg.max_segment_fraction * h * w
        # Each segment is examined inside its bounding box, grown by the parts' blur window so
        # the window sums match the whole image's (a full-size mask per segment cost ~5 ms a pair).
        margin = _part_window(w) // 2 + 1
        found = []
        for label in range(1, n_seg):
            area = seg_stats[label, cv2.CC_STAT_AREA]
            if area < min_area:
                continue
            x0, y0 = seg_stats[label, cv2.CC_STAT_LEFT], seg_stats[label, cv2.CC_STAT_TOP]
            x1, y1 = x0 + seg_stats[label, cv2.CC_STAT_WIDTH], y0 + seg_stats[label, cv2.CC_STAT_HEIGHT]
            box = np.s_[max(y0 - margin, 0):min(y1 + margin, h), max(x0 - margin, 0):min(x1 + margin, w)]
            region = seg_labels[box] == label
            fres, dres, fvalid = flow_res[box], disp_res[box], flow_valid[box]
            # A car far ahead joins the facades beside it into one wide segment: look inside
            # for compact parts whose residual stands out locally.
            parts = self._moving_parts(region, fres, fvalid, min_area, max_area, cfg, width=w) if area > max_area else [region]
            for part in parts:
                sel = part & fvalid
                if sel.sum() < min_area // 2:
                    continue
                if (median_above(fres, sel, cfg.segment_flow_residual_px)
                        or median_above(dres, sel, cfg.segment_disparity_residual_px)):
                    whole = np.zeros((h, w), bool)
                    whole[box] = part
                    found.append(whole)
        return found

    @staticmethod
    def _moving_parts(region: np.ndarray, flow_res: np.ndarray, flow_valid: np.ndarray, min_area: int, max_area: float,
                      cfg: ProposalConfig, *, width: int) -> list[np.ndarray]:
        """Connected parts of a too-large segment where the local mean flow residual (a window
        ~15 px wide at 1242 px of image ``width``, residuals clipped so one bad match cannot make
        a part) is above ``segment_flow_residual_px``; each part between ``min_area`` and ``max_area``."""
        window = _part_window(width)
        sel = (region & flow_valid).astype(np.float32)
        clipped = np.minimum(flow_res, 3.0 * cfg.segment_flow_residual_px).astype(np.float32) * sel
        count = cv2.blur(sel, (window, window))
        mean = cv2.blur(clipped, (window, window)) / np.maximum(count, 1e-6)
        hot = (region & (count > 0.5) & (mean > cfg.segment_flow_residual_px)).astype(np.uint8)
        n, labels, stats = components(hot)
        return [labels == k for k in range(1, n) if min_area <= stats[k, cv2.CC_STAT_AREA] <= max_area]

    @staticmethod
    def _same_as_ego(cam, motion, ego_inv, points: torch.Tensor, valid: torch.Tensor, cfg: ProposalConfig,
                     kernel: str = 'auto') -> bool:
        """True when the candidate's motion moves its ``valid`` points like the static world does:
        the median disagreement of the two motions' images (px) is under ``static_flow_px``. By the
        compiled kernel (core/fused_layout.c) where it serves, else eager torch."""
        if fused.available(kernel, points.dtype, points.device) and points.dtype == torch.float32:
            diff = fused.motion_disagreement(cam, points, valid, motion, ego_inv).numpy()
            if diff.size == 0:
                return True
            return lower_median(diff) < cfg.static_flow_px  # NaN (torch's median then) is not under it
        return MotionProposals._same_as_ego_eager(cam, motion, ego_inv, points[valid], cfg)

    @staticmethod
    def _same_as_ego_eager(cam, motion, ego_inv, points: torch.Tensor, cfg: ProposalConfig) -> bool:
        if points.shape[0] == 0:
            return True

        def proj(t):
            xp = points @ t[:3, :3].T + t[:3, 3]
            z = xp[:, 2].clamp_min(0.1)
            return torch.stack([cam.fx * xp[:, 0] / z, cam.fy * xp[:, 1] / z, cam.fxb / z], dim=-1)

        diff = (proj(motion) - proj(ego_inv)).norm(dim=-1)
        return float(diff.median()) < cfg.static_flow_px


def median_above(values: np.ndarray, mask: np.ndarray, threshold: float) -> bool:
    """``np.median(values[mask]) > threshold`` (floating ``values``) by counts instead of a
    partial sort, which was most of the segment tests' time; the same answer on every input
    (tested): NaN among them makes np.median NaN, and no mask pixel makes it NaN too."""
    n = int(np.count_nonzero(mask))
    if n == 0 or bool((np.isnan(values) & mask).any()):
        return False
    above = (values > threshold) & mask  # the threshold cast to values' dtype, as np.median's result meets it
    k = int(np.count_nonzero(above))
    if n % 2:
        return k >= (n + 1) // 2  # the middle value is above: so are all after it
    if k != n // 2:
        return k > n // 2
    # The two middle values straddle the threshold: np.median's mean of them, in its dtype.
    pair = np.array([values[mask & ~above].max(), values[above].min()], dtype=values.dtype)
    with np.errstate(over='ignore', invalid='ignore'):  # inf + inf, inf - inf: as np.median gives them
        return bool(np.mean(pair) > threshold)
