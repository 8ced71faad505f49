"""Pixels to rigid motions: instance masks that follow the motions, and the raw-cue fallback.

A proposal or detector mask is only a first guess of which pixels move together: it leaks onto
the road under a car and a pole beside it, and it misses a car's wheels and boundary. Once each
instance has a motion, the cues themselves say which motion explains each pixel:

- ``motion_costs``: per pixel and motion, how badly that motion explains the pixel's cues
  (flow end point, disparity at t1 where the motion sends the point, brightness there), each
  term truncated so one bad cue cannot dominate, averaged over a small window;
- ``refine_instances``: every pixel near an object takes the cheapest of the background's
  motion and the nearby objects' motions; a pixel changes hands only when the other motion is
  better by a margin (static structure is not claimed, a parked car keeps its mask), an
  object keeps only the connected parts that touch its first mask, and it takes the pixels its
  mask encloses (a vehicle's silhouette has no holes; stereo on a textureless panel matches the
  wall behind it, which kept such pixels out);
- at each object's edge the window average can put the boundary up to half a window off the
  silhouette, so a thin band there is decided again with a small window; and an object takes the
  pixels in the narrow notches of its silhouette (a roof edge whose stereo matched the facade
  behind) unless they are in front of it or on the road. No object takes road pixels from the
  background at its edge: the road under a car is at the car's depth and explained by neither
  motion better where its flow was rejected;
- ``rigid_agreement``: the share of an object's pixels whose rigid flow lands within the KITTI
  outlier tolerance of its own measured flow. An object whose single motion does not explain
  most of its pixels is mis-segmented or not rigid: the pipeline keeps its raw cues there.

None of this uses ground truth. Torch (and numpy/OpenCV for connected components), no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from drisf_ros.core import fused
from drisf_ros.core.geometry import MIN_DEPTH, StereoCamera, backproject, fit_ground_plane, flat_nonzero, pixel_grid, project
from drisf_ros.core.problem import is_one_of, sample_image

# KITTI's outlier rule for flow: an end point error above 3 px and above 5 % of the flow.
OUTLIER_PX = 3.0
OUTLIER_RELATIVE = 0.05


@dataclass(frozen=True)
class AssignConfig:
    """Pixel assignment settings; lengths in px are for a 1242 px wide image and scale with width.

    flow_px / disparity_px / brightness: truncation of each cost term (cost 1 at and beyond);
    window_px: side of the averaging window; reach_px: how far beyond its mask an object may
    claim pixels; margin: how much cheaper (in cost units, 0..1) an object's motion must be
    than the background's for a pixel to join it; min_explained: the share of an object's
    pixels its rigid flow must explain for its rigid outputs to be used; hole_reach_px: how
    far pixels without depth may be claimed; depth_px + depth_relative * d (+ three robust
    standard deviations of the object's own disparity noise): how far from the object's own
    disparity d nearby a pixel's disparity may be for it to join; static_flow_px: an object whose motion moves its
    points (median) less than this from the background's is static (core.scene); fill_without_depth: object
    pixels without depth take their object's motion at a depth filled from its own pixels;
    raw_flow_without_depth: the pixels still without a rigid flow keep the measured flow where it
    passed the forward-backward check (core.scene); fill_enclosed: an object takes the background
    pixels its mask encloses, and those whose stereo depth is not its own get a depth filled from
    its pixels (``Assignment.depth_outliers``); edge_px: the band (px each side of each object's
    edge) decided again with an edge_window_px window; notch_fraction: an object takes the
    background pixels its silhouette's closing with a disc of notch_fraction x sqrt(its area)
    adds (0: none), but not those in front of it; ground_tolerance_m: pixels this near the road
    plane are never taken from the background by the edge band or the notches.
    """

    enabled: bool = True
    flow_px: float = 3.0
    disparity_px: float = 2.0
    brightness: float = 0.1
    weights: tuple[float, float, float] = (1.0, 1.0, 0.5)  # flow, disparity, brightness
    window_px: int = 7
    reach_px: int = 12
    margin: float = 0.05
    min_pixels: int = 50
    min_explained: float = 0.5
    hole_reach_px: int = 24
    static_flow_px: float = 1.0
    depth_px: float = 2.0
    depth_relative: float = 0.25
    fill_without_depth: bool = True
    raw_flow_without_depth: bool = True
    fill_enclosed: bool = True
    edge_px: int = 3
    edge_window_px: int = 3
    notch_fraction: float = 0.1
    ground_tolerance_m: float = 0.25

    def scaled(self, width: int) -> tuple[int, int]:
        """(window, reach) in px for an image ``width`` px wide (window odd, both >= 1)."""
        return _odd_window(self.window_px, width), _length(self.reach_px, width)

    def edge_scaled(self, width: int) -> tuple[int, int]:
        """(band, window) of the edge pass in px for an image ``width`` px wide (band 0: off)."""
        band = 0 if self.edge_px <= 0 else _length(self.edge_px, width)
        return band, _odd_window(self.edge_window_px, width)


def _length(px: float, width: int) -> int:
    return max(1, int(round(px * width / 1242.0)))


def _odd_window(px: float, width: int) -> int:
    return max(1, int(round(px * width / 1242.0)) | 1)


@dataclass
class DenseCues:
    """The dense cues of one pair as tensors on one device (H, W[, 2]); grey in [0, 1].
    ``occluded`` and ``smoothed_disparity1``: solver.pair_masks of these cues where the caller
    computed them already (None: the solve does); ``smoothed_disparity0`` likewise,
    solver.smoothed_disparity0 on the first instance map."""

    camera: StereoCamera
    disparity0: torch.Tensor
    valid0: torch.Tensor
    disparity1: torch.Tensor
    valid1: torch.Tensor
    flow: torch.Tensor
    flow_valid: torch.Tensor
    grey0: torch.Tensor
    grey1: torch.Tensor
    occluded: torch.Tensor | None = None
    smoothed_disparity1: torch.Tensor | None = None
    smoothed_disparity0: torch.Tensor | None = None
    # road_pixels of these cues (computed with them), or None: refine_instances computes it.
    road: torch.Tensor | None = None


def rigid_flow(camera: StereoCamera, motion: torch.Tensor, points: torch.Tensor, u: torch.Tensor, v: torch.Tensor):
    """(..., 3) t0 points moved by one (4, 4) motion -> (flow (..., 2) px, disparity at t1 (...), in front (...))."""
    pixels, disparity, front = project(camera, points @ motion[:3, :3].T + motion[:3, 3], check_bounds=False)
    return pixels - torch.stack([u, v], dim=-1), disparity, front


def _box_mean(cost: torch.Tensor, window: int) -> torch.Tensor:
    if window <= 1:
        return cost
    return F.avg_pool2d(cost[None, None], window, stride=1, padding=window // 2, count_include_pad=False)[0, 0]


@dataclass
class _Pixels:
    """The t0 side of some pixels, gathered once for every motion they are costed under: pixel
    coordinates (u, v), their points, where those are usable, measured flow and brightness."""

    u: torch.Tensor
    v: torch.Tensor
    x0: torch.Tensor
    ok0: torch.Tensor
    flow: torch.Tensor
    flow_valid: torch.Tensor
    grey0: torch.Tensor

    @staticmethod
    def of_box(cues: DenseCues, rows: slice, cols: slice,
               depth: tuple[torch.Tensor, torch.Tensor] | None = None) -> _Pixels:
        """The pixels of the box ``rows`` x ``cols``; ``depth``: the box's own (disparity0,
        valid0) in place of the cues' there (holes filled, ``_filled_depth``)."""
        h, w = cues.disparity0.shape
        dtype, device = cues.disparity0.dtype, cues.disparity0.device
        r0, r1, _ = rows.indices(h)
        c0, c1, _ = cols.indices(w)
        # The box's own pixel coordinates (a whole-image grid per call cost more than the costs).
        v, u = torch.meshgrid(torch.arange(r0, r1, dtype=dtype, device=device),
                              torch.arange(c0, c1, dtype=dtype, device=device), indexing='ij')
        return _Pixels._gathered(cues, u, v, lambda t: t[rows, cols], depth)

    @staticmethod
    def at(cues: DenseCues, rows: torch.Tensor, cols: torch.Tensor) -> _Pixels:
        """The pixels (rows[i], cols[i]), long index tensors."""
        dtype = cues.disparity0.dtype
        # By flat indices: index_select is ~3x faster than advanced indexing by (rows, cols).
        flat = rows * cues.disparity0.shape[1] + cols
        return _Pixels._gathered(cues, cols.to(dtype), rows.to(dtype),
                                 lambda t: t.reshape(-1, *t.shape[2:]).index_select(0, flat))

    @staticmethod
    def _gathered(cues: DenseCues, u: torch.Tensor, v: torch.Tensor, take,
                  depth: tuple[torch.Tensor, torch.Tensor] | None = None) -> _Pixels:
        disparity0, valid0 = depth if depth is not None else (take(cues.disparity0), take(cues.valid0))
        x0, ok0 = backproject(cues.camera, u, v, disparity0)
        return _Pixels(u, v, x0, ok0 & valid0, take(cues.flow), take(cues.flow_valid), take(cues.grey0))


