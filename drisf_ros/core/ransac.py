"""Uncertain-pixel removal (paper §3.3): occlusion test and per-instance RANSAC.

RANSAC fits a rigid motion to each instance's 3D-3D correspondences
(X0 = pi^-1(p, D0(p)), X1 = pi^-1(q, D1(q)), q = p + F_L(p)) from minimal 3-point
(Kabsch) samples. All instances, hypotheses and restarts run as one batched program.

Inlier thresholds are in metres and grow with depth the way stereo errors do. The 3D residual
r = T X0 - X1 is split into its component along the viewing ray of X1 (depth) and the rest
(lateral); with z the depth of X1,
    tau_depth(z)   = threshold_m + z^2 * threshold_disparity_px / (fx * baseline)
    tau_lateral(z) = threshold_m + z   * threshold_pixel_px / fx
i.e. a fixed metric tolerance plus the 3D displacement that ``threshold_disparity_px`` of
disparity error and ``threshold_pixel_px`` of flow error cause at that depth. A point's
normalised error is e = (r_depth / tau_depth)^2 + (r_lateral / tau_lateral)^2 and it is an
inlier when e < 1. Hypotheses are scored with the truncated quadratic (MSAC) cost
mean(min(e, 1)); each restart refines its best hypothesis on all points by weighted Kabsch over
its inliers; of the restarts (paper: 5) the one with the lowest mean cost wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from drisf_ros.core import fused
from drisf_ros.core.geometry import flat_nonzero
from drisf_ros.core.problem import InstanceProblem, segment_sum


@dataclass(frozen=True)
class RansacConfig:
    restarts: int = 5
    hypotheses: int = 128
    subset: int = 512
    refinements: int = 2
    threshold_m: float = 0.05
    threshold_disparity_px: float = 2.0
    threshold_pixel_px: float = 3.0
    min_inliers: int = 10
    seed: int = 0
    # Each object also tests the hypothesis that it does not turn in the world (with_unturned_objects).
    unturned_objects: bool = True
    # The scoring and refinement passes: 'auto' (the compiled CPU kernel of fused.py where it
    # serves, eager torch elsewhere), 'fused' or 'eager'. Same results either way.
    kernel: str = 'auto'


@dataclass
class RansacResult:
    """rotation (B, 3, 3), translation (B, 3), inliers (K, C) bool, inlier_count (B,),
    cost (B,) mean MSAC cost, ok (B,) bool (enough non-degenerate support)."""

    rotation: torch.Tensor
    translation: torch.Tensor
    inliers: torch.Tensor
    inlier_count: torch.Tensor
    cost: torch.Tensor
    ok: torch.Tensor


def occlusion_mask(
    disparity0: torch.Tensor, disparity1: torch.Tensor, flow: torch.Tensor, threshold: float
) -> torch.Tensor:
    """(H, W) bool, True where the pixel is likely occluded at t1 (paper: threshold 30 px).

    D1 is warped to the t0 grid with the flow (nearest sample at q = p + F_L(p)); a pixel whose
    warped D1 differs from D0 by more than ``threshold``, or whose q leaves the image, is occluded.
    (float32 CPU tensors go through the compiled kernel of fused.py: the same mask.)
    """
    if fused.serves_cpu_float32(disparity0, disparity1, flow):
        return fused.occlusion_mask(disparity0, disparity1, flow, threshold)
    h, w = disparity0.shape
    v, u = torch.meshgrid(
        torch.arange(h, device=flow.device, dtype=flow.dtype), torch.arange(w, device=flow.device, dtype=flow.dtype), indexing='ij'
    )
    qu = torch.round(u + flow[..., 0].nan_to_num(0.0))
    qv = torch.round(v + flow[..., 1].nan_to_num(0.0))
    outside = (qu < 0) | (qu > w - 1) | (qv < 0) | (qv > h - 1)
    qi = (qv.clamp(0, h - 1) * w + qu.clamp(0, w - 1)).long()
    d1w = disparity1.reshape(-1)[qi]
    jump = (d1w - disparity0).abs() > threshold
    return outside | (torch.isfinite(d1w) & torch.isfinite(disparity0) & jump)


def kabsch(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares rigid fit dst ~ R src + t for (..., N, 3) point sets -> (R (..., 3, 3), t (..., 3))."""
    if weights is None:
        weights = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
    wsum = weights.sum(-1, keepdim=True).clamp_min(1e-12)
    cs = (weights[..., None] * src).sum(-2) / wsum
    cd = (weights[..., None] * dst).sum(-2) / wsum
    cov = ((weights[..., None] * (src - cs[..., None, :])).transpose(-1, -2)) @ (dst - cd[..., None, :])
    return _rotation_from_covariance(cov, cs, cd)


