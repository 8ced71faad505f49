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
"""

from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from drisf_ros.core import fused
from drisf_ros.core.geometry import MIN_DEPTH
from drisf_ros.core.problem import InstanceProblem, segment_sum
from drisf_ros.core.robust import Charbonnier

PHOTO, RIGID, FLOW = 0, 1, 2


@dataclass
class InstanceSums:
    """Per-instance sums at one set of motions.

    energy (B,), hessian (B, 6, 6) = sum w J^T J, gradient (B, 6) = sum w J^T r.
    With ``covariance=True`` (where H, b and the rest use floored weights, the energy does not)
    also: residual_count (B,) points that enter a term,
    weighted_sq (B,) = sum w |r|^2, score_outer (B, 6, 6) = sum over pixels of g_p g_p^T with
    g_p = sum_terms w J^T r of that pixel, and curvature (B, 6, 6) = sum over terms and pixels of
    the rho'' correction c (J^T r)(J^T r)^T, c = 4 alpha (alpha - 1) s^(alpha - 2), which turns H
    into the Gauss-Newton approximation of the robust energy's true Hessian.
    """

    energy: torch.Tensor
    hessian: torch.Tensor
    gradient: torch.Tensor
    residual_count: torch.Tensor | None = None
    weighted_sq: torch.Tensor | None = None
    score_outer: torch.Tensor | None = None
    curvature: torch.Tensor | None = None

    def where(self, take: torch.Tensor, other: InstanceSums) -> InstanceSums:
        """Per instance: these sums where ``take`` (B,) bool, ``other``'s elsewhere."""

        def pick(a, b):
            if a is None or b is None:
                return None
            return torch.where(take.view(-1, *([1] * (a.dim() - 1))), a, b)

        return InstanceSums(*(pick(getattr(self, f), getattr(other, f)) for f in self.__dataclass_fields__))


