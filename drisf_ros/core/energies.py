"""The three DRISF energies (paper §3.2) with analytic Jacobians, on the chunked layout.

For instance motion T (X_cam1 = T X_cam0) and a left perturbation T <- exp(delta^) T with
delta = [tau, phi], a transformed point X' = T X0 moves by d X' = tau + phi x X', so
d X'/d delta = [I, -hat(X')]. With the projection Jacobian rows
a_u = (fx/z, 0, -fx x/z^2), a_v = (0, fy/z, -fy y/z^2), a row a^T dX'/ddelta = [a, X' x a].

Residuals (units per DESIGN.md):
- photometric  r = L0(p) - L1(pi(X'))            grey in [0, 1]   J = -[g, X' x g], g = Ix a_u + Iy a_v
- rigid        r = X' - X1                        metres           J = [I, -hat(X')]
- flow         r = pi(X') - (p + F_L(p))          pixels           J = [a_u, X' x a_u; a_v, X' x a_v]

Each point contributes lambda * alpha_p * rho(|r|) to its instance's energy; IRLS weights
w = lambda * alpha_p * rho'(|r|)/|r| give the Gauss-Newton system H delta = -b with
H = sum w J^T J and b = sum w J^T r. The rigid term's H is formed from moments
(sum w, sum w X', sum w X' X'^T) instead of per-point Jacobians.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from drisf_ros.core.geometry import MIN_DEPTH, hat
from drisf_ros.core.problem import InstanceProblem, inside_image, sample_image
from drisf_ros.core.robust import Charbonnier

PHOTO, RIGID, FLOW = 0, 1, 2
TERM_NAMES = ('photometric', 'rigid', 'flow')


@dataclass
class NormalEquations:
    """Per-chunk sums; reduce over chunks with ``segment_sum``.

    energy (K,), hessian (K, 6, 6), gradient (K, 6), residual_count (K,),
    weighted_sq (K,) = sum w |r|^2, and optionally point_gradient (K, C, 6) = per-pixel
    sum over terms of w J^T r and curvature (K, 6, 6) = sum rho''-correction
    c (J^T r)(J^T r)^T, c = 4 alpha (alpha - 1) s^(alpha - 2), which turns the IRLS matrix H into
    the true Hessian of the robust energy (both only for the sandwich covariance).
    """

    energy: torch.Tensor
    hessian: torch.Tensor
    gradient: torch.Tensor
    residual_count: torch.Tensor
    weighted_sq: torch.Tensor
    point_gradient: torch.Tensor | None = None
    curvature: torch.Tensor | None = None


def transformed_points(problem: InstanceProblem, rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """X' = R X0 + t with per-chunk (K, 3, 3) and (K, 3) -> (K, C, 3)."""
    return torch.baddbmm(trans[:, None, :], problem.points0, rot.transpose(1, 2))