def _rotation_from_covariance(cov: torch.Tensor, cs: torch.Tensor, cd: torch.Tensor,
                              compiled: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Kabsch from the cross-covariance sum (src - cs)(dst - cd)^T; ``compiled``: the rotation by
    Horn's closed form in the kernel (float64 CPU; the same rotation, without a LAPACK SVD per
    matrix)."""
    if compiled:
        rot = fused.rotation_from_covariance(cov)
    else:
        u, _, vh = torch.linalg.svd(cov)
        v = vh.transpose(-1, -2)
        det = torch.det(v @ u.transpose(-1, -2))
        fix = torch.ones_like(cs)
        fix[..., 2] = torch.sign(det) + (det == 0).to(det.dtype)
        rot = v @ (fix[..., :, None] * u.transpose(-1, -2))
    t = cd - (rot @ cs[..., None])[..., 0]
    return rot, t


def _error_weights(camera, dst: torch.Tensor, config: RansacConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per point (a, b, ray) with e = a |r|^2 + b (r . ray)^2, from X1 (..., 3).

    e = (r.ray / tau_d)^2 + (|r|^2 - (r.ray)^2) / tau_l^2, so a = 1/tau_l^2, b = 1/tau_d^2 - 1/tau_l^2.
    """
    ray = dst / dst.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    z = dst[..., 2].clamp_min(1e-3)
    tau_d = config.threshold_m + z * z * (config.threshold_disparity_px / camera.fxb)
    tau_l = config.threshold_m + z * (config.threshold_pixel_px / camera.fx)
    a = 1.0 / (tau_l * tau_l)
    return a, 1.0 / (tau_d * tau_d) - a, ray


def layout_points(points0: torch.Tensor, points1: torch.Tensor, chunk_instance: torch.Tensor, ref0: torch.Tensor,
                  ref1: torch.Tensor, camera, config: RansacConfig) -> tuple[torch.Tensor, ...]:
    """RANSAC's per-point layout in float32: (K, C, 3) correspondences centred on their instance's
    ref0/ref1 (B, 3, float64) -> points (K, 7, C) and flat (K * C, 7) [X0c; 1; X1c], rays
    (K, 3, C) and (K * C, 3), and the error weights a, b and precision = a + b (K, C) of
    _error_weights under ``config``'s thresholds. (fused.ransac_layout computes the same, to the bit.)"""
    f32, f64 = torch.float32, torch.float64
    dst_all = points1.detach().to(f64)
    src_c = (points0.detach().to(f64) - ref0[chunk_instance][:, None]).to(f32)
    dst_c = (dst_all - ref1[chunk_instance][:, None]).to(f32)
    ea, eb, ray = _error_weights(camera, dst_all, config)
    precision = (ea + eb).to(f32)
    ea, eb, ray = ea.to(f32), eb.to(f32), ray.to(f32)
    points = torch.cat([src_c, torch.ones_like(src_c[..., :1]), dst_c], dim=-1).transpose(1, 2).contiguous()
    return (points, points.transpose(1, 2).reshape(-1, 7), ray.transpose(1, 2).contiguous(), ray.reshape(-1, 3), ea, eb,
            precision)