class _Layout:
    """How a term's feature rows map to its weighted Jacobian rows and residuals.

    ``components``: one (column coefficients, residual row) per residual component m, with
    column coefficients a list of (feature row, Jacobian column, factor): sqrt(w) J_m[col] =
    sum factor * F[row]. ``weight_row`` is the feature row holding sqrt(w) itself.
    ``blocks``: row ranges [lo, hi) whose Gram matrices are formed separately; every component
    must lie inside one of them. Products of rows that no component pairs are never needed, so
    a term whose components use different rows (flow: u and v) pays for two small Grams instead
    of one large one.
    """

    def __init__(self, n_features: int, components, weight_row: int, dtype, device, blocks=None):
        self.n = n_features
        self.weight_row = weight_row
        self.residual_rows = [res for _, res in components]
        self.coefficients = [coeffs for coeffs, _ in components]
        self.blocks = []  # (lo, hi, reduce map (n_b * n_b, 44))
        placed = [False] * len(components)
        weight_placed = False
        for lo, hi in blocks or [(0, n_features)]:
            nb = hi - lo
            proj = torch.zeros(len(components), nb, 6, dtype=dtype, device=device)
            select = torch.zeros(len(components), nb, dtype=dtype, device=device)
            for i, (coeffs, res) in enumerate(components):
                rows = [row for row, _, _ in coeffs] + [res]
                if placed[i] or not all(lo <= row < hi for row in rows):
                    continue
                placed[i] = True
                select[i, res - lo] = 1.0
                for row, col, factor in coeffs:
                    proj[i, row - lo, col] += factor
            # One linear map from the flattened Gram matrix G (n_b * n_b) to what the solver
            # needs: H = sum_m P_m^T G P_m (36), b = sum_m P_m^T G e_m (6),
            # sum w r^2 = sum_m G[e_m, e_m] and sum w = G[w, w].
            n2 = nb * nb
            to_h = torch.einsum('mfi,mgj->fgij', proj, proj).reshape(n2, 36)
            to_b = torch.einsum('mfi,mg->fgi', proj, select).reshape(n2, 6)
            to_wsq = torch.einsum('mf,mg->fg', select, select).reshape(n2, 1)
            to_w = torch.zeros(n2, 1, dtype=dtype, device=device)
            if not weight_placed and lo <= weight_row < hi:
                weight_placed = True
                to_w[(weight_row - lo) * nb + (weight_row - lo)] = 1.0
            self.blocks.append((lo, hi, torch.cat([to_h, to_b, to_wsq, to_w], dim=1)))
        if not (all(placed) and weight_placed):
            raise ValueError('every component and the weight row must lie inside one block')

    def sums(self, feats: torch.Tensor, instance: torch.Tensor, b: int):
        """(K, n, C) features -> per instance H (B, 6, 6), b (B, 6), sum w r^2 (B,), sum w (B,)."""
        out = None
        for lo, hi, reduce_map in self.blocks:
            f = feats if (lo, hi) == (0, self.n) else feats[:, lo:hi]
            gram = segment_sum(torch.bmm(f, f.transpose(1, 2)), instance, b)
            part = gram.reshape(b, -1) @ reduce_map
            out = part if out is None else out + part
        return out[:, :36].reshape(-1, 6, 6), out[:, 36:42], out[:, 42], out[:, 43]

    def point_score(self, feats: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """(K, n, C) features -> (K, 6, C) w J^T r of every pixel, written into ``out`` if given.

        Column col is sum over components m and their coefficients of factor * F[row] * F[r_m];
        each residual row is scaled once per distinct factor, so a column costs one product.
        """
        scaled: dict[tuple[int, float], torch.Tensor] = {}
        columns: list[torch.Tensor | None] = [None] * 6
        for coeffs, res_row in zip(self.coefficients, self.residual_rows):
            for feature, col, factor in coeffs:
                key = (res_row, factor)
                if key not in scaled:
                    scaled[key] = feats[:, res_row] if factor == 1.0 else feats[:, res_row] * factor
                prev = columns[col]
                if prev is None:
                    kw = {} if out is None else {'out': out[:, col]}
                    columns[col] = torch.mul(feats[:, feature], scaled[key], **kw)
                elif out is None:
                    columns[col] = torch.addcmul(prev, feats[:, feature], scaled[key])
                else:
                    prev.addcmul_(feats[:, feature], scaled[key])
        for col in range(6):
            if columns[col] is None:
                if out is None:
                    columns[col] = torch.zeros_like(feats[:, 0])
                else:
                    out[:, col].zero_()
        return out if out is not None else torch.stack(columns, dim=1)


@dataclass
class _Term:
    """One energy term on the chunks that use it, with its static inputs gathered once."""

    name: str
    chunks: torch.Tensor  # (K_t,) global chunk indices
    take: slice | torch.Tensor  # how to select those chunks from a (K, ...) tensor
    instance: torch.Tensor  # (K_t,) instance index of each chunk
    lam: torch.Tensor  # (K_t, 1) term weight of each chunk
    sqrt_scale: torch.Tensor  # (K_t, C) sqrt(2 alpha lambda) on usable points, 0 elsewhere
    usable: torch.Tensor  # (K_t, C) bool: the points the term can use (sqrt_scale > 0)
    data: dict  # term-specific static rows
    layout: _Layout
    _log_scale: torch.Tensor | None = None

    @property
    def log_scale(self) -> torch.Tensor:
        """log sqrt_scale (-inf where unusable), formed on first use (only eager evaluation needs it)."""
        if self._log_scale is None:
            self._log_scale = torch.log(self.sqrt_scale)
        return self._log_scale

    def select(self, tensor: torch.Tensor) -> torch.Tensor:
        if isinstance(self.take, slice):
            return tensor[self.take]
        return tensor.index_select(0, self.take)


class _Rows:
    """The (K, n, C) feature matrix of a term, written row by row.

    Without gradients the rows go straight into a buffer reused across evaluations (no copy,
    no fresh memory); with gradients each row is its own tensor and they are stacked.
    """

    def __init__(self, buffer: torch.Tensor | None):
        self.buffer = buffer
        self.rows: dict[int, torch.Tensor] = {}

    def _out(self, i: int) -> dict:
        return {} if self.buffer is None else {'out': self.buffer[:, i]}

    def _keep(self, i: int, value: torch.Tensor) -> torch.Tensor:
        if self.buffer is None:
            self.rows[i] = value
        return value

    def mul(self, i: int, a, b) -> torch.Tensor:
        return self._keep(i, torch.mul(a, b, **self._out(i)))

    def addcmul(self, i: int, base, a, b) -> torch.Tensor:
        return self._keep(i, torch.addcmul(base, a, b, **self._out(i)))

    def put(self, i: int, value: torch.Tensor) -> None:
        if self.buffer is None:
            self.rows[i] = value
        else:
            self.buffer[:, i].copy_(value)

    def matrix(self) -> torch.Tensor:
        if self.buffer is not None:
            return self.buffer
        return torch.stack([self.rows[i] for i in range(len(self.rows))], dim=1)


_image_cache: list[tuple] = []  # (weakref to image1, its version, fx, fy, interleaved, result)


def scaled_image(image1: torch.Tensor, fx: float, fy: float, *, interleaved: bool = False) -> torch.Tensor:
    """L1 with its gradients scaled by fx, fy (so J = Ix' [c, 0, ..] + Iy' [0, c, ..]) from the
    problem's (1, 3, H, W) image: as (1, 3, H, W), or ``interleaved`` as (H, W, 4) rows
    [L1, fx Ix, fy Iy, 0] per pixel (the compiled kernel's layout). Formed once per image: every
    evaluator of a solve (steppers, continuation stages) shares the problem's image1."""
    # Inference tensors (the pipeline runs under inference_mode) have no version counter; they
    # are matched by identity alone.
    version = None if image1.is_inference() else image1._version
    _image_cache[:] = [entry for entry in _image_cache if entry[0]() is not None]  # drop dead images
    for ref, ver, cfx, cfy, inter, result in _image_cache:
        if ref() is image1 and ver == version and (cfx, cfy, inter) == (fx, fy, interleaved):
            return result
    img = image1.detach() if not image1.requires_grad else image1
    scaled = torch.cat([img[:, :1], img[:, 1:2] * fx, img[:, 2:3] * fy], dim=1)
    if interleaved:
        scaled = torch.cat([scaled[0], torch.zeros_like(scaled[0, :1])]).permute(1, 2, 0).contiguous()
    if image1.requires_grad and torch.is_grad_enabled():
        return scaled  # part of a recorded graph: not shared
    _image_cache.insert(0, (weakref.ref(image1), version, fx, fy, interleaved, scaled))
    del _image_cache[4:]
    return scaled


def _shared_layout(factory):
    """Build each layout once per process and argument set (its small constant matrices took
    ~100 tiny tensor writes per evaluator). Built outside inference mode, so a layout made under
    the pipeline's inference_mode can still serve a differentiated solve."""
    cached = functools.lru_cache(maxsize=64)(factory)

    @functools.wraps(factory)
    def build(*args):
        with torch.inference_mode(False), torch.no_grad():
            return cached(*args)

    return build


@_shared_layout
def _photo_layout(dtype, device) -> _Layout:
    # With g = sqrt(w) * (fx Ix, fy Iy), the image-space row is n = (gx c, gy c, -(gx a + gy b) c)
    # and J = n^T [I, -hat(X')] = [n, X' x n]. Rows: j0 = gx c, j1 = gy c, j2 = gx a c + gy b c
    # (= -n_z), j3 = y j2 + z j1 (= -(X' x n)_x), j4 = z j0 + x j2, j5 = x j1 - y j0, r, sqrt(w).
    cols = [(0, 0, 1.0), (1, 1, 1.0), (2, 2, -1.0), (3, 3, -1.0), (4, 4, 1.0), (5, 5, 1.0)]
    return _Layout(8, [(cols, 6)], 7, dtype, device)


# Flow rows (all times sqrt(w)), ordered so that the rows J_u and r_u use (with the weight) are
# rows 0-6 and those of J_v and r_v rows 5-10: two Grams of 7 and 6 rows instead of one of 11.
_SCA, _S1A2, _SB, _SRU, _SW, _SC, _SAB, _SCB, _S1B2, _SA, _SRV = range(11)


@_shared_layout
def _flow_layout(fx: float, fy: float, dtype, device) -> _Layout:
    u = [(_SC, 0, fx), (_SCA, 2, -fx), (_SAB, 3, -fx), (_S1A2, 4, fx), (_SB, 5, -fx)]
    v = [(_SC, 1, fy), (_SCB, 2, -fy), (_S1B2, 3, -fy), (_SAB, 4, fy), (_SA, 5, fy)]
    return _Layout(11, [(u, _SRU), (v, _SRV)], _SW, dtype, device, blocks=[(0, 7), (5, 11)])


@_shared_layout
def _rigid_layout(dtype, device) -> _Layout:
    # Rows: sqrt(w) * [1, x', y', z', r_x, r_y, r_z]; J_m = e_m^T [I, -hat(X')].
    one, x, y, z = 0, 1, 2, 3
    comps = [
        ([(one, 0, 1.0), (z, 4, 1.0), (y, 5, -1.0)], 4),
        ([(one, 1, 1.0), (z, 3, -1.0), (x, 5, 1.0)], 5),
        ([(one, 2, 1.0), (y, 3, 1.0), (x, 4, -1.0)], 6),
    ]
    return _Layout(7, comps, one, dtype, device)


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

    def evaluate(self, motion: torch.Tensor, *, covariance: bool = False) -> InstanceSums:
        """motion (B, 4, 4) -> per-instance sums. ``covariance`` adds the quantities the
        sandwich covariance needs (their weights floor s, see ``_sqrt_weight``; the energy is
        the same either way)."""
        b = self.n_instances
        dtype = self.problem.points0.dtype
        device = self.problem.points0.device
        recording = torch.is_grad_enabled() and (self._inputs_need_grad or motion.requires_grad)
        if self._use_fused and not recording:
            if self._fused is None:
                self._fused = fused.FusedSums(self)
            return self._fused.evaluate(motion, covariance)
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


class _CovarianceSums:
    """Accumulates counts, sum w r^2, the per-pixel score g_p and the rho'' curvature."""

    def __init__(self, ev: EnergyEvaluator, b: int):
        p = ev.problem
        k, c = p.valid.shape
        dtype, device = p.points0.dtype, p.points0.device
        self.ev = ev
        self.b = b
        self.count = torch.zeros(b, dtype=dtype, device=device)
        self.wsq = torch.zeros(b, dtype=dtype, device=device)
        self.curvature = torch.zeros(b, 6, 6, dtype=dtype, device=device)
        self.score: torch.Tensor | None = None  # (K, 6, C) g_p per pixel, all terms
        self.shape = (k, 6, c)

    def add(self, term: _Term, feats, w, ws, nsq, mask, recording: bool) -> None:
        """w, ws: the term's IRLS weights and w * s; mask: the term's per-evaluation validity
        (in front, inside the image) or None."""
        ev, b = self.ev, self.b
        alpha = ev.robust.alpha
        instance = term.instance
        live = term.usable
        if mask is not None:
            live = live & mask
        self.count = self.count + segment_sum(live.sum(1).to(w.dtype), instance, b)
        self.wsq = self.wsq + segment_sum((w * nsq).sum(1), instance, b)
        buffer = None
        if not recording:
            buffer = ev._buffer(term.name + '_score', (w.shape[0], 6, w.shape[1]), w)
        jtr = term.layout.point_score(feats, buffer)  # (k, 6, C) w J^T r per pixel
        # c (J^T r)(J^T r)^T = kappa (w J^T r)(w J^T r)^T with kappa = c / w^2 = (alpha - 1) / (alpha lambda s^alpha)
        # = 2 (alpha - 1) / (w s), since w s = 2 alpha lambda s^alpha.
        kappa = torch.where(w > 0, (2 * (alpha - 1)) / ws.clamp_min(1e-30), 0.0)
        if recording:
            scaled = jtr * kappa[:, None]
        else:  # into a reused buffer: a fresh (K, 6, C) tensor costs three times as much here
            scaled = torch.mul(jtr, kappa[:, None], out=ev._buffer(term.name + '_kappa_score', jtr.shape, jtr))
        self.curvature = self.curvature + segment_sum(torch.bmm(scaled, jtr.transpose(1, 2)), instance, b)
        covers_all = jtr.shape == self.shape
        if recording:
            if covers_all:
                self.score = jtr if self.score is None else self.score + jtr
            else:
                base = torch.zeros(self.shape, dtype=jtr.dtype, device=jtr.device) if self.score is None else self.score
                self.score = base.index_add(0, term.chunks, jtr)
        elif covers_all and self.score is None:
            self.score = jtr  # the term's own buffer: later terms add into it
        else:
            if self.score is None:
                self.score = torch.zeros(self.shape, dtype=jtr.dtype, device=jtr.device)
            if covers_all:
                self.score.add_(jtr)
            else:
                self.score.index_add_(0, term.chunks, jtr)

    def finish(self, out: InstanceSums) -> None:
        ev = self.ev
        out.residual_count = self.count
        out.weighted_sq = self.wsq
        out.curvature = self.curvature
        if self.score is None:
            out.score_outer = torch.zeros_like(self.curvature)
        else:
            out.score_outer = segment_sum(torch.bmm(self.score, self.score.transpose(1, 2)), ev.chunk_instance, ev.n_instances)