def _costs(cues: DenseCues, px: _Pixels, motion: torch.Tensor, config: AssignConfig) -> torch.Tensor:
    """Per pixel of ``px``, the cost in [0, 1] of explaining it by ``motion`` (motion_costs); by
    the compiled kernel (core/fused_layout.c, the same costs) where it serves, else eager torch."""
    if (fused.serves_cpu_float32(px.x0, motion, cues.disparity1, cues.grey1, px.flow, px.grey0)
            and cues.disparity1.numel() < 1 << 31):  # the kernel indexes pixels in 32 bits
        return fused.motion_costs(cues.camera, motion, px.u, px.v, px.x0, px.ok0, px.flow, px.flow_valid, px.grey0,
                                  cues.disparity1, cues.valid1, cues.grey1, MIN_DEPTH, config)
    return _costs_eager(cues, px, motion, config)


def _costs_eager(cues: DenseCues, px: _Pixels, motion: torch.Tensor, config: AssignConfig) -> torch.Tensor:
    cam = cues.camera
    h, w = cues.disparity0.shape
    u, v = px.u, px.v
    pred, pred_disp, front = rigid_flow(cam, motion, px.x0, u, v)
    target = torch.stack([u, v], dim=-1) + pred
    inside = front & (target[..., 0] >= 0) & (target[..., 0] <= w - 1) & (target[..., 1] >= 0) & (target[..., 1] <= h - 1)
    usable = px.ok0 & inside
    half = torch.full_like(u, 0.5)
    wf, wd, wb = config.weights

    meas = px.flow
    flow_ok = usable & px.flow_valid & torch.isfinite(meas).all(-1)
    flow_err = (pred - meas.nan_to_num(0.0)).norm(dim=-1)
    c_flow = torch.where(flow_ok, (flow_err / config.flow_px).clamp(max=1.0), half)

    # t1 disparity and brightness where the motion sends the point (nearest / bilinear).
    tu = target[..., 0].nan_to_num(0.0).round().clamp(0, w - 1).long()
    tv = target[..., 1].nan_to_num(0.0).round().clamp(0, h - 1).long()
    d1 = cues.disparity1[tv, tu]
    disp_ok = usable & cues.valid1[tv, tu] & torch.isfinite(d1)
    # Something nearer at the target means the point is hidden at t1 under this motion: neither
    # its disparity nor its brightness can be checked there, so they do not count against it.
    hidden = disp_ok & (d1.nan_to_num(0.0) - pred_disp > config.disparity_px)
    seen = usable & ~hidden
    c_disp = torch.where(disp_ok & seen, ((pred_disp - d1.nan_to_num(0.0)).abs() / config.disparity_px).clamp(max=1.0), half)

    g1 = sample_image(cues.grey1[None, None], target.nan_to_num(0.0))[..., 0]
    c_bright = torch.where(seen, ((g1 - px.grey0).abs() / config.brightness).clamp(max=1.0), half)
    return (wf * c_flow + wd * c_disp + wb * c_bright) / (wf + wd + wb)


