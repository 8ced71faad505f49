"""The three DRISF energies (paper §3.2) and their Gauss-Newton sums, on the chunked layout.

For instance motion T (X_cam1 = T X_cam0) and a left perturbation T <- exp(delta^) T with
delta = [tau, phi], a transformed point X' = T X0 moves by d X' = tau + phi x X', so
d X'/d delta = [I, -hat(X')]. With a = x/z, b = y/z, c = 1/z the projection Jacobian rows are
    J_u = fx [c, 0, -a c, -a b, 1 + a^2, -b],   J_v = fy [0, c, -b c, -(1 + b^2), a b, a].

Residuals (units per docs/conventions.md):
- photometric  r = L1(pi(X')) - L0(p)            grey in [0, 1]   J = Ix J_u + Iy J_v
- rigid        r = X' - X1                        metres           J = [I, -hat(X')]
- flow         r = pi(X') - (p + F_L(p))          pixels           J = [J_u; J_v]
(the photometric sign is flipped from Eq. 2; r^2, J^T J and J^T r are unchanged.)

Each point contributes lambda * alpha_p * rho(|r|) to its instance's energy; IRLS weights
w = lambda * alpha_p * rho'(|r|)/|r| give the Gauss-Newton system H delta = -b with
H = sum w J^T J and b = sum w J^T r.

How it is computed, and why (speed is a requirement, see ``drisf-bench solver``):
- Each term writes a few *feature rows* per point, sqrt(w) times monomials of (a, b, c) or of
  X', such that every weighted Jacobian row and residual is a fixed linear combination of them:
  sqrt(w) J_m = F^T P_m and sqrt(w) r_m = F[e_m] for each residual component m. One ``bmm``
  gives the per-chunk Gram matrix G = sum F F^T, and then H = sum_m P_m^T G P_m,
  b = sum_m P_m^T G[:, e_m] and sum w r^2 = sum_m G[e_m, e_m] (so the energy too) follow from G
  with small constant matrices per instance. No per-point 6-vector is materialised (outside
  the covariance, which needs each pixel's score).
  Only products that some component pairs are formed: the flow rows are ordered so that u's
  rows and v's rows are two overlapping slices, each with its own (smaller) Gram.
- Every term is evaluated only on the chunks whose instance gives it a positive weight (the
  background's photometric-only default then costs one term, not three).
- L1 is sampled with one ``grid_sample`` batch item per chunk: its CPU kernel parallelises over
  batch items only, so a single long grid would run on one core.
- Points are stored coordinate-major, (K, 3, C), so every per-point quantity is a contiguous
  (K, C) row; the rows are written in place and, when no gradient is being recorded, straight
  into reused feature buffers.
- rho and w share one power s^((alpha-1)/2), computed as exp(h log s) (several times faster
  than ``pow`` here).

That is the eager torch evaluation: differentiable, on any device, and the reference. Where no
gradient is recorded and the problem is on the CPU, ``EnergyEvaluator`` hands the same sums to
the compiled kernel of ``fused.py`` (``kernel='auto'``), which forms every per-point quantity in
registers and is ~3x faster (``drisf-bench solver``); ``test/core/test_fused.py`` holds the two
to each other.

The feature-row machinery (``InstanceSums``, layouts, row buffers, ``scaled_image``) is in
``energy_rows``, the covariance extras in ``energy_covariance``; this module holds the evaluator.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F

from drisf_ros.core import fused
from drisf_ros.core.geometry import MIN_DEPTH
from drisf_ros.core.problem import InstanceProblem, segment_sum
from drisf_ros.core.robust import Charbonnier
from drisf_ros.core.energy_covariance import _CovarianceSums
from drisf_ros.core.energy_rows import (
    InstanceSums,
    _flow_layout,
    _photo_layout,
    _rigid_layout,
    _Rows,
    _SA,
    _SAB,
    _SB,
    _SC,
    _SCA,
    _SCB,
    _SRU,
    _SRV,
    _SW,
    _S1A2,
    _S1B2,
    _Term,
    scaled_image,
)

__all__ = ['PHOTO', 'RIGID', 'FLOW', 'InstanceSums', 'EnergyEvaluator', 'scaled_image']

PHOTO, RIGID, FLOW = 0, 1, 2


class EnergyEvaluator:
    """Evaluates every instance's energy and Gauss-Newton sums at given motions.

    Built once per solve from the problem, the inlier indicator alpha (K, C) (on the photometric
    and rigid terms as in Eq. 2-3, and on the flow term too when ``alpha_on_flow``: §3.3 prunes
    RANSAC outliers, "we only keep the inlier points and prune out the rest") and the term
    weights (B, 3) [photometric, rigid, flow]. Differentiable with respect to the problem's
    points, flow and intensities.
    """

    def __init__(
        self,
        problem: InstanceProblem,
        alpha: torch.Tensor,
        weights: torch.Tensor,
        robust: Charbonnier,
        *,
        alpha_on_flow: bool = True,
        kernel: str = 'auto',
    ):
        self.problem = problem
        self.robust = robust
        cam = problem.camera
        dtype = problem.points0.dtype
        device = problem.points0.device
        self.n_instances = problem.n_instances
        self.chunk_instance = problem.chunk_instance
        lam = weights.to(dtype)[problem.chunk_instance]  # (K, 3)
        inlier = alpha > 0
        self.points0 = problem.points0.transpose(1, 2).contiguous()  # (K, 3, C)
        flow_mask = problem.flow_valid & inlier if alpha_on_flow else problem.flow_valid
        self.terms: list[_Term] = []
        inputs = [problem.points0]

        photo = self._term('photo', lam[:, PHOTO], problem.valid & inlier, _photo_layout(dtype, torch.device(device)))
        if photo is not None:
            photo.data['intensity0'] = photo.select(problem.intensity0)
            w, h = cam.width, cam.height
            # grid_sample's [-1, 1] coordinates straight from a = x/z, b = y/z: g = a * scale + offset.
            sx, sy = 2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)
            photo.data['grid'] = (
                torch.tensor([cam.fx * sx, cam.fy * sy], dtype=dtype, device=device).view(1, 2, 1),
                torch.tensor([cam.cx * sx - 1, cam.cy * sy - 1], dtype=dtype, device=device).view(1, 2, 1),
            )
            inputs += [problem.intensity0, problem.image1]
            self.terms.append(photo)
        flow = self._term('flow', lam[:, FLOW], flow_mask, _flow_layout(float(cam.fx), float(cam.fy), dtype, torch.device(device)))
        if flow is not None:
            target = flow.select(problem.pixels + problem.flow)
            # Stored as -(target - principal point): the residual is then one fused add.
            flow.data['neg_target_u'] = cam.cx - target[..., 0]
            flow.data['neg_target_v'] = cam.cy - target[..., 1]
            inputs += [problem.pixels, problem.flow]
            self.terms.append(flow)
        rigid = self._term('rigid', lam[:, RIGID], problem.rigid_valid & inlier, _rigid_layout(dtype, torch.device(device)))
        if rigid is not None:
            rigid.data['points1'] = rigid.select(problem.points1).transpose(1, 2).contiguous()
            inputs.append(problem.points1)
            self.terms.append(rigid)
        self._inputs_need_grad = any(t.requires_grad for t in inputs)
        self._buffers: dict[str, torch.Tensor] = {}
        # The compiled kernel (fused.py) serves evaluations that record no gradient.
        self._use_fused = fused.available(kernel, dtype, torch.device(device))
        self._fused: fused.FusedSums | None = None

    def at_penalty(self, robust: Charbonnier) -> EnergyEvaluator:
        """This evaluator under another epsilon of the same alpha (a continuation stage): the
        terms and the kernel's view of them are shared, as they depend on alpha alone."""
        if robust.alpha != self.robust.alpha:
            msg = f'at_penalty keeps alpha {self.robust.alpha}; got {robust.alpha}'
            raise ValueError(msg)
        if robust == self.robust:
            return self
        other = copy.copy(self)
        other.robust = robust
        other._buffers = {}
        if self._fused is None:
            self._fused = fused.FusedSums(self) if self._use_fused else None
        other._fused = self._fused.at_eps(robust.eps) if self._fused is not None else None
        return other

    def _term(self, name, lam, usable, layout) -> _Term | None:
        uses = lam > 0
        if not bool(uses.any()):
            return None
        chunks = torch.nonzero(uses, as_tuple=False)[:, 0]
        k = int(chunks.numel())
        # A view when the chunks are one contiguous run (all of them, or the objects after the background).
        take = slice(int(chunks[0]), int(chunks[0]) + k) if int(chunks[-1] - chunks[0]) + 1 == k else chunks
        lam_t = lam[chunks][:, None]
        scale = torch.sqrt(2 * self.robust.alpha * lam_t)
        usable_t = usable[chunks]
        sqrt_scale = torch.where(usable_t, scale, torch.zeros_like(scale))
        return _Term(name, chunks, take, self.chunk_instance[chunks], lam_t, sqrt_scale, usable_t, {}, layout)

    def _buffer(self, name: str, shape: tuple, like: torch.Tensor) -> torch.Tensor:
        """A scratch tensor reused across evaluations (only when no gradient is recorded)."""
        buf = self._buffers.get(name)
        if buf is None or buf.shape != shape:
            buf = torch.empty(shape, dtype=like.dtype, device=like.device)
            self._buffers[name] = buf
        return buf

    def _rows(self, term: _Term, recording: bool) -> _Rows:
        if recording:
            return _Rows(None)
        k, c = term.sqrt_scale.shape
        return _Rows(self._buffer(term.name, (k, term.layout.n, c), term.sqrt_scale))

    # -- the robust penalty ---------------------------------------------------------------------

    def _sqrt_weight(self, norm_sq, term: _Term, mask, covariance: bool):
        """-> (sqrt(w), s) with s = |r|^2 + eps^2 (floored for the covariance, see below)."""
        rb = self.robust
        sqrt_scale = term.sqrt_scale
        s = norm_sq + rb.eps**2
        if covariance:
            # With alpha < 1/2 a point whose residual happens to be ~0 gets a weight ~|r|^-1.1
            # that would make one lucky pixel look like certainty. Floor s at 1 % of the term's
            # mean squared residual over the instance (for the covariance only).
            used = term.usable
            if mask is not None:
                used = used & mask
            used = used.to(s.dtype)
            b = self.n_instances
            total = segment_sum((norm_sq * used).sum(1), term.instance, b)
            n_used = segment_sum(used.sum(1), term.instance, b).clamp_min(1)
            floor = (0.01 * total / n_used)[term.instance][:, None]
            s = torch.maximum(s, floor)
        h = 0.5 * (rb.alpha - 1)
        # sqrt(w) = sqrt(2 alpha lambda) s^h = exp(log sqrt(2 alpha lambda) + h log s), 0 where unusable.
        sqrt_w = torch.add(term.log_scale, torch.log(s), alpha=h).exp_() if h != 0 else sqrt_scale
        if mask is not None:
            sqrt_w = torch.where(mask, sqrt_w, 0.0)
        return sqrt_w, s

    # -- evaluation ---------------------------------------------------------------------------

    def _recording(self, motion: torch.Tensor) -> bool:
        """Whether autograd records an evaluation at this motion."""
        return torch.is_grad_enabled() and (self._inputs_need_grad or motion.requires_grad)

    def runs_fused(self, motion: torch.Tensor) -> bool:
        """Whether ``evaluate`` at this motion runs in the compiled kernel (it does where it is
        available and no gradient is recorded)."""
        return self._use_fused and not self._recording(motion)

    def evaluate(self, motion: torch.Tensor, *, covariance: bool = False) -> InstanceSums:
        """motion (B, 4, 4) -> per-instance sums. ``covariance`` adds the quantities the
        sandwich covariance needs (their weights floor s, see ``_sqrt_weight``; the energy is
        the same either way)."""
        b = self.n_instances
        dtype = self.problem.points0.dtype
        device = self.problem.points0.device
        if self.runs_fused(motion):
            if self._fused is None:
                self._fused = fused.FusedSums(self)
            return self._fused.evaluate(motion, covariance)
        recording = self._recording(motion)
        mc = motion.to(dtype)[self.chunk_instance]
        xp = torch.baddbmm(mc[:, :3, 3:4], mc[:, :3, :3], self.points0)  # (K, 3, C)
        projection = None
        if any(t.name != 'rigid' for t in self.terms):
            z = xp[:, 2]
            c = z.clamp_min(MIN_DEPTH).reciprocal()
            ab = xp[:, :2] * c[:, None]  # (K, 2, C): x/z, y/z
            projection = (z > MIN_DEPTH, c, ab[:, 0], ab[:, 1], xp, ab)  # front, 1/z, x/z, y/z, X', both

        energy = torch.zeros(b, dtype=dtype, device=device)
        hessian = torch.zeros(b, 6, 6, dtype=dtype, device=device)
        gradient = torch.zeros(b, 6, dtype=dtype, device=device)
        extra = _CovarianceSums(self, b) if covariance else None
        eps2 = self.robust.eps**2
        for term in self.terms:
            lay = term.layout
            if term.name == 'rigid':
                feats, s, nsq, mask = self._rigid_rows(term, term.select(xp), covariance, recording)
            else:
                rows_fn = self._photo_rows if term.name == 'photo' else self._flow_rows
                feats, s, nsq, mask = rows_fn(term, [term.select(t) for t in projection], covariance, recording)
            h_t, g_t, wsq_t, w_t = lay.sums(feats, term.instance, b)
            hessian = hessian + h_t
            gradient = gradient + g_t
            if extra is None:
                # sum w s = sum w |r|^2 + eps^2 sum w, and sum lambda alpha rho = sum w s / (2 alpha).
                energy = energy + (wsq_t + eps2 * w_t) / (2 * self.robust.alpha)
            else:
                sqrt_w = feats[:, lay.weight_row]
                w = sqrt_w * sqrt_w
                # The weights use the floored s here, the energy does not: it stays the energy the
                # steps minimise, sum lambda alpha_p (|r|^2 + eps^2)^alpha = sum e^2 / (2 alpha)
                # with e = sqrt(2 alpha lambda) (|r|^2 + eps^2)^(alpha / 2).
                alpha = self.robust.alpha
                e = torch.add(term.log_scale, torch.log(nsq + eps2), alpha=alpha / 2).exp_()
                if mask is not None:
                    e = torch.where(mask, e, 0.0)
                energy = energy + segment_sum((e * e).sum(1), term.instance, b) / (2 * alpha)
                extra.add(term, feats, w, w * s, nsq, mask, recording)
        out = InstanceSums(energy, hessian, gradient)
        if extra is not None:
            extra.finish(out)
        return out

    def _photo_rows(self, term: _Term, projection, covariance: bool, recording: bool):
        front, c, a, bb, xp, ab = projection
        cam = self.problem.camera
        x, y, z = xp[:, 0], xp[:, 1], xp[:, 2]
        grid_scale, grid_offset = term.data['grid']
        # (K, 2, C), passed as a (K, 1, C, 2) view: grid_sample reads coordinate planes as they
        # are (no interleaving copy).
        grid = torch.addcmul(grid_offset, ab, grid_scale)
        # One grid per chunk: grid_sample's CPU kernel runs batch items in parallel, not pixels.
        k = grid.shape[0]
        image1 = scaled_image(self.problem.image1, cam.fx, cam.fy)
        sampled = F.grid_sample(
            image1.expand(k, *image1.shape[1:]), grid.transpose(1, 2)[:, None], mode='bilinear', padding_mode='border',
            align_corners=True,
        )[:, :, 0].transpose(0, 1)  # (3, K, C)
        mask = front & (grid.abs().amax(dim=1) <= 1)
        r = sampled[0] - term.data['intensity0']
        nsq = r * r
        sqrt_w, s = self._sqrt_weight(nsq, term, mask, covariance)
        rows = self._rows(term, recording)
        j0 = rows.mul(0, sqrt_w * sampled[1], c)
        j1 = rows.mul(1, sqrt_w * sampled[2], c)
        j2 = rows.mul(2, j0, a).addcmul_(j1, bb)
        rows.mul(3, y, j2).addcmul_(z, j1)
        rows.mul(4, z, j0).addcmul_(x, j2)
        rows.mul(5, x, j1).addcmul_(y, j0, value=-1)
        rows.mul(6, sqrt_w, r)
        rows.put(7, sqrt_w)
        return rows.matrix(), s, nsq, mask

    def _flow_rows(self, term: _Term, projection, covariance: bool, recording: bool):
        front, c, a, bb, _, _ = projection
        cam = self.problem.camera
        ru = torch.add(term.data['neg_target_u'], a, alpha=cam.fx)
        rv = torch.add(term.data['neg_target_v'], bb, alpha=cam.fy)
        nsq = (ru * ru).addcmul_(rv, rv)
        sqrt_w, s = self._sqrt_weight(nsq, term, front, covariance)
        rows = self._rows(term, recording)
        sc = rows.mul(_SC, sqrt_w, c)
        rows.mul(_SCA, sc, a)
        rows.mul(_SCB, sc, bb)
        sa = rows.mul(_SA, sqrt_w, a)
        sb = rows.mul(_SB, sqrt_w, bb)
        rows.mul(_SAB, sa, bb)
        rows.addcmul(_S1A2, sqrt_w, sa, a)
        rows.addcmul(_S1B2, sqrt_w, sb, bb)
        rows.mul(_SRU, sqrt_w, ru)
        rows.mul(_SRV, sqrt_w, rv)
        rows.put(_SW, sqrt_w)
        return rows.matrix(), s, nsq, front

    def _rigid_rows(self, term: _Term, xp, covariance: bool, recording: bool):
        res = xp - term.data['points1']
        nsq = (res[:, 0] * res[:, 0]).addcmul_(res[:, 1], res[:, 1]).addcmul_(res[:, 2], res[:, 2])
        sqrt_w, s = self._sqrt_weight(nsq, term, None, covariance)
        if recording:
            feats = torch.cat([sqrt_w[:, None], sqrt_w[:, None] * xp, sqrt_w[:, None] * res], dim=1)
        else:
            feats = self._rows(term, recording).buffer
            feats[:, 0].copy_(sqrt_w)
            torch.mul(sqrt_w[:, None], xp, out=feats[:, 1:4])
            torch.mul(sqrt_w[:, None], res, out=feats[:, 4:7])
        return feats, s, nsq, None
