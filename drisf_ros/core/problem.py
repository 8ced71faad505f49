"""The per-frame rigid-instance problem in a chunked layout that batches all instances.

Every instance's pixels are laid out contiguously and padded to a multiple of ``chunk``
points, so point tensors have shape (K, C, ...) with K chunks of C points and each chunk
belongs to exactly one instance (``chunk_instance``). Per-point work is one batched tensor
program over (K, C); per-instance sums are a ``bmm`` per chunk followed by an ``index_add``
over chunks (a segment sum), so a 100k-pixel background and 2k-pixel cars share one batch
without padding every instance to the largest.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from drisf_ros.core import fused
from drisf_ros.core.geometry import MAX_DEPTH, StereoCamera, backproject, flat_nonzero

# Points per chunk: large enough for efficient bmm, small enough that padding waste stays low.
DEFAULT_CHUNK = 2048
# Largest disparity spread (px) among the four pixels a bilinear D1 sample mixes.
D1_EDGE_PX = 2.0


# The per-point (K, C, ...) fields of InstanceProblem.
POINT_FIELDS = ('pixels', 'points0', 'points1', 'flow', 'intensity0', 'valid', 'flow_valid', 'rigid_valid')


@dataclass
class InstanceProblem:
    """All inputs of one frame's solve (paper §3.2), on one device and dtype.

    Shapes: B instances, K chunks of C points.
    - ``instance_ids`` (B,) the ids in the instance map (0 = background);
    - ``chunk_instance`` (K,) long, index 0..B-1 of each chunk's instance;
    - ``pixels`` (K, C, 2) pixel p = (u, v) on the t0 left grid;
    - ``points0`` (K, C, 3) X0 = pi^-1(p, D0(p)) in cam0 (m);
    - ``points1`` (K, C, 3) X1 = pi^-1(q, D1(q)), q = p + F_L(p), in cam1 (m);
    - ``flow`` (K, C, 2) F_L(p) (px);
    - ``intensity0`` (K, C) L0(p), grey in [0, 1];
    - ``valid`` (K, C) bool, real point with a valid D0 (enough for the photometric term);
    - ``flow_valid`` (K, C) bool, additionally a valid flow (the flow-consistency term);
    - ``rigid_valid`` (K, C) bool, additionally D1(q) valid and q inside the image (rigid term);
    - ``image1`` (1, 3, H, W): L1 and its x/y gradients (per pixel) for the photometric term;
    - ``camera``.
    """

    instance_ids: torch.Tensor
    chunk_instance: torch.Tensor
    pixels: torch.Tensor
    points0: torch.Tensor
    points1: torch.Tensor
    flow: torch.Tensor
    intensity0: torch.Tensor
    valid: torch.Tensor
    flow_valid: torch.Tensor
    rigid_valid: torch.Tensor
    image1: torch.Tensor
    camera: StereoCamera

    @property
    def n_instances(self) -> int:
        return int(self.instance_ids.shape[0])

    def counts(self, mask: torch.Tensor) -> torch.Tensor:
        """(K, C) bool -> (B,) number of True points per instance."""
        per_chunk = mask.sum(dim=1).to(self.points0.dtype)
        return segment_sum(per_chunk, self.chunk_instance, self.n_instances)

    def per_chunk(self, per_instance: torch.Tensor) -> torch.Tensor:
        """(B, ...) -> (K, ...) by each chunk's instance."""
        return per_instance[self.chunk_instance]

    def select_chunks(self, keep: torch.Tensor) -> InstanceProblem:
        """The problem restricted to the chunks where ``keep`` (K,) bool; instance indices and
        B are unchanged (instances without chunks simply sum to zero)."""
        index = torch.nonzero(keep, as_tuple=False)[:, 0]
        return self.relaid(self.chunk_instance.index_select(0, index), lambda t: t.index_select(0, index))

    def relaid(self, chunk_instance: torch.Tensor, layout) -> InstanceProblem:
        """A copy with new chunks: ``layout`` maps every per-point (K, C, ...) tensor."""
        return replace(self, chunk_instance=chunk_instance, **{name: layout(getattr(self, name)) for name in POINT_FIELDS})


