"""Robust losses rho(s) of the squared residual norm s = |r|^2 (Ceres convention: cost = 0.5 rho(s)).

The solver uses them by iteratively reweighted least squares: each residual block and its Jacobian are
scaled by sqrt(rho'(s)) (the IRLS weight), so a robust problem is solved as a sequence of weighted
Gauss-Newton problems.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ekalibr_torch.errors import InvalidValueError

Tensor = torch.Tensor


@dataclass(frozen=True)
class HuberLoss:
    """rho(s) = s for s <= delta^2, 2 delta sqrt(s) - delta^2 beyond (delta in whitened units)."""

    delta: float = 1.0

    def __post_init__(self):
        if not self.delta > 0:
            raise InvalidValueError(f"HuberLoss.delta must be > 0, got {self.delta}")

    def rho(self, s: Tensor) -> tuple[Tensor, Tensor]:
        """(rho(s), rho'(s))."""
        d2 = self.delta * self.delta
        inlier = s <= d2
        root = torch.sqrt(torch.where(inlier, torch.ones_like(s), s))
        rho = torch.where(inlier, s, 2.0 * self.delta * root - d2)
        drho = torch.where(inlier, torch.ones_like(s), self.delta / root)
        return rho, drho


@dataclass(frozen=True)
class CauchyLoss:
    """rho(s) = delta^2 log(1 + s / delta^2)."""

    delta: float = 1.0

    def __post_init__(self):
        if not self.delta > 0:
            raise InvalidValueError(f"CauchyLoss.delta must be > 0, got {self.delta}")

    def rho(self, s: Tensor) -> tuple[Tensor, Tensor]:
        d2 = self.delta * self.delta
        return d2 * torch.log1p(s / d2), 1.0 / (1.0 + s / d2)


def irls_weights(loss, residual: Tensor) -> tuple[Tensor, Tensor]:
    """(per-block cost contribution rho(s) (N,), sqrt(rho'(s)) (N,)) for residual blocks (N, m)."""
    s = (residual * residual).sum(-1)
    if loss is None:
        return s, torch.ones_like(s)
    rho, drho = loss.rho(s)
    return rho, torch.sqrt(drho)
