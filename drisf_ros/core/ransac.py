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
    """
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


def _rotation_from_covariance(cov: torch.Tensor, cs: torch.Tensor, cd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Kabsch from the cross-covariance sum (src - cs)(dst - cd)^T."""
    u, _, vh = torch.linalg.svd(cov)
    v = vh.transpose(-1, -2)
    det = torch.det(v @ u.transpose(-1, -2))
    fix = torch.ones_like(cs)
    fix[..., 2] = torch.sign(det) + (det == 0).to(det.dtype)
    rot = v @ (fix[..., :, None] * u.transpose(-1, -2))
    t = cd - (rot @ cs[..., None])[..., 0]
    return rot, t


def normalised_error(camera, pred: torch.Tensor, dst: torch.Tensor, config: RansacConfig) -> torch.Tensor:
    """(..., 3) predicted T X0 and observed X1 -> (...) normalised squared error e (inlier: e < 1)."""
    r = pred - dst
    ray = dst / dst.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    along = (r * ray).sum(-1)
    lateral_sq = ((r * r).sum(-1) - along * along).clamp_min(0.0)
    z = dst[..., 2].clamp_min(1e-3)
    tau_d = config.threshold_m + z * z * (config.threshold_disparity_px / camera.fxb)
    tau_l = config.threshold_m + z * (config.threshold_pixel_px / camera.fx)
    return (along / tau_d) ** 2 + lateral_sq / (tau_l * tau_l)


def ransac(problem: InstanceProblem, usable: torch.Tensor, config: RansacConfig) -> RansacResult:
    """Batched RANSAC over all instances of ``problem`` on points where ``usable`` (K, C).

    Works in float64 internally (moments of 20 m points lose precision in float32).
    """
    b = problem.n_instances
    device = problem.points0.device
    src_all = problem.points0.detach().to(torch.float64)
    dst_all = problem.points1.detach().to(torch.float64)
    k, c = usable.shape

    flat_usable = usable.reshape(-1)
    cand = torch.nonzero(flat_usable, as_tuple=False)[:, 0]
    # Chunks are contiguous per instance, so the candidates are grouped by instance already.
    counts = problem.counts(usable).round().long()
    offsets = torch.cumsum(counts, 0) - counts
    has = counts >= max(3, config.min_inliers)
    gen = torch.Generator(device='cpu').manual_seed(config.seed)
    r, hh, m = config.restarts, config.hypotheses, config.subset

    def sample(shape: tuple[int, ...]) -> torch.Tensor:
        draw = torch.rand((r, b, *shape), generator=gen, dtype=torch.float64).to(device)
        n = counts.clamp_min(1).to(torch.float64).view(1, b, *([1] * len(shape)))
        local = (draw * n).long()
        local = torch.minimum(local, (counts.clamp_min(1) - 1).view(1, b, *([1] * len(shape))))
        pos = (offsets.view(1, b, *([1] * len(shape))) + local).clamp(0, max(cand.numel() - 1, 0))
        return cand[pos] if cand.numel() else torch.zeros_like(pos)

    flat_src = src_all.reshape(-1, 3)
    flat_dst = dst_all.reshape(-1, 3)

    # Minimal samples -> hypotheses (R, B, H).
    idx = sample((hh, 3))
    s3, d3 = flat_src[idx], flat_dst[idx]
    area = torch.linalg.cross(s3[..., 1, :] - s3[..., 0, :], s3[..., 2, :] - s3[..., 0, :], dim=-1).norm(dim=-1)
    rot_h, t_h = kabsch(s3, d3)
    # Score on a random subset of each instance's points (preemptive scoring).
    sub = sample((m,))
    ss, ds = flat_src[sub], flat_dst[sub]
    pred = ss[:, :, None] @ rot_h.transpose(-1, -2) + t_h[..., None, :]
    err = normalised_error(problem.camera, pred, ds[:, :, None], config)
    score = err.clamp(max=1.0).mean(-1)
    score = torch.where(area > 1e-4, score, torch.full_like(score, 2.0))
    best = score.argmin(-1)
    rot = torch.gather(rot_h, 2, best[..., None, None, None].expand(r, b, 1, 3, 3))[:, :, 0]
    trans = torch.gather(t_h, 2, best[..., None, None].expand(r, b, 1, 3))[:, :, 0]

    # Refine each restart's winner on all points: weighted Kabsch over inliers, from segment sums.
    ci = problem.chunk_instance
    mask = usable.to(torch.float64)
    # Refits weight inliers by the inverse square of their depth tolerance: a point 80 m away
    # has metres of depth noise and must not outvote the near ones.
    z1 = dst_all[..., 2].clamp_min(1e-3)
    precision = 1.0 / (config.threshold_m + z1 * z1 * (config.threshold_disparity_px / problem.camera.fxb)) ** 2
    for _ in range(config.refinements + 1):
        rc, tc = rot[:, ci], trans[:, ci]  # (R, K, 3, 3), (R, K, 3)
        pred = src_all[None] @ rc.transpose(-1, -2) + tc[:, :, None, :]
        rel = normalised_error(problem.camera, pred, dst_all[None], config)
        is_in = (rel < 1.0).to(torch.float64) * mask[None]
        inl = is_in * precision[None]
        cost = segment_sum((rel.clamp(max=1.0) * mask[None]).sum(-1).transpose(0, 1), ci, b).transpose(0, 1)
        n_inl = segment_sum(is_in.sum(-1).transpose(0, 1), ci, b).transpose(0, 1)
        sw = segment_sum(inl.sum(-1).transpose(0, 1), ci, b).transpose(0, 1).clamp_min(1e-300)[..., None]
        cs = segment_sum((inl[..., None] * src_all[None]).sum(-2).transpose(0, 1), ci, b).transpose(0, 1) / sw
        cd = segment_sum((inl[..., None] * dst_all[None]).sum(-2).transpose(0, 1), ci, b).transpose(0, 1) / sw
        # Cross-covariance about the centroids: sum w (s - cs)(d - cd)^T.
        s_c = src_all[None] - cs[:, ci][:, :, None, :]
        d_c = dst_all[None] - cd[:, ci][:, :, None, :]
        cov_chunk = (inl[..., None] * s_c).transpose(-1, -2) @ d_c  # (R, K, 3, 3)
        cov = segment_sum(cov_chunk.transpose(0, 1), ci, b).transpose(0, 1)
        refit_ok = n_inl >= 3
        rot_new, trans_new = _rotation_from_covariance(cov, cs, cd)
        last = _ == config.refinements
        if not last:
            rot = torch.where(refit_ok[..., None, None], rot_new, rot)
            trans = torch.where(refit_ok[..., None], trans_new, trans)

    mean_cost = cost / counts.clamp_min(1).to(torch.float64)[None]
    winner = mean_cost.argmin(0)  # (B,)
    ar = torch.arange(b, device=device)
    rot_b, trans_b = rot[winner, ar], trans[winner, ar]
    inliers = (rel[winner[ci], torch.arange(k, device=device)] < 1.0) & usable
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
