"""Helpers for the optim tests: tiny synthetic spline problems and central-difference Jacobians."""
import torch

from ekalibr_torch.lie import quat_exp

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
    n = problem.num_parameters
    cols = []
    for i in range(n):
        e = torch.zeros(n, dtype=torch.float64)
        e[i] = h
        rp = torch.cat([c.residual(problem.retract(values, e)).reshape(-1) for c in problem.costs])
        rm = torch.cat([c.residual(problem.retract(values, -e)).reshape(-1) for c in problem.costs])
        cols.append((rp - rm) / (2 * h))
    return torch.stack(cols, dim=-1)
