"""Helpers for the optim tests: tiny synthetic spline problems and central-difference Jacobians."""
import torch

from ekalibr_torch.lie import quat_exp
from ekalibr_torch.testing import central_difference

DT_NS = 100_000_000  # 0.1 s knots


def random_knots(n, gen, rot_scale=0.6, pos_scale=0.5):
    q = quat_exp(torch.randn(n, 3, generator=gen, dtype=torch.float64) * rot_scale)
    p = torch.randn(n, 3, generator=gen, dtype=torch.float64) * pos_scale
    return q, p


def sample_times(n_knots, n, gen, margin=0.0):
    t_max = (n_knots - 3) * 0.1
    return torch.sort(torch.rand(n, generator=gen, dtype=torch.float64) * (t_max - 2 * margin) + margin).values


def central_jacobian(problem, values, h=1e-6):
    """Central differences of all whitened residuals along every tangent direction (independent of the
    analytic blocks: only ``residual`` and ``retract`` are used)."""
    def residuals(d):
        v = problem.retract(values, d)
        return torch.cat([c.residual(v).reshape(-1) for c in problem.costs])

    return central_difference(residuals, torch.zeros(problem.num_parameters, dtype=torch.float64), h)
