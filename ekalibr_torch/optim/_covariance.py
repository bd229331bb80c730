"""Uncertainty at the optimum: marginal covariance of the calibration parameters and residual statistics.

The covariance of the border block is (H^-1)_bb = S^-1 with S = C - B^T A^-1 B the Schur complement of
the knot block in the (undamped, IRLS-weighted) Gauss-Newton Hessian H = J^T J of the whitened
residuals -- i.e. the Laplace / Cramer-Rao approximation, valid when the weights are 1/sigma.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.errors import UnobservableError
from ekalibr_torch.optim._linear import Factorization
from ekalibr_torch.optim._robust import irls_weights

Tensor = torch.Tensor


@dataclass
class Covariance:
    """Marginal covariance of the free border (calibration) variables, in their tangent coordinates.

    matrix: (nb, nb). variables: the free border variables in order. offsets: start column of each.
    scale: the factor applied (1, or the posterior residual variance 2 cost / (m - n)).
    knot_variances: (n_knots, P) marginal variances of the knot tangents, if requested.
    """

    matrix: Tensor
    variables: list
    offsets: dict
    scale: float = 1.0
    knot_variances: Tensor | None = None

    def block(self, var) -> Tensor:
        o = self.offsets[var]
        return self.matrix[o: o + var.dof, o: o + var.dof]

    def stddev(self, var) -> Tensor:
        """(dof,) standard deviations of one variable (rad for SO3Var tangents, m, s, ...)."""
        return torch.sqrt(torch.diagonal(self.block(var)).clamp_min(0.0))

    def stddevs(self) -> dict:
        """{variable name: (dof,) standard deviations}."""
        return {v.name: self.stddev(v) for v in self.variables}


@torch.no_grad()
def estimate_covariance(solution, scale_by_residual_variance: bool = False, knot_variances: bool = False,
                        ridge: float = 0.0) -> Covariance:
    """Covariance of every free calibration (border) variable at the solution.

    Args:
        solution: a :class:`Solution` from :func:`solve`.
        scale_by_residual_variance: multiply by 2 cost / (m - n) (use when the weights are not 1/sigma).
        knot_variances: also return the marginal variances of the knot tangents (O(n_knots^2): small problems).
        ridge: added to the diagonal of H (only to regularise gauge freedoms, e.g. a gyro-only fit whose
            global rotation is free; it biases the result, so it is 0 by default).
    Raises:
        UnobservableError: H is not positive definite (a gauge freedom or an unobservable parameter).
    """
    problem = solution.problem
    ne, cost, _ = problem.linearize(solution.values)
    damping = None
    if ridge:
        damping = torch.full((ne.nk + ne.nb,), float(ridge), dtype=ne.ab.dtype, device=ne.ab.device)
    try:
        fac = Factorization(ne, damping)
    except np.linalg.LinAlgError as exc:
        diag = ne.diagonal()
        raise UnobservableError(
            "estimate_covariance: the Gauss-Newton Hessian is not positive definite "
            f"({exc}); a gauge freedom (e.g. the global rotation of a gyro-only fit) or an unobservable "
            "calibration parameter. Fix the gauge or pass ridge > 0.",
            {"min_diagonal": float(diag.min()) if diag.numel() else 0.0, "num_parameters": int(diag.numel())}) from None
    scale = 1.0
    if scale_by_residual_variance:
        dof = problem.num_residuals - problem.num_parameters
        scale = 2.0 * cost / max(dof, 1)
    cov = fac.border_covariance() * scale
    kv = None
    if knot_variances and problem.nk:
        kv = (fac.knot_marginal_variances() * scale).reshape(problem.n_knots, problem.P)
    return Covariance(cov, list(problem.border_vars), dict(problem.border_offset), scale, kv)


@dataclass
class ResidualStats:
    """Whitened residual statistics of one group: count (blocks), dim, cost (0.5 sum rho), rms (per
    component), chi2_per_dof (sum |r|^2 / (count * dim); ~1 for correctly weighted, well-fit data), mean and
    std per component, max block norm."""

    count: int
    dim: int
    cost: float
    rms: float
    chi2_per_dof: float
    mean: Tensor
    std: Tensor
    max_norm: float


def residual_statistics(solution, residuals: dict | None = None) -> dict:
    """{group name: :class:`ResidualStats`} at the solution; ``residuals``: {cost: (N, m) residual} already
    evaluated there (the others are evaluated)."""
    out = {}
    residuals = residuals or {}
    with torch.no_grad():
        for c in solution.problem.costs:
            r = residuals.get(c)
            if r is None:
                r = c.residual(solution.values)
            rho, _ = irls_weights(c.loss, r)
            n, m = r.shape
            sq = float((r * r).sum())
            out[c.name] = ResidualStats(
                count=n, dim=m, cost=0.5 * float(rho.sum()), rms=(sq / max(n * m, 1)) ** 0.5,
                chi2_per_dof=sq / max(n * m, 1), mean=r.mean(0), std=r.std(0) if n > 1 else torch.zeros(m),
                max_norm=float(torch.linalg.vector_norm(r, dim=-1).max()) if n else 0.0)
    return out