def normal_equations(
    problem: InstanceProblem,
    rot: torch.Tensor,
    trans: torch.Tensor,
    alpha: torch.Tensor,
    lam: torch.Tensor,
    robust: Charbonnier,
    *,
    point_gradients: bool = False,
    alpha_on_flow: bool = True,
) -> NormalEquations:
    """Energies and Gauss-Newton sums per chunk.

    rot (K, 3, 3), trans (K, 3): each chunk's current motion; alpha (K, C) float in {0, 1}
    (inlier indicator alpha_p; on the photometric and rigid terms as in Eq. 2-3, and on the
    flow term too when ``alpha_on_flow``: §3.3 prunes RANSAC outliers, "we only keep the inlier
    points and prune out the rest");
    lam (K, 3): term weights [photometric, rigid, flow] of each chunk's instance.

    Written for few memory passes: with a = x/z, b = y/z, c = 1/z the projection rows are
    J_u = fx [c, 0, -a c, -a b, 1 + a^2, -b] and J_v = fy [0, c, -b c, -(1 + b^2), a b, a].
    Masked points keep finite values and get weight 0 instead of being selected out.
    """
    cam = problem.camera
    k, c_len = alpha.shape
    dtype = problem.points0.dtype
    device = problem.points0.device
    xp = transformed_points(problem, rot, trans)
    x, y, z = xp.unbind(-1)
    front = z > MIN_DEPTH
    inv_z = 1.0 / torch.where(front, z, torch.ones_like(z))
    a = x * inv_z
    b = y * inv_z
    u_proj = cam.fx * a + cam.cx
    v_proj = cam.fy * b + cam.cy

    energy = torch.zeros(k, dtype=dtype, device=device)
    hessian = torch.zeros(k, 6, 6, dtype=dtype, device=device)
    gradient = torch.zeros(k, 6, dtype=dtype, device=device)
    count = torch.zeros(k, dtype=dtype, device=device)
    wsq = torch.zeros(k, dtype=dtype, device=device)
    point_grad = torch.zeros(k, c_len, 6, dtype=dtype, device=device) if point_gradients else None
    curvature = torch.zeros(k, 6, 6, dtype=dtype, device=device) if point_gradients else None
    use = lam > 0
    need_proj = bool(use[:, PHOTO].any()) or bool(use[:, FLOW].any())
    if need_proj:
        ab = a * b
        fx, fy = cam.fx, cam.fy
        zero = torch.zeros_like(a)
        fx_c, fy_c = fx * inv_z, fy * inv_z
        # (K, C, 2, 6): the rows J_u, J_v written once.
        jp = torch.stack(
            [fx_c, zero, -fx_c * a, -fx * ab, fx * (1 + a * a), -fx * b,
             zero, fy_c, -fy_c * b, -fy * (1 + b * b), fy * ab, fy * a],
            dim=-1,
        ).view(k, c_len, 2, 6)
        proj = torch.stack([u_proj, v_proj], dim=-1)

    curv_coef = torch.zeros_like(a)

    def robust_terms(norm_sq: torch.Tensor, mask: torch.Tensor, term: int) -> torch.Tensor:
        """Adds lambda alpha rho to the energy and returns the IRLS weights (0 where masked)."""
        nonlocal energy, count, wsq, curv_coef
        lam_t = lam[:, term][:, None]
        m = mask.to(dtype) * lam_t
        s = norm_sq + robust.eps**2
        if curvature is not None:
            # For the covariance only: with alpha < 1/2 a point whose residual happens to be ~0
            # gets a weight ~|r|^-1.1 that would make one lucky pixel look like certainty.
            # Floor s at 1 % of the term's mean squared residual in the chunk.
            n_masked = mask.sum(dim=1, keepdim=True).clamp_min(1).to(dtype)
            floor = 0.01 * (norm_sq * mask.to(dtype)).sum(dim=1, keepdim=True) / n_masked
            s = torch.maximum(s, floor)
        s_pow = s ** (robust.alpha - 1)  # one transcendental pass serves rho and the weight
        energy = energy + (m * s * s_pow).sum(dim=1)
        count = count + (mask & (lam_t > 0)).sum(dim=1).to(dtype)
        w = m * (2 * robust.alpha) * s_pow
        wsq = wsq + (w * norm_sq).sum(dim=1)
        if curvature is not None:
            curv_coef = m * (4 * robust.alpha * (robust.alpha - 1)) * s_pow / s
        return w

    def add_curvature(jtr: torch.Tensor) -> None:
        """jtr (K, C, 6) = J^T r per point of the current term."""
        nonlocal curvature
        curvature = curvature + torch.bmm((curv_coef[..., None] * jtr).transpose(1, 2), jtr)

    def add_rows(rows: torch.Tensor, res: torch.Tensor, w: torch.Tensor) -> None:
        """rows (K, C, m, 6), res (K, C, m), w (K, C): add sum w J^T J and sum w J^T r."""
        nonlocal hessian, gradient, point_grad
        m = rows.shape[2]
        # clamp: sqrt has an infinite derivative at 0, which would turn masked points into NaN gradients
        weighted = rows * torch.sqrt(w.clamp_min(1e-30))[..., None, None]
        flat = weighted.reshape(k, c_len * m, 6)
        hessian = hessian + torch.bmm(flat.transpose(1, 2), flat)
        wres = (w[..., None] * res).reshape(k, c_len * m, 1)
        gradient = gradient + torch.bmm(rows.reshape(k, c_len * m, 6).transpose(1, 2), wres)[..., 0]
        if point_grad is not None:
            point_grad = point_grad + (rows * (w[..., None] * res)[..., None]).sum(dim=2)
            add_curvature((rows * res[..., None]).sum(dim=2))

    if bool(use[:, PHOTO].any()):
        mask = problem.valid & front & inside_image(proj, cam.width, cam.height) & (alpha > 0)
        samples = sample_image(problem.image1, proj)
        res = problem.intensity0 - samples[..., 0]
        w = robust_terms(res * res, mask, PHOTO)
        # r = L0 - L1(pi(X')) so J = -(Ix J_u + Iy J_v).
        row = -(samples[..., 1:3, None] * jp).sum(dim=2)
        add_rows(row[..., None, :], res[..., None], w)

    if bool(use[:, FLOW].any()):
        mask = problem.flow_valid & front
        if alpha_on_flow:
            mask = mask & (alpha > 0)
        res = proj - (problem.pixels + problem.flow)
        w = robust_terms((res * res).sum(-1), mask, FLOW)
        add_rows(jp, res, w)

    if bool(use[:, RIGID].any()):
        mask = problem.rigid_valid & (alpha > 0)
        res = xp - problem.points1
        w = robust_terms((res * res).sum(-1), mask, RIGID)
        # Moments give sum w J^T J without per-point Jacobians: with J = [I, -hat(X')],
        # J^T J = [[I, -hat X'], [hat X', |X'|^2 I - X' X'^T]].
        wx = w[..., None] * xp
        sw = w.sum(dim=1)
        swx = wx.sum(dim=1)
        mom = torch.bmm(wx.transpose(1, 2), xp)
        eye = torch.eye(3, dtype=dtype, device=device).expand(k, 3, 3)
        h_tp = -hat(swx)
        h_pp = mom.diagonal(dim1=-2, dim2=-1).sum(-1)[:, None, None] * eye - mom
        top = torch.cat([sw[:, None, None] * eye, h_tp], dim=2)
        hessian = hessian + torch.cat([top, torch.cat([h_tp.transpose(1, 2), h_pp], dim=2)], dim=1)
        # J^T r = [r, X' x r], so sum w J^T r = [sum w r, sum X' x (w r)] = [sum w r, sum (w X') x r].
        wr = w[..., None] * res
        torque = torch.bmm(wx.transpose(1, 2), res)  # sum (w X') r^T
        cross = torch.stack([torque[:, 1, 2] - torque[:, 2, 1], torque[:, 2, 0] - torque[:, 0, 2], torque[:, 0, 1] - torque[:, 1, 0]], dim=-1)
        gradient = gradient + torch.cat([wr.sum(dim=1), cross], dim=-1)
        if point_grad is not None:
            point_grad = point_grad + torch.cat([wr, torch.linalg.cross(xp, wr, dim=-1)], dim=-1)
            add_curvature(torch.cat([res, torch.linalg.cross(xp, res, dim=-1)], dim=-1))

    return NormalEquations(energy, hessian, gradient, count, wsq, point_grad, curvature)


def total_energy(
    problem: InstanceProblem,
    rot: torch.Tensor,
    trans: torch.Tensor,
    alpha: torch.Tensor,
    lam: torch.Tensor,
    robust: Charbonnier,
) -> torch.Tensor:
    """Per-chunk energy only (K,), for tests and line searches."""
    return normal_equations(problem, rot, trans, alpha, lam, robust).energy
