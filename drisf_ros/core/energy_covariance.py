"""What ``EnergyEvaluator.evaluate(covariance=True)`` adds to the sums: residual counts, sum w r^2,
the per-pixel score outer products and the rho'' curvature (``InstanceSums`` documents each)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from drisf_ros.core.problem import segment_sum
from drisf_ros.core.energy_rows import InstanceSums, _Term

if TYPE_CHECKING:
    from drisf_ros.core.energies import EnergyEvaluator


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
            out.pixel_scores = torch.zeros(self.shape, dtype=self.curvature.dtype, device=self.curvature.device)
        else:
            out.score_outer = segment_sum(torch.bmm(self.score, self.score.transpose(1, 2)), ev.chunk_instance, ev.n_instances)
            out.pixel_scores = self.score
