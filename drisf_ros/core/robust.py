"""The generalized Charbonnier penalty (Sun et al. 2010) used by every DRISF energy.

rho(x) = (x^2 + eps^2)^alpha, applied to the Euclidean norm x of one residual vector.
For IRLS the weight is w(x) = rho'(x) / x = 2 alpha (x^2 + eps^2)^(alpha - 1), so that the
weighted least-squares gradient sum w r^T J equals the gradient of sum rho(|r|).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Charbonnier:
    alpha: float = 0.45
    eps: float = 1e-5

    def rho(self, norm_sq: torch.Tensor) -> torch.Tensor:
        """Penalty from the squared residual norm (any shape)."""
        return (norm_sq + self.eps**2) ** self.alpha

    def weight(self, norm_sq: torch.Tensor) -> torch.Tensor:
        """IRLS weight rho'(x) / x from the squared residual norm."""
        return 2 * self.alpha * (norm_sq + self.eps**2) ** (self.alpha - 1)