def compact_problem(
    problem: InstanceProblem, keep: torch.Tensor, chunk: int, carried: list[torch.Tensor] = ()
) -> tuple[InstanceProblem, list[torch.Tensor]] | None:
    """Re-lay out only the points where ``keep`` (K, C) into fresh chunks of ``chunk`` points.

    Points the solve can never use (padding, invalid, RANSAC outliers) then cost nothing. Each
    tensor of ``carried`` (K, C, ...) is laid out the same way. Instance indices and B are
    unchanged; every instance keeps at least one (possibly empty) chunk. Returns None when the
    chunks are not grouped by instance (the layout ``build_problem`` makes always is).
    Differentiable in the point tensors.
    """
    ci = problem.chunk_instance
    if ci.numel() > 1 and not bool((ci[1:] >= ci[:-1]).all()):
        return None
    k, c = keep.shape
    b = problem.n_instances
    device = ci.device
    src = flat_nonzero(keep)
    counts = problem.counts(keep).round().long()
    n_chunks = torch.clamp_min(-(-counts // chunk), 1)
    starts = (torch.cumsum(n_chunks, 0) - n_chunks) * chunk
    total = int(n_chunks.sum())
    # The kept points come grouped by instance (src is in chunk order): each instance's are one
    # run, copied to its first chunk's start (a slice copy each, not a scatter per point).
    runs = [(int(s), int(n)) for s, n in zip(starts.tolist(), counts.tolist()) if n]

    def lay(t: torch.Tensor) -> torch.Tensor:
        picked = t.reshape(k * c, *t.shape[2:]).index_select(0, src)
        out = torch.zeros((total * chunk, *t.shape[2:]), dtype=t.dtype, device=t.device)
        first = 0
        for start, n in runs:
            out[start:start + n] = picked[first:first + n]
            first += n
        return out.reshape(total, chunk, *t.shape[2:])

    compact = problem.relaid(torch.repeat_interleave(torch.arange(b, device=device), n_chunks), lay)
    return compact, [lay(t) for t in carried]


def segment_sum(values: torch.Tensor, chunk_instance: torch.Tensor, n_instances: int) -> torch.Tensor:
    """(K, ...) per-chunk values -> (B, ...) per-instance sums (differentiable)."""
    out = torch.zeros((n_instances, *values.shape[1:]), dtype=values.dtype, device=values.device)
    return out.index_add(0, chunk_instance, values)


def image_gradients(image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Central differences of an (H, W) image, one-sided at the border (per pixel)."""
    padded = F.pad(image[None, None], (1, 1, 1, 1), mode='replicate')[0, 0]
    gx = 0.5 * (padded[1:-1, 2:] - padded[1:-1, :-2])
    gy = 0.5 * (padded[2:, 1:-1] - padded[:-2, 1:-1])
    return gx, gy


def photometric_image(grey1: torch.Tensor) -> torch.Tensor:
    """(1, 3, H, W): the t1 grey image and its two gradients, as the photometric term samples them."""
    gx, gy = image_gradients(grey1)
    return torch.stack([grey1, gx, gy], dim=0)[None]


def sample_image(image: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """Bilinear sampling of (1, Ch, H, W) at (..., 2) pixel coordinates -> (..., Ch).

    Pixel centres are integers (align_corners=True); outside the image the border is repeated
    (callers mask those points).
    """
    h, w = image.shape[-2:]
    shape = pixels.shape[:-1]
    grid = pixels.reshape(1, 1, -1, 2)
    norm = torch.stack([2 * grid[..., 0] / max(w - 1, 1) - 1, 2 * grid[..., 1] / max(h - 1, 1) - 1], dim=-1)
    out = F.grid_sample(image, norm, mode='bilinear', padding_mode='border', align_corners=True)
    return out[0, :, 0, :].transpose(0, 1).reshape(*shape, image.shape[1])


def _neighbour_spread(image: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """max - min over the 2x2 block of (H, W) ``image`` whose top-left pixel is (rows, cols)
    (border replicated), at those pixels only: the problem's points are a fraction of the image."""
    h, w = image.shape
    img = image.detach()
    r1, c1 = (rows + 1).clamp(max=h - 1), (cols + 1).clamp(max=w - 1)
    block = torch.stack([img[rows, cols], img[rows, c1], img[r1, cols], img[r1, c1]])
    return block.amax(0) - block.amin(0)


def inside_image(pixels: torch.Tensor, width: int, height: int) -> torch.Tensor:
    u, v = pixels[..., 0], pixels[..., 1]
    return (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)


def is_one_of(ids: torch.Tensor, wanted: list[int]) -> torch.Tensor:
    """``ids`` (integer) -> bool, True where the id is in ``wanted`` (a few instance ids: one
    comparison each; torch.isin sorts and took several times as long)."""
    out = torch.zeros_like(ids, dtype=torch.bool)
    for i in wanted:
        out |= ids == i
    return out


def build_problem(
    *,
    camera: StereoCamera,
    instance_map: torch.Tensor,
    instance_ids: list[int],
    disparity0: torch.Tensor,
    valid0: torch.Tensor,
    disparity1: torch.Tensor,
    valid1: torch.Tensor,
    flow: torch.Tensor,
    flow_valid: torch.Tensor,
    grey0: torch.Tensor,
    grey1: torch.Tensor,
    keep: torch.Tensor | None = None,
    chunk: int = DEFAULT_CHUNK,
    d1_edge_px: float = D1_EDGE_PX,
    matches: torch.Tensor | None = None,
    image1: torch.Tensor | None = None,
    kernel: str = 'auto',
) -> InstanceProblem:
    """Gather each instance's pixels from dense (H, W) cues into the chunked layout.

    ``keep`` (H, W) bool optionally removes pixels (e.g. the occlusion test) before layout.
    ``matches`` (N, 4) [u0, v0, u1, v1] optional sparse correspondences (left t0 -> left t1,
    e.g. SIFT): each joins the instance under (u0, v0) as one more point whose flow is
    (u1 - u0, v1 - v0) and whose D0 and L0 are sampled bilinearly at (u0, v0). They give RANSAC
    and the solver correct correspondences where large motions defeat the dense flow.
    Gradients flow from the returned points back to ``disparity0``, ``disparity1`` and ``flow``.
    ``image1``: :func:`photometric_image` of ``grey1`` when the caller has it (it depends on the
    pair only: a pair solved twice builds it once).
    ``kernel``: the dense pixels' per-point quantities by the compiled kernel of fused.py where it
    serves ('auto': float32 on the CPU, no matches, no gradient recorded; the same points to the
    bit), or eager torch ('eager'), as in fused.py.

    Why one function (~125 lines): one gather from dense sources (pixels, then matches) into the
    chunked layout, every per-point quantity indexed by the same index lists; splitting it
    would pass those lists and a dozen source arrays between the parts.
    """
    h, w = instance_map.shape
    dtype, device = disparity0.dtype, disparity0.device
    if image1 is None:
        image1 = photometric_image(grey1)
    dense_only = matches is None or not matches.numel()
    if (dense_only and dtype == torch.float32 and not fused.records_gradient(disparity0, disparity1, flow)
            and fused.available(kernel, dtype, device)):
        selected = fused.select_pixels(instance_map, instance_ids, valid0, disparity0, keep, chunk)
        if selected is not None:
            gather, real, n_chunks = selected
            chunk_instance = torch.repeat_interleave(torch.arange(len(instance_ids)), torch.tensor(n_chunks))
            pixels, points0, points1, fl, i0, valid, flow_ok, rigid_valid = fused.gather_pixels(
                camera, gather, real, disparity0, grey0, flow, flow_valid, disparity1, valid1, camera.fxb / MAX_DEPTH,
                d1_edge_px)
            return _problem(instance_ids, chunk_instance, sum(n_chunks), chunk, pixels, points0, points1, fl, i0, valid,
                            flow_ok, rigid_valid, image1, camera)
    usable = valid0 & torch.isfinite(disparity0) & (disparity0 > 0)
    if keep is not None:
        usable = usable & keep
    # Source arrays: every dense pixel, then every match; the layout gathers from them. Pixel
    # coordinates come from the gathered indices (a coordinate per image pixel cost more).
    n_dense = h * w
    src_d0 = disparity0.reshape(-1)
    src_flow = flow.reshape(-1, 2)
    src_flow_ok = flow_valid.reshape(-1)
    src_i0 = grey0.reshape(-1)
    flat_ids = instance_map.reshape(-1)
    flat_usable = usable.reshape(-1)
    if matches is not None and matches.numel():
        m = matches.to(dtype=dtype, device=device).reshape(-1, 4)
        m0 = m[:, :2]
        inside0 = inside_image(m0, w, h) & torch.isfinite(m).all(-1)
        m0 = torch.where(inside0[:, None], m0, torch.zeros_like(m0))
        pix = m0.round().long()
        at = pix[:, 1].clamp(0, h - 1) * w + pix[:, 0].clamp(0, w - 1)
        sampled = sample_image(torch.stack([disparity0.nan_to_num(0.0), grey0, usable.to(dtype)])[None], m0)
        m_ok = inside0 & (sampled[:, 2] > 1 - 1e-6) & (sampled[:, 0] > 0)
        match_uv = m0
        src_d0 = torch.cat([src_d0, sampled[:, 0]])
        src_flow = torch.cat([src_flow, torch.where(inside0[:, None], m[:, 2:] - m[:, :2], torch.zeros_like(m0))])
        src_flow_ok = torch.cat([src_flow_ok, m_ok])
        src_i0 = torch.cat([src_i0, sampled[:, 1]])
        flat_ids = torch.cat([flat_ids, flat_ids[at]])
        flat_usable = torch.cat([flat_usable, m_ok])
    # The usable points of any wanted instance, once; then each instance's among them (ascending,
    # as a scan of the whole map per instance gave them, at a fraction of its cost when the
    # instances cover a small part of the image).
    candidates = flat_nonzero(is_one_of(flat_ids, instance_ids) & flat_usable)
    candidate_ids = flat_ids[candidates]
    index_lists = [candidates[candidate_ids == inst] for inst in instance_ids]
    # Pad each instance to a whole number of chunks (at least one, so empty instances keep a slot).
    n_chunks = [max(1, -(-int(idx.numel()) // chunk)) for idx in index_lists]
    total = sum(n_chunks) * chunk
    gather = torch.zeros(total, dtype=torch.long, device=device)
    real = torch.zeros(total, dtype=torch.bool, device=device)
    chunk_instance = torch.repeat_interleave(
        torch.arange(len(instance_ids), device=device), torch.tensor(n_chunks, device=device)
    )
    start = 0
    for idx, n in zip(index_lists, n_chunks):
        gather[start : start + idx.numel()] = idx
        real[start : start + idx.numel()] = True
        start += n * chunk
    k = sum(n_chunks)

    at_pixel = gather.clamp(max=n_dense - 1)
    u = (at_pixel % w).to(dtype)
    v = torch.div(at_pixel, w, rounding_mode='floor').to(dtype)
    if matches is not None and matches.numel():
        is_match = gather >= n_dense
        which = (gather - n_dense).clamp(min=0)
        u = torch.where(is_match, match_uv[which, 0], u)
        v = torch.where(is_match, match_uv[which, 1], v)
    pixels = torch.stack([u, v], dim=-1)
    d0 = src_d0[gather]
    d0 = torch.where(real, d0, torch.ones_like(d0))
    points0, ok0 = backproject(camera, u, v, d0)
    fl = src_flow[gather]
    fl_ok = src_flow_ok[gather] & torch.isfinite(fl).all(-1)
    fl = torch.where(fl_ok[:, None], fl, torch.zeros_like(fl))
    q = pixels + fl
    q_inside = inside_image(q, w, h)
    d1_clean = disparity1.nan_to_num(0.0)
    d1_stack = torch.stack([d1_clean, valid1.to(dtype)], dim=0)[None]
    d1_sampled = sample_image(d1_stack, q)
    d1 = d1_sampled[..., 0]
    # The four bilinear neighbours must all be valid (a partial weight means a hole) and agree
    # within ``d1_edge_px`` (interpolating across a depth edge invents a point between surfaces).
    spread = _neighbour_spread(d1_clean, q[:, 1].detach().floor().clamp(0, h - 1).long(), q[:, 0].detach().floor().clamp(0, w - 1).long())
    d1_ok = (d1_sampled[..., 1] > 1 - 1e-6) & q_inside & (d1 > 0) & (spread <= d1_edge_px)
    points1, ok1 = backproject(camera, q[:, 0], q[:, 1], torch.where(d1_ok, d1, torch.ones_like(d1)))
    i0 = src_i0[gather]

    valid = real & ok0
    flow_ok = valid & fl_ok
    rigid_valid = flow_ok & d1_ok & ok1
    return _problem(instance_ids, chunk_instance, k, chunk, pixels, points0, points1, fl, i0, valid, flow_ok, rigid_valid,
                    image1, camera)


def _problem(instance_ids: list[int], chunk_instance: torch.Tensor, k: int, chunk: int, pixels: torch.Tensor,
             points0: torch.Tensor, points1: torch.Tensor, flow: torch.Tensor, intensity0: torch.Tensor,
             valid: torch.Tensor, flow_valid: torch.Tensor, rigid_valid: torch.Tensor, image1: torch.Tensor,
             camera: StereoCamera) -> InstanceProblem:
    """The InstanceProblem of flat per-point tensors (K * C, ...) laid out as K chunks of C."""
    return InstanceProblem(
        instance_ids=torch.tensor(instance_ids, dtype=torch.long, device=chunk_instance.device),
        chunk_instance=chunk_instance,
        pixels=pixels.reshape(k, chunk, 2),
        points0=points0.reshape(k, chunk, 3),
        points1=points1.reshape(k, chunk, 3),
        flow=flow.reshape(k, chunk, 2),
        intensity0=intensity0.reshape(k, chunk),
        valid=valid.reshape(k, chunk),
        flow_valid=flow_valid.reshape(k, chunk),
        rigid_valid=rigid_valid.reshape(k, chunk),
        image1=image1,
        camera=camera,
    )


def smooth_disparity(
    disparity: torch.Tensor,
    valid: torch.Tensor,
    radius: int,
    tolerance: float,
    segments: torch.Tensor | None = None,
    *,
    kernel: str = 'auto',
) -> torch.Tensor:
    """Edge-preserving mean of D over a (2r+1)^2 window: neighbours count only when valid, within
    ``tolerance`` px of the centre and (if given) in the same segment.

    Why: D0 enters the photometric and flow terms as an exact regressor (the depth of X0); per-pixel
    disparity noise then biases the motion (regression dilution: the parallax t/z is shrunk and
    the rotation absorbs the rest, consistently across noise draws). Averaging within a surface
    cuts that noise without mixing objects. Differentiable in ``disparity`` (where a gradient
    is recorded this is eager torch; elsewhere on the CPU the compiled kernel of fused.py, by
    ``kernel`` as there).
    """
    if radius <= 0:
        return disparity
    if not fused.records_gradient(disparity) and fused.available(kernel, disparity.dtype, disparity.device):
        return fused.smooth_disparity(disparity, valid, radius, tolerance, segments)
    h, w = disparity.shape
    d = torch.where(valid, disparity, torch.zeros_like(disparity))
    pad = radius
    dp = F.pad(d[None, None], (pad, pad, pad, pad))[0, 0]
    vp = F.pad(valid[None, None].to(d.dtype), (pad, pad, pad, pad))[0, 0]
    sp = F.pad(segments[None, None].to(torch.float64), (pad, pad, pad, pad), value=-1.0)[0, 0] if segments is not None else None
    total = torch.zeros_like(d)
    count = torch.zeros_like(d)
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            nd = dp[dy : dy + h, dx : dx + w]
            ok = vp[dy : dy + h, dx : dx + w] * ((nd - d).abs() <= tolerance).to(d.dtype)
            if sp is not None:
                ok = ok * (sp[dy : dy + h, dx : dx + w] == segments.to(torch.float64)).to(d.dtype)
            total = total + ok * nd
            count = count + ok
    return torch.where(valid & (count > 0), total / count.clamp_min(1.0), disparity)
