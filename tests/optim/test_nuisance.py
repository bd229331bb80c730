"""Nuisance blocks (per-frame rotations) eliminated by Schur complement: Jacobians, optimum vs scipy,
border covariance vs an independent dense Hessian, implicit gradients through the elimination."""
import numpy as np
import pytest
import torch
from scipy.optimize import least_squares

from ekalibr_torch import optim
from ekalibr_torch.lie import quat_exp, quat_rotate
from ekalibr_torch.testing import central_difference

from optim_helpers import central_jacobian


def _problem(gen, obs=None):
    m, per = 5, 8
    q_true = quat_exp(torch.randn(m, 3, generator=gen, dtype=torch.float64))
    pts = torch.randn(m * per, 3, generator=gen, dtype=torch.float64)
    idx = torch.arange(m).repeat_interleave(per)
    s_true = torch.tensor([1.2, 0.8, 1.1], dtype=torch.float64)
    t_true = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    if obs is None:
        obs = s_true * quat_rotate(q_true[idx], pts) + t_true + 0.01 * torch.randn(m * per, 3, generator=gen,
                                                                                  dtype=torch.float64)
    q0 = optim.NuisanceBlocks(q_true, manifold="so3").retract(
        q_true, 0.1 * torch.randn(m * 3, generator=gen, dtype=torch.float64))
    frames = optim.NuisanceBlocks(q0, manifold="so3", name="frames")
    s = optim.VectorVar(torch.ones(3, dtype=torch.float64), name="scale")
    t = optim.VectorVar(torch.zeros(3, dtype=torch.float64), name="offset")

    def fn(q_rows, sv, tv, P, Y):
        return (sv * quat_rotate(q_rows, P) + tv - Y) * 10.0

    cost = optim.AutoDiffCost(fn, [frames, s, t], {"P": pts, "Y": obs}, blocks={frames: idx}, name="ba")
    return optim.Problem([cost]), (frames, s, t), obs


@pytest.mark.slow
def test_nuisance_schur_solve(gen):
    problem, (frames, s, t), _ = _problem(gen)
    assert problem.nd == 15 and problem.nb == 6 and problem.nk == 0
    values = problem.initial_values()
    _, j = problem.dense_jacobian(values)
    torch.testing.assert_close(j, central_jacobian(problem, values), atol=1e-7, rtol=1e-7)
    sol = optim.solve(problem, config=optim.SolverConfig(function_tolerance=1e-14, parameter_tolerance=1e-14))
    assert sol.summary.success
    x0 = problem.initial_values()

    def fun(d):
        v = problem.retract(x0, torch.as_tensor(d))
        return problem.costs[0].residual(v).reshape(-1).numpy()

    ref = least_squares(fun, np.zeros(problem.num_parameters), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert abs(sol.summary.final_cost - 0.5 * float(np.sum(ref.fun ** 2))) < 1e-9 * sol.summary.final_cost
    v_ref = problem.retract(x0, torch.as_tensor(ref.x))
    torch.testing.assert_close(sol[s], v_ref[s], atol=1e-8, rtol=0)
    torch.testing.assert_close(sol[t], v_ref[t], atol=1e-8, rtol=0)
    # covariance of the border with the nuisance blocks marginalised
    cov = optim.estimate_covariance(sol)
    jj = central_jacobian(problem, sol.values)
    h_inv = torch.linalg.inv(jj.T @ jj)
    torch.testing.assert_close(cov.matrix, h_inv[:6, :6], rtol=1e-5, atol=1e-12)


@pytest.mark.slow
def test_nuisance_implicit_gradient(gen):
    _, _, obs = _problem(torch.Generator().manual_seed(99))
    obs = obs + 0.3 * torch.randn(obs.shape, generator=gen, dtype=torch.float64)  # large residuals
    c = torch.randn(3, generator=gen, dtype=torch.float64)
    cfg = optim.SolverConfig(function_tolerance=1e-15, parameter_tolerance=1e-15)
    y = obs.clone().requires_grad_(True)
    g2 = torch.Generator().manual_seed(99)

    def solve_with(yv, diff=False):
        gg = torch.Generator().manual_seed(99)
        p, (fr, sv, tv), _ = _problem(gg, obs=yv)
        sol = optim.solve(p, config=cfg, differentiable=diff, implicit_hessian="exact")
        return (sol[sv] * c).sum() + sol[fr][:, 1:].sum()

    solve_with(y, diff=True).backward()
    picks = torch.randperm(y.numel(), generator=g2)[:3].tolist()
    with torch.no_grad():
        fds = central_difference(solve_with, obs, 1e-4, indices=picks)
    for i, fd in zip(picks, fds.tolist()):
        an = float(y.grad.reshape(-1)[i])
        assert abs(an - fd) <= 1e-4 * max(abs(fd), 1e-3), (i, an, fd)