def _residuals(motion: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """motion (..., M, 3, 4): M motions [R | t] in centred coordinates; points (..., 7, n)
    [X0c; 1; X1c] -> r = R X0c + t - X1c as (..., M, 3, n), in one matmul whose rows are all
    M motions (so the points are read once, not copied M times)."""
    eye = torch.eye(3, dtype=motion.dtype, device=motion.device).expand(*motion.shape[:-2], 3, 3)
    rows = torch.cat([motion, -eye], dim=-1)  # (..., M, 3, 7)
    lead, n_motions = rows.shape[:-3], rows.shape[-3]
    out = torch.matmul(rows.reshape(*lead, n_motions * 3, 7), points)
    return out.view(*lead, n_motions, 3, points.shape[-1])


def _error(r: torch.Tensor, a: torch.Tensor, b: torch.Tensor, ray: torch.Tensor) -> torch.Tensor:
    """r (..., 3, n), a and b (..., n), ray (..., 3, n) -> e (..., n)."""
    rx, ry, rz = r.unbind(-2)
    along = (rx * ray[..., 0, :]).addcmul_(ry, ray[..., 1, :]).addcmul_(rz, ray[..., 2, :])
    norm_sq = (rx * rx).addcmul_(ry, ry).addcmul_(rz, rz)
    return norm_sq.mul_(a).addcmul_(along.square_(), b)


def ransac(problem: InstanceProblem, usable: torch.Tensor, config: RansacConfig) -> RansacResult:
    """Batched RANSAC over all instances of ``problem`` on points where ``usable`` (K, C).

    The per-point work runs in float32 on coordinates centred on each instance's mean (so no
    precision is lost to 20-80 m offsets); minimal fits, moments and the returned motions are
    float64 and in camera coordinates.

    Why one function (~135 lines): restarts, hypotheses, preemptive scoring and the refinement
    passes share a dozen batched (B, ...) tensors and their masks; split up, each part would take
    most of them as arguments, and the loop is easier to check against the algorithm as one piece.
    """
    b = problem.n_instances
    device = problem.points0.device
    f32, f64 = torch.float32, torch.float64
    compiled = fused.available(config.kernel, f32, torch.device(device))
    k, c = usable.shape
    ci = problem.chunk_instance

    flat_usable = usable.reshape(-1)
    cand = flat_nonzero(flat_usable)
    # Chunks are contiguous per instance, so the candidates are grouped by instance already.
    counts = problem.counts(usable).round().long()
    offsets = torch.cumsum(counts, 0) - counts
    has = counts >= max(3, config.min_inliers)
    gen = torch.Generator(device='cpu').manual_seed(config.seed)
    r, hh, m = config.restarts, config.hypotheses, config.subset

    def sample(shape: tuple[int, ...]) -> torch.Tensor:
        draw = torch.rand((r, b, *shape), generator=gen, dtype=f64).to(device)
        n = counts.clamp_min(1).to(f64).view(1, b, *([1] * len(shape)))
        local = (draw * n).long()
        local = torch.minimum(local, (counts.clamp_min(1) - 1).view(1, b, *([1] * len(shape))))
        pos = (offsets.view(1, b, *([1] * len(shape))) + local).clamp(0, max(cand.numel() - 1, 0))
        return cand.take(pos) if cand.numel() else torch.zeros_like(pos)

    # Centre each instance on the mean of its usable points (float64), then go to float32. Per
    # chunk: (K, 7, C) point matrix [X0c; 1; X1c], error weights (K, C) and rays (K, 3, C); the
    # same per point (K * C, ...) for the subsets. Refits weight inliers by the inverse square of
    # their depth tolerance, 1 / tau_d^2 = a + b: a point 80 m away has metres of depth noise and
    # must not outvote the near ones. (The compiled kernels read the points as they are, the
    # eager code from float64 copies: the same sums and layout.)
    n_use = counts.clamp_min(1).to(f64)[:, None]
    if compiled:
        sum0, sum1 = fused.ransac_centres(problem.points0, problem.points1, usable, ci, b)
        ref0, ref1 = sum0 / n_use, sum1 / n_use
        layout = fused.ransac_layout(problem.points0, problem.points1, ci, ref0, ref1, problem.camera, config)
    else:
        src_all, dst_all = problem.points0.detach().to(f64), problem.points1.detach().to(f64)
        mask = usable.to(f64)
        ref0 = segment_sum((mask[..., None] * src_all).sum(1), ci, b) / n_use
        ref1 = segment_sum((mask[..., None] * dst_all).sum(1), ci, b) / n_use
        layout = layout_points(src_all, dst_all, ci, ref0, ref1, problem.camera, config)
    points, flat_points, ray_t, flat_ray, ea, eb, precision = layout

    # Minimal samples -> hypotheses (R, B, H), fitted in centred float64 coordinates.
    idx = sample((hh, 3))
    sampled = _rows(flat_points, idx)
    s3, d3 = sampled[..., :3].to(f64), sampled[..., 4:].to(f64)
    area = torch.linalg.cross(s3[..., 1, :] - s3[..., 0, :], s3[..., 2, :] - s3[..., 0, :], dim=-1).norm(dim=-1)
    rot_h, t_h = fused.rigid_fit3(s3, d3) if compiled else kabsch(s3, d3)
    # Score on a random subset of each instance's points (preemptive scoring), shared by the
    # hypotheses of a restart: one (3H x 7) @ (7 x m) matmul per restart and instance.
    sub = sample((m,))  # (R, B, m)
    sub_points = _rows(flat_points, sub).transpose(-1, -2)  # (R, B, 7, m)
    sub_a, sub_b = ea.reshape(-1).take(sub), eb.reshape(-1).take(sub)
    sub_ray = _rows(flat_ray, sub).transpose(-1, -2)  # (R, B, 3, m)
    hyp = torch.cat([rot_h, t_h[..., None]], dim=-1).to(f32)  # (R, B, H, 3, 4)
    if compiled:
        flat = lambda t: t.reshape(r * b, *t.shape[2:]).contiguous()  # noqa: E731
        score = fused.ransac_score(flat(hyp), flat(sub_points), flat(sub_a), flat(sub_b), flat(sub_ray))
        score = score.view(r, b, hh).to(f64)
    else:
        res = _residuals(hyp, sub_points)  # (R, B, H, 3, m)
        err = _error(res, sub_a[:, :, None], sub_b[:, :, None], sub_ray[:, :, None])
        score = err.clamp(max=1.0).mean(-1).to(f64)
    score = torch.where(area > 1e-4, score, torch.full_like(score, 2.0))
    best = score.argmin(-1)
    rot = torch.gather(rot_h, 2, best[..., None, None, None].expand(r, b, 1, 3, 3))[:, :, 0]
    trans = torch.gather(t_h, 2, best[..., None, None].expand(r, b, 1, 3))[:, :, 0]

    # Refine each restart's winner on all points: weighted Kabsch over inliers, from moments.
    mask32 = usable.to(f32)
    left = points[:, :4]  # [X0c; 1]
    right = points[:, 3:]  # [1; X1c]
    for step in range(config.refinements + 1):
        motion_c = torch.cat([rot, trans[..., None]], dim=-1)[:, ci].transpose(0, 1).to(f32)  # (K, R, 3, 4)
        # Per chunk and restart: sum of MSAC costs, inlier count and sum w [X0c; 1][1; X1c]^T
        # (4 x 4): [0:3, 0] = sum w X0c, [3, 1:] = sum w X1c, [3, 0] = sum w, [0:3, 1:] = sum w X0c X1c^T.
        if compiled:
            sums, _ = fused.ransac_refine(motion_c, points, ea, eb, ray_t, mask32, precision)
            cost_k, n_k, mom_k = sums[..., 0], sums[..., 1], sums[..., 2:].view(k, r, 4, 4)
        else:
            rel = _error(_residuals(motion_c, points), ea[:, None], eb[:, None], ray_t[:, None])  # (K, R, C)
            is_in = (rel < 1.0).to(f32) * mask32[:, None]
            cost_k = (rel.clamp(max=1.0) * mask32[:, None]).sum(-1)
            n_k = is_in.sum(-1)
            # The restarts are stacked as rows of one bmm.
            weighted = (left[:, None] * (is_in * precision[:, None])[:, :, None]).view(k, r * 4, c)
            mom_k = torch.bmm(weighted, right.transpose(1, 2)).view(k, r, 4, 4)
        cost = segment_sum(cost_k.to(f64), ci, b).transpose(0, 1)  # (R, B)
        n_inl = segment_sum(n_k.to(f64), ci, b).transpose(0, 1)
        if step == config.refinements:
            break
        mom = segment_sum(mom_k.to(f64), ci, b).transpose(0, 1)  # (R, B, 4, 4)
        sw = mom[..., 3, 0].clamp_min(1e-300)[..., None]
        cs = mom[..., 0:3, 0] / sw
        cd = mom[..., 3, 1:] / sw
        # Cross-covariance about the centroids: sum w (s - cs)(d - cd)^T.
        cov = mom[..., 0:3, 1:] - sw[..., None] * cs[..., :, None] * cd[..., None, :]
        refit_ok = n_inl >= 3
        rot_new, trans_new = _rotation_from_covariance(cov, cs, cd, compiled)
        rot = torch.where(refit_ok[..., None, None], rot_new, rot)
        trans = torch.where(refit_ok[..., None], trans_new, trans)

    mean_cost = cost / counts.clamp_min(1).to(f64)[None]
    winner = mean_cost.argmin(0)  # (B,)
    ar = torch.arange(b, device=device)
    rot_b, trans_c = rot[winner, ar], trans[winner, ar]
    # Back to camera coordinates: X1 - ref1 = R (X0 - ref0) + t_c.
    trans_b = trans_c + ref1 - (rot_b @ ref0[..., None])[..., 0]
    if compiled:
        _, inliers = fused.ransac_refine(motion_c[torch.arange(k, device=device), winner[ci]][:, None], points, ea, eb,
                                         ray_t, mask32, precision, inliers=True)
    else:
        inliers = (rel[torch.arange(k, device=device), winner[ci]] < 1.0) & usable
    n_in = n_inl[winner, ar]
    ok = has & (n_in >= config.min_inliers) & torch.isfinite(rot_b).all(-1).all(-1) & torch.isfinite(trans_b).all(-1)
    return RansacResult(
        rotation=rot_b.to(problem.points0.dtype),
        translation=trans_b.to(problem.points0.dtype),
        inliers=inliers,
        inlier_count=n_in,
        cost=mean_cost[winner, ar],
        ok=ok,
    )


def _rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` for a (N, D) table and an integer index of any shape, by index_select (a
    third of advanced indexing's time on the small batches of RANSAC's samples)."""
    return table.index_select(0, index.reshape(-1)).view(*index.shape, table.shape[-1])


@dataclass
class _InstancePoints:
    """Instance ``index``'s correspondences in float64 with their error weights (as ``ransac``
    has them): ``chunks`` its chunk mask, ``mine`` which of its points are usable."""

    chunks: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    ray: torch.Tensor
    mine: torch.Tensor

    @staticmethod
    def of(problem: InstanceProblem, usable: torch.Tensor, index: int, config: RansacConfig) -> _InstancePoints:
        chunks = problem.chunk_instance == index
        src, dst = problem.points0[chunks].detach().to(torch.float64), problem.points1[chunks].detach().to(torch.float64)
        a, b, ray = _error_weights(problem.camera, dst, config)
        return _InstancePoints(chunks, src, dst, a, b, ray, usable[chunks])

    def scored(self, motion: torch.Tensor, turned: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One motion (X1 = T X0, float64) scored as ``ransac`` scores a hypothesis: (inliers on
        these chunks, mean MSAC cost over the usable points). ``turned``: ``self.turned(motion)``
        where the caller has it (motions that differ in their translation only)."""
        res = (self.turned(motion) if turned is None else turned) + motion[:3, 3] - self.dst
        err = self.a * _sum3(res * res) + self.b * _sum3(res * self.ray) ** 2
        cost = (err.clamp(max=1.0) * self.mine).sum() / self.mine.sum().clamp_min(1)
        return (err < 1.0) & self.mine, cost

    def turned(self, motion: torch.Tensor) -> torch.Tensor:
        """The points turned by ``motion``'s rotation, as ``scored`` computes them."""
        return self.src @ motion[:3, :3].T


def _sum3(x: torch.Tensor) -> torch.Tensor:
    """``x.sum(-1)`` for a last dim of 3 to the bit, without its reduction kernel (~3x faster on
    the (K, C, 3) points of one instance): torch adds in order from +0 (tested), and adding +0
    last gives the same as adding it first (it only turns a sum of negative zeros into +0)."""
    return x[..., 0] + x[..., 1] + x[..., 2] + 0.0


def _with_start(result: RansacResult, index: int, motion: torch.Tensor, chunks: torch.Tensor, inside: torch.Tensor,
                cost: torch.Tensor, config: RansacConfig) -> None:
    """Make ``motion`` instance ``index``'s winner in ``result`` (in place)."""
    n_in = inside.sum()
    result.rotation[index] = motion[:3, :3].to(result.rotation.dtype)
    result.translation[index] = motion[:3, 3].to(result.translation.dtype)
    result.inliers[chunks] = inside
    result.inlier_count[index] = n_in.to(result.inlier_count.dtype)
    result.cost[index] = cost.to(result.cost.dtype)
    result.ok[index] = bool(n_in >= config.min_inliers) and bool(torch.isfinite(motion).all())


def _copy(result: RansacResult) -> RansacResult:
    return RansacResult(result.rotation.clone(), result.translation.clone(), result.inliers.clone(),
                        result.inlier_count.clone(), result.cost.clone(), result.ok.clone())


def with_given_motions(problem: InstanceProblem, usable: torch.Tensor, result: RansacResult,
                       given: dict[int, torch.Tensor], config: RansacConfig) -> RansacResult:
    """``result`` with the instances of ``given`` (id -> (4, 4) motion, X1 = T X0) starting from
    that motion instead of their own winner: their inliers are the ``usable`` points within its
    thresholds (the same normalised error as above), ok when there are ``min_inliers``.

    Why: a motion measured another way (sparse matches over a large span, core.sparse_ego) is
    a better start than any hypothesis the dense flow offers where most of that flow is wrong;
    scored by the same MSAC cost it would lose to the many wrong flows that agree with each other."""
    out = _copy(result)
    for inst, motion in given.items():
        hits = torch.nonzero(problem.instance_ids == inst)
        if not hits.numel():
            continue
        index = int(hits[0, 0])
        m = motion.detach().to(torch.float64)
        points = _InstancePoints.of(problem, usable, index, config)
        inside, cost = points.scored(m)
        _with_start(out, index, m, points.chunks, inside, cost, config)
    return out


def with_unturned_objects(problem: InstanceProblem, usable: torch.Tensor, result: RansacResult,
                          config: RansacConfig, refits: int = 2, rotation: torch.Tensor | None = None) -> RansacResult:
    """``result`` where each object (id > 0) whose "no turn of its own" hypothesis scores a lower
    MSAC cost than its winner starts from that hypothesis instead: the background winner's
    rotation (the object does not turn in the world) and the translation that aligns the
    object's points under it (their median, then the precision-weighted mean of its inliers,
    ``refits`` times).

    Why: a small, far object's points are nearly a plane facing the camera, and its minimal
    samples cannot tell a turn about the vertical from a sideways shift; a winner turned by tens
    of degrees can then score as well as the truth. A vehicle turns a few degrees between frames
    at most, so the hypothesis without a turn is always worth a test, under the same cost; the
    Gauss-Newton solve refines whichever wins (and finds any turn the object does make).

    ``rotation`` (3, 3): the background's rotation where the problem has no background (a
    re-solve of objects whose masks changed: the background was solved before); else the
    background's winner in ``result`` gives it."""
    if rotation is None:
        background = torch.nonzero(problem.instance_ids == 0)
        if not background.numel() or not bool(result.ok[int(background[0, 0])]):
            return result
        rotation = result.rotation[int(background[0, 0])]
    rot = rotation.detach().to(torch.float64)
    out = _copy(result)
    for index in range(problem.n_instances):
        if int(problem.instance_ids[index]) == 0:
            continue
        points = _InstancePoints.of(problem, usable, index, config)
        if int(points.mine.sum()) < max(3, config.min_inliers):
            continue
        motion = torch.eye(4, dtype=torch.float64, device=rot.device)
        motion[:3, :3] = rot
        turned = points.turned(motion)  # once: the refits change the translation only
        shift = points.dst - turned
        motion[:3, 3] = shift[points.mine].median(dim=0).values
        for step in range(refits + 1):
            inside, cost = points.scored(motion, turned)
            if step == refits or int(inside.sum()) < 3:
                break
            weight = (points.a + points.b) * inside  # the inverse square depth tolerance, as ransac's refits weigh
            motion[:3, 3] = (weight[..., None] * shift).sum((0, 1)) / weight.sum()
        if bool(cost < out.cost[index]):
            _with_start(out, index, motion, points.chunks, inside, cost, config)
    return out
