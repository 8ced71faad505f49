"""The feature-row machinery of ``drisf_ros.core.energies`` (see its docstring for the method):
``InstanceSums`` (what an evaluation returns), ``_Layout`` (feature rows -> weighted Jacobian rows
and residuals, Gram matrices -> H, b, energy), ``_Term`` and ``_Rows`` (one term's chunks and its
row buffer), the three terms' shared layouts, and ``scaled_image`` (L1 with fx/fy-scaled gradients)."""

from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass

import torch

from drisf_ros.core import fused
from drisf_ros.core.problem import segment_sum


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
    # (K, 6, C) g_p of every pixel in the problem's chunk layout (covariance mode): per chunk,
    # not per instance, so ``where`` (which mixes two evaluations' instances) drops it.
    pixel_scores: torch.Tensor | None = None

    def where(self, take: torch.Tensor, other: InstanceSums) -> InstanceSums:
        """Per instance: these sums where ``take`` (B,) bool, ``other``'s elsewhere (no pixel scores)."""

        def pick(a, b):
            if a is None or b is None:
                return None
            return torch.where(take.view(-1, *([1] * (a.dim() - 1))), a, b)

        return InstanceSums(*(pick(getattr(self, f), getattr(other, f)) for f in self.__dataclass_fields__
                              if f != 'pixel_scores'))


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
    if interleaved and fused.serves_cpu_float32(image1):
        scaled = fused.interleave_image(img, fx, fy)
    else:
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