def motion_costs(cues: DenseCues, motion: torch.Tensor, rows: slice, cols: slice, config: AssignConfig, window: int,
                 depth: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Cost in [0, 1] of explaining each pixel of the box ``rows`` x ``cols`` by ``motion``
    (``depth``: the box's own (disparity0, valid0) in place of the cues' there).

    Terms without data (no depth, no flow, target outside the image) cost 0.5, the same for every
    motion, so they do not decide. The window average makes the choice regionally consistent.
    """
    return _box_mean(_costs(cues, _Pixels.of_box(cues, rows, cols, depth), motion, config), window)


def mean_costs_at(cues: DenseCues, motions: list[torch.Tensor], rows: torch.Tensor, cols: torch.Tensor,
                  config: AssignConfig) -> list[torch.Tensor]:
    """Per motion, the mean per-pixel cost (motion_costs without the window) over the pixels
    (rows[i], cols[i]); their cues are gathered once for all motions."""
    px = _Pixels.at(cues, rows, cols)
    return [_costs(cues, px, motion, config).mean() for motion in motions]


def bounding_box(mask: np.ndarray, pad: int) -> tuple[slice, slice] | None:
    """(rows, cols) slices of the box around the True pixels of ``mask``, grown by ``pad``; None if none."""
    # Which rows and columns hold a pixel (two reductions; np.nonzero of a whole map cost ~1 ms).
    rows, cols = mask.any(axis=1), mask.any(axis=0)
    if not rows.any():
        return None
    h, w = mask.shape
    y0, y1 = int(rows.argmax()), h - 1 - int(rows[::-1].argmax())
    x0, x1 = int(cols.argmax()), w - 1 - int(cols[::-1].argmax())
    return (slice(max(0, y0 - pad), min(h, y1 + pad + 1)), slice(max(0, x0 - pad), min(w, x1 + pad + 1)))


def object_boxes(ids: np.ndarray, wanted: list[int]) -> dict[int, tuple[slice, slice]]:
    """``bounding_box(ids == k, 0)`` of each id k of ``wanted`` that holds a pixel of the (H, W)
    int map ``ids``, in one pass over it by the compiled component statistics where they serve
    (else a pass per id)."""
    positive = [k for k in wanted if k > 0]
    stats = None
    if positive and max(positive) < 1 << 16 and ids.dtype in (np.int32, np.int64):
        stats = fused.component_stats(ids, max(positive) + 1)
    if stats is None:
        boxes = {k: bounding_box(ids == k, 0) for k in positive}
        return {k: box for k, box in boxes.items() if box is not None}
    rows = {k: [int(x) for x in stats[k]] for k in positive}  # left, top, width, height, area
    return {k: (slice(top, top + height), slice(left, left + width)) for k, (left, top, width, height, area) in rows.items()
            if area}


@dataclass
class Assignment:
    """What ``refine_instances`` decided: the new map (same dtype and device as the old), and per
    object id how many pixels it holds now (0: dissolved into the background)."""

    instance_map: torch.Tensor
    counts: dict[int, int]
    # Pixels an object took because it encloses them whose stereo depth is not the object's
    # (a textureless panel matched to the wall behind): their depth is filled from the object's.
    depth_outliers: torch.Tensor | None = None


def refine_instances(
    cues: DenseCues, instance_map: torch.Tensor, motions: dict[int, torch.Tensor], config: AssignConfig
) -> Assignment:
    """Reassign the pixels near each object to the motion that explains their cues best.

    ``motions``: id -> (4, 4) T for the background (id 0, required) and each solved object; ids
    of ``instance_map`` without a motion keep their pixels. Pixels without depth (stereo holes on
    a car's textureless panels and windows) are judged too, further out: under each motion at a
    depth filled from that motion's own pixels nearby.
    """
    if 0 not in motions:
        msg = 'refine_instances needs the background motion (id 0)'
        raise ValueError(msg)
    h, w = instance_map.shape
    window, reach = config.scaled(w)
    hole_reach = max(reach, int(round(config.hole_reach_px * w / 1242.0)))
    ids_np = instance_map.detach().cpu().numpy()
    d_np, has_depth = _depth_of(cues.disparity0.detach().cpu().numpy(), cues.valid0.cpu().numpy())
    objects = [i for i in motions if i > 0 and (ids_np == i).any()]
    if not objects:
        return Assignment(instance_map, {})
    kernel, hole_kernel = _disc(reach), _disc(hole_reach)
    # Pixels an object may claim: its own, and the background's within reach; never another object's mask.
    claimable = (ids_np == 0) | ~_is_one_of(ids_np, list(motions))
    best = np.full((h, w), np.inf, np.float32)
    label = ids_np.copy()
    pixel_costs: dict[int, tuple[tuple[slice, slice], torch.Tensor, torch.Tensor]] = {}
    for k in objects:
        own = ids_np == k
        # The dilations on the box they can reach (the same pixels; the whole image cost ~13 ms).
        around = bounding_box(own, max(reach, hole_reach))
        assert around is not None  # every id of objects is in the map
        grow = own[around].astype(np.uint8)
        deep = has_depth[around]
        zone = np.zeros((h, w), bool)
        zone[around] = ((cv2.dilate(grow, kernel).astype(bool) & deep) | (cv2.dilate(grow, hole_kernel).astype(bool) & ~deep)) \
            & (own[around] | claimable[around])
        box = bounding_box(zone, window)
        if box is None:
            continue
        rows, cols = box
        # A pixel with depth joins only at the object's own depth (filled from its pixels nearby):
        # the far wall beside a car never does, however its flow smears across the edge.
        same_depth = _at_object_depth(d_np, own, has_depth, zone, box, config) | own[rows, cols]
        zone[rows, cols] &= ~has_depth[rows, cols] | same_depth
        # Each motion is tried at depths of its own: holes filled from its own pixels. The
        # per-pixel costs are kept for the edge band's second, finer decision.
        pixel_bg = motion_costs(cues, motions[0], rows, cols, config, 1,
                                _filled_depth(cues, d_np, has_depth, label[rows, cols] == 0, box))
        pixel_k = motion_costs(cues, motions[k], rows, cols, config, 1, _filled_depth(cues, d_np, has_depth, own[rows, cols], box))
        pixel_costs[k] = (box, pixel_bg, pixel_k)
        c_bg, c_k = _box_mean(pixel_bg, window).cpu().numpy(), _box_mean(pixel_k, window).cpu().numpy()
        sub_zone = zone[rows, cols]
        sub_best = best[rows, cols]
        sub_label = label[rows, cols]
        cur_bg = np.minimum(sub_best, c_bg)  # the background is always a candidate
        # Hysteresis: a pixel changes hands only when the other motion is clearly better, so an
        # object the background explains equally well (a parked car) keeps its mask.
        mine = sub_label == k
        wins = sub_zone & np.where(mine, c_k < cur_bg + config.margin, c_k + config.margin < cur_bg)
        # Pixels of the zone the object loses go to the background (unless another object won them).
        sub_label[sub_zone & ~wins & mine] = 0
        sub_best[sub_zone] = np.minimum(sub_best[sub_zone], c_bg[sub_zone])
        sub_label[wins] = k
        sub_best[wins] = c_k[wins] + config.margin
    ground = cues.road.cpu().numpy() if cues.road is not None else _road_of(cues.camera, d_np, has_depth, config)
    if config.edge_px > 0:
        _decide_edges(d_np, has_depth, ground, label, pixel_costs, config)
    # Each object keeps the connected parts that touch its first mask, if large enough, and
    # takes the background pixels it encloses: a vehicle's silhouette has no holes (its windows
    # are part of it), but stereo on a textureless panel can match the wall behind it.
    counts: dict[int, int] = {}
    depth_outliers = np.zeros((h, w), bool)
    # Each object's pixels, on their box: this loop changes only the object's own pixels and gives
    # it background ones, so the boxes found now hold every object's when its turn comes.
    boxes = object_boxes(label, objects)
    for k in objects:
        keep = np.zeros((h, w), bool)
        kept_with_depth = 0
        if k in boxes:
            rows, cols = boxes[k]
            mine = label[rows, cols] == k
            _, comp = cv2.connectedComponents(mine.astype(np.uint8), connectivity=8)
            seeds = np.unique(comp[mine & (ids_np[rows, cols] == k)])
            kept = _is_one_of(comp, seeds[seeds > 0].tolist()) & mine
            label[rows, cols][mine & ~kept] = 0
            keep[rows, cols] = kept
            kept_with_depth = int((kept & has_depth[rows, cols]).sum())
        if kept_with_depth < config.min_pixels:
            label[keep] = 0
            keep[:] = False
        elif config.fill_enclosed:
            holes = _enclosed(keep) & (label == 0)
            if config.notch_fraction > 0:
                holes |= _notches(keep, (label == 0) & ~ground, d_np, has_depth, window, config)
            if holes.any():
                box = bounding_box(holes, window)
                assert box is not None
                rows, cols = box
                label[holes] = k
                depth_outliers[rows, cols] |= holes[rows, cols] & has_depth[rows, cols] & \
                    ~_at_object_depth(d_np, keep, has_depth, holes, box, config)
                keep |= holes
        counts[k] = int(keep.sum())
    device = instance_map.device
    return Assignment(torch.as_tensor(label, dtype=instance_map.dtype, device=device), counts,
                      torch.as_tensor(depth_outliers, device=device))


def _is_one_of(ids: np.ndarray, wanted: list[int]) -> np.ndarray:
    """np.isin(ids, wanted) for integer ids: one comparison per id for a few (np.isin took ~20x
    as long on a whole image), np.isin itself for many."""
    if len(wanted) > 16:
        return np.isin(ids, wanted)
    return is_one_of(torch.from_numpy(ids), [int(i) for i in wanted]).numpy()


def _enclosed(mask: np.ndarray) -> np.ndarray:
    """The pixels outside ``mask`` that it encloses (not 4-connected to the image border through
    pixels outside it)."""
    box = bounding_box(mask, 1)
    out = np.zeros_like(mask)
    if box is None:
        return out
    outside = (~mask[box]).astype(np.uint8)
    # The box is padded by a pixel where the image allows; rows and columns at the image's
    # border are padded here, so the region around the mask is one component.
    padded = np.pad(outside, 1, constant_values=1)
    _, comp = cv2.connectedComponents(padded, connectivity=4)
    out[box] = (comp[1:-1, 1:-1] != comp[0, 0]) & (outside > 0)
    return out


def _at_object_depth(disparity: np.ndarray, own: np.ndarray, has_depth: np.ndarray, targets: np.ndarray,
                     box: tuple[slice, slice], config: AssignConfig) -> np.ndarray:
    """Over ``box``: whether each pixel's disparity is within the object's depth tolerance of the
    object's own disparity there (filled from its ``own`` pixels nearby at the ``targets``)."""
    offset, tolerance = _object_depth_offset(disparity, own, has_depth, targets, box, config)
    return np.abs(offset) <= tolerance


def _object_depth_offset(disparity: np.ndarray, own: np.ndarray, has_depth: np.ndarray, targets: np.ndarray,
                         box: tuple[slice, slice], config: AssignConfig) -> tuple[np.ndarray, np.ndarray]:
    """Over ``box``: (each pixel's disparity minus the object's own there, filled from its ``own``
    pixels nearby at the ``targets``; the object's depth tolerance there). Positive: in front."""
    rows, cols = box
    near, _ = fill_from(disparity, own & has_depth, targets, box)
    src = (own & has_depth)[rows, cols]
    near = np.where(src, disparity[rows, cols], near)
    sub_d = disparity[rows, cols]
    return sub_d - near, _depth_tolerance(sub_d, src, config) + config.depth_relative * near


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def road_pixels(camera: StereoCamera, disparity0: np.ndarray, valid0: np.ndarray, config: AssignConfig) -> np.ndarray:
    """(H, W) bool: the road pixels refine_instances keeps objects' edges and notches off, from
    the pair's D0 alone (DenseCues.road: the pipeline computes them with the cues)."""
    return _road_of(camera, *_depth_of(disparity0, valid0), config)


def _depth_of(disparity0: np.ndarray, valid0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(D0 as float32, where it holds a depth: valid, finite and above 0)."""
    d = np.asarray(disparity0).astype(np.float32)
    return d, np.asarray(valid0) & np.isfinite(d) & (d > 0)


def _road_of(camera: StereoCamera, disparity: np.ndarray, has_depth: np.ndarray, config: AssignConfig) -> np.ndarray:
    if config.edge_px > 0 or config.notch_fraction > 0:
        return _road(camera, disparity, has_depth, config)
    return np.zeros(disparity.shape, bool)


def _road(camera: StereoCamera, disparity: np.ndarray, has_depth: np.ndarray, config: AssignConfig) -> np.ndarray:
    """(H, W) bool: the pixels with depth on the road plane (within ground_tolerance_m). The plane
    is fitted to every other pixel in each direction (core.geometry.fit_ground_plane; a quarter
    of the points is plenty for one plane), and each pixel's distance to it is its depth times
    its ray's, so no whole-image points are made (~25 ms on one thread once), and that last
    step is one compiled pass where the kernel serves (fused.road_band): ~1 ms in all."""
    h, w = disparity.shape
    u, v = pixel_grid(h, w, torch.float32)
    sub = (slice(None, None, 2), slice(None, None, 2))
    d = torch.as_tensor(disparity)
    points, ok = backproject(camera, u[sub], v[sub], d[sub])
    plane = fit_ground_plane(points, ok & torch.as_tensor(has_depth[sub]), config.ground_tolerance_m)
    if plane is None:
        return np.zeros((h, w), bool)
    normal, offset = (x.numpy() for x in plane)
    # n . X for X = z * ((u - cx) / fx, (v - cy) / fy, 1).
    ray_x = normal[0] * (np.arange(w, dtype=np.float32) - camera.cx) / camera.fx
    ray_y = normal[1] * (np.arange(h, dtype=np.float32) - camera.cy) / camera.fy
    band = fused.road_band(disparity, has_depth, ray_x, ray_y, normal[2], camera.fxb, offset, config.ground_tolerance_m)
    if band is not None:
        return band
    ray = ray_x[None, :] + ray_y[:, None] + normal[2]
    with np.errstate(divide='ignore', invalid='ignore'):
        z = np.float32(camera.fxb) / disparity
    return has_depth & (np.abs(z * ray - offset) < config.ground_tolerance_m)


def _decide_edges(disparity: np.ndarray, has_depth: np.ndarray, ground: np.ndarray, label: np.ndarray,
                  pixel_costs: dict[int, tuple[tuple[slice, slice], torch.Tensor, torch.Tensor]],
                  config: AssignConfig) -> None:
    """Decide each object's edge band again with the small edge window (in place on ``label``):
    the band's pixels take whichever of the object's and the background's motion explains them
    better, by the per-pixel costs of the first pass (``pixel_costs``: id -> (box, background's,
    object's); the box holds the band, as an object only claims pixels within it). Background
    pixels may join only at the object's depth (or without depth) and off the road; another
    object's pixels are never taken."""
    band_px, window = config.edge_scaled(label.shape[1])
    for k, (box, pixel_bg, pixel_k) in pixel_costs.items():
        rows, cols = box
        mine = label == k
        sub_mine = mine[rows, cols]
        if not sub_mine.any():  # lost all its pixels to the other objects
            continue
        inside = cv2.distanceTransform(sub_mine.astype(np.uint8), cv2.DIST_L2, 3) <= band_px
        outside = cv2.distanceTransform((~sub_mine).astype(np.uint8), cv2.DIST_L2, 3) <= band_px
        band = np.zeros_like(mine)
        band[rows, cols] = (sub_mine & inside) | ((label[rows, cols] == 0) & outside & ~ground[rows, cols])
        at_depth = _at_object_depth(disparity, mine, has_depth, band, box, config) | sub_mine
        band[rows, cols] &= ~has_depth[rows, cols] | at_depth
        c_bg, c_k = _box_mean(pixel_bg, window).cpu().numpy(), _box_mean(pixel_k, window).cpu().numpy()
        sub_band, sub_label = band[rows, cols], label[rows, cols]
        sub_label[sub_band & (c_k < c_bg)] = k
        sub_label[sub_band & (c_bg < c_k)] = 0


def _notches(mask: np.ndarray, free: np.ndarray, disparity: np.ndarray, has_depth: np.ndarray, window: int,
             config: AssignConfig) -> np.ndarray:
    """The ``free`` pixels in the notches of ``mask``'s silhouette: those its closing with a disc of
    notch_fraction x sqrt(its area) adds (a notch small against the object is a stereo failure on
    it, not its shape), but not those in front of it (a pole before a car is not the car's)."""
    radius = max(1, int(round(config.notch_fraction * np.sqrt(mask.sum()))))
    box = bounding_box(mask, radius + 1)
    assert box is not None  # callers pass a non-empty mask
    closed = np.zeros_like(mask)
    closed[box] = cv2.morphologyEx(mask[box].astype(np.uint8), cv2.MORPH_CLOSE, _disc(radius)).astype(bool)
    notch = closed & ~mask & free
    around = bounding_box(notch, window)
    if around is None:
        return notch
    offset, tolerance = _object_depth_offset(disparity, mask, has_depth, notch, around, config)
    notch[around] &= ~(has_depth[around] & (offset > tolerance))
    return notch


def _depth_tolerance(disparity: np.ndarray, own: np.ndarray, config: AssignConfig) -> float:
    """``depth_px`` plus three robust standard deviations of the object's own disparity about
    its local mean: noisy stereo (SGBM) earns a wider band than a clean network's (PSM-Net)."""
    if own.sum() < 10:
        return config.depth_px
    val = np.where(own, disparity, 0.0).astype(np.float32)
    weight = own.astype(np.float32)
    local = cv2.blur(val, (9, 9)) / np.maximum(cv2.blur(weight, (9, 9)), 1e-6)
    resid = np.abs(disparity[own] - local[own])
    return config.depth_px + 3.0 * 1.4826 * float(np.median(resid))


def fill_from(disparity: np.ndarray, source: np.ndarray, targets: np.ndarray, box: tuple[slice, slice],
              sizes: tuple[int, ...] = (9, 33, 129)) -> tuple[np.ndarray, np.ndarray]:
    """Disparity at the ``targets`` pixels of ``box`` from the ``source`` pixels' disparities nearby
    (normalised box averages of the growing ``sizes``: the surfaces here are smooth). Returns the
    box's (disparity float32, filled) with the source pixels unchanged."""
    rows, cols = box
    src = source[rows, cols]
    val = np.where(src, disparity[rows, cols], np.float32(0.0)).astype(np.float32, copy=False)
    weight = src.astype(np.float32)
    out = val.copy()
    need = targets[rows, cols] & ~src
    filled = np.zeros_like(need)
    for size in sizes:
        if not need.any():
            break
        num = cv2.blur(val, (size, size), borderType=cv2.BORDER_CONSTANT)
        den = cv2.blur(weight, (size, size), borderType=cv2.BORDER_CONSTANT)
        got = need & (den > 1e-3)
        np.divide(num, den, out=out, where=got)  # out[got] = num[got] / den[got], without three gathers
        filled |= got
        need &= ~got
    return out, filled


def _filled_depth(cues: DenseCues, disparity: np.ndarray, has_depth: np.ndarray, source: np.ndarray,
                  box: tuple[slice, slice]) -> tuple[torch.Tensor, torch.Tensor]:
    """The box's (disparity0, valid0) of ``cues`` with its pixels without depth filled from the
    box's ``source`` pixels (``source``: the box's own mask). Only the box is read and made."""
    rows, cols = box
    sub_depth = has_depth[rows, cols]
    whole = (slice(None), slice(None))
    sub, filled = fill_from(disparity[rows, cols], source & sub_depth, ~sub_depth, whole)
    d0, v0 = cues.disparity0[rows, cols], cues.valid0[rows, cols]
    if not filled.any():
        return d0, v0
    fill = torch.as_tensor(filled, device=d0.device)
    return torch.where(fill, torch.as_tensor(sub, dtype=d0.dtype, device=d0.device), d0), v0 | fill


def rigid_agreement(flow_rigid: torch.Tensor, flow: torch.Tensor, mask: torch.Tensor) -> tuple[float, int]:
    """(share, n): of the ``mask`` pixels where both flows are finite, the share whose rigid flow is
    within KITTI's outlier tolerance of the measured flow, and how many pixels were compared."""
    # At the mask's pixels only (an object's few thousand, not the image's 450 000), by flat
    # indices (a third of the cost of boolean-mask indexing).
    at = flat_nonzero(mask)
    rigid = flow_rigid.reshape(-1, 2).index_select(0, at)
    measured = flow.reshape(-1, 2).index_select(0, at)
    ok = torch.isfinite(rigid).all(-1) & torch.isfinite(measured).all(-1)
    n = int(ok.sum())
    if n == 0:
        return 0.0, 0
    err = (rigid[ok] - measured[ok]).norm(dim=-1)
    mag = measured[ok].norm(dim=-1)
    inlier = (err <= OUTLIER_PX) | (err <= OUTLIER_RELATIVE * mag)
    return float(inlier.to(torch.float64).mean()), n


def fill_object_disparity(
    disparity0: torch.Tensor, valid0: torch.Tensor, instance_map: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Disparity for the object pixels (id > 0) that have none, from the same object's own
    disparities nearby. Returns (disparity with those holes filled, (H, W) bool: the pixels filled)."""
    d, ok = _depth_of(disparity0.detach().cpu().numpy(), valid0.cpu().numpy())
    ids = instance_map.cpu().numpy()
    out = np.where(ok, d, 0.0).astype(np.float32)
    filled = np.zeros_like(ok)
    for k in np.unique(ids[(ids > 0) & ~ok]):
        mine = ids == k
        box = bounding_box(mine, 0)
        sub, got = fill_from(d, mine & ok, mine & ~ok, box)
        rows, cols = box
        out[rows, cols] = np.where(got, sub, out[rows, cols])
        filled[rows, cols] |= got
    dt, dev = disparity0.dtype, disparity0.device
    return torch.as_tensor(out, dtype=dt, device=dev), torch.as_tensor(filled, device=dev)
