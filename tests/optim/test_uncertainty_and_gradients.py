"""Covariance = inverse of an independently computed dense Hessian; implicit gradients vs finite differences."""
import pytest
import torch

from ekalibr_torch import optim
from ekalibr_torch.errors import UnobservableError
from ekalibr_torch.lie import so3_exp
from ekalibr_torch.testing import central_difference

from optim_helpers import DT_NS, central_jacobian, random_knots, sample_times

TIGHT = optim.SolverConfig(function_tolerance=1e-15, parameter_tolerance=1e-15, gradient_tolerance=1e-14)


@torch.no_grad()
def _rig(gen, n=7, n_imu=30, n_pose=10):
    q, p = random_knots(n, gen, rot_scale=0.5)
    spl_r = optim.SO3Knots(q, 0, DT_NS).to_spline(q)
    spl_p = optim.RnKnots(p, 0, DT_NS).to_spline(p)
    t = sample_times(n, n_imu, gen)
    tp = sample_times(n, n_pose, gen)
    rnd = lambda m, s: torch.randn(m, 3, generator=gen, dtype=torch.float64) * s
    gyro = spl_r.evaluate(t).omega_b.detach() + rnd(n_imu, 0.02)
    r_pose = (spl_r.rotation(tp) @ so3_exp(rnd(n_pose, 0.02))).detach()
    p_pose = spl_p.evaluate(tp).detach() + rnd(n_pose, 0.01)
    return q, p, t, tp, gyro, r_pose, p_pose


@pytest.mark.slow
def test_border_covariance_equals_inverse_dense_hessian(gen):
    q, p, t, tp, gyro, r_pose, p_pose = _rig(gen)
    so3 = optim.SO3Knots(q, 0, DT_NS)
    pos = optim.RnKnots(p, 0, DT_NS)
    bias = optim.VectorVar(torch.zeros(3, dtype=torch.float64), name="bg")
    grav = optim.S2Var(torch.tensor([0.1, 0.0, -9.81], dtype=torch.float64))
    ba = optim.VectorVar(torch.zeros(3, dtype=torch.float64), name="ba")
    with torch.no_grad():
        f = torch.randn(t.shape[0], 3, generator=gen, dtype=torch.float64) + torch.tensor([0, 0, 9.81])
    costs = [optim.GyroCost(t, gyro, so3, weight=50.0, bias=bias),
             optim.AccelCost(t, f, so3, pos, gravity=grav, weight=10.0, bias=ba),
             optim.SO3Cost(tp, r_pose, so3, weight=50.0), optim.PositionCost(tp, p_pose, pos, weight=100.0)]
    problem = optim.Problem(costs)
    sol = optim.solve(problem)
    cov = optim.estimate_covariance(sol, knot_variances=True)
    j = central_jacobian(problem, sol.values)
    h_inv = torch.linalg.inv(j.T @ j)
    nk = problem.nk
    torch.testing.assert_close(cov.matrix, h_inv[nk:, nk:], rtol=1e-5, atol=1e-12)
    torch.testing.assert_close(cov.knot_variances.reshape(-1), torch.diagonal(h_inv)[:nk], rtol=1e-5, atol=1e-14)
    assert set(cov.stddevs()) == {"bg", "gravity", "ba"}
    assert cov.stddev(grav).shape == (2,)
    stats = optim.residual_statistics(sol)
    assert stats["gyro"].count == t.shape[0] and stats["gyro"].dim == 3
    assert abs(sum(s.cost for s in stats.values()) - sol.summary.final_cost) < 1e-9 * sol.summary.final_cost


def test_gauge_freedom_is_reported(gen):
    q, _, t, _, gyro, _, _ = _rig(gen)
    so3 = optim.SO3Knots(q, 0, DT_NS)
    bias = optim.VectorVar(torch.zeros(3, dtype=torch.float64))
    sol = optim.solve(optim.Problem([optim.GyroCost(t, gyro, so3, weight=50.0, bias=bias)]))
    with pytest.raises(UnobservableError):
        optim.estimate_covariance(sol)  # a gyro-only fit leaves the global rotation free
    assert optim.estimate_covariance(sol, ridge=1e-6).matrix.shape == (3, 3)


def _fd_check(build, inputs, loss_of, cfg, n_entries, gen, hessian, rel_step=1e-4, rtol=1e-4):
    """Implicit gradient of loss_of(solution) w.r.t. each input vs central differences (re-solving)."""
    leaves = [x.clone().requires_grad_(True) for x in inputs]
    sol = optim.solve(build(*leaves), config=cfg, differentiable=True, implicit_hessian=hessian)
    loss_of(sol).backward()
    for k, (x, leaf) in enumerate(zip(inputs, leaves)):
        picks = torch.randperm(x.numel(), generator=gen)[:n_entries].tolist()

        def loss_at(xk, k=k):
            return loss_of(optim.solve(build(*inputs[:k], xk, *inputs[k + 1:]), config=cfg))

        with torch.no_grad():
            fds = central_difference(loss_at, x, rel_step * x.abs().clamp(min=1.0), indices=picks)
        for i, fd in zip(picks, fds.tolist()):
            an = float(leaf.grad.reshape(-1)[i])
            assert abs(an - fd) <= rtol * max(abs(fd), 1e-4), f"entry {i}: implicit {an} vs fd {fd}"


def test_implicit_gradients_linear_problem(gen):
    _, p, _, tp, _, _, p_pose = _rig(gen, n_pose=20)
    c = torch.randn(*p.shape, generator=gen, dtype=torch.float64)
    w0 = torch.rand(20, generator=gen, dtype=torch.float64) + 0.5

    def build(pm, w):
        pos = optim.RnKnots(p, 0, DT_NS)
        build.pos = pos
        return optim.Problem([optim.PositionCost(tp, pm, pos, weight=w),
                              optim.KnotRegularization(pos, 1e-2)])

    def loss_of(sol):
        return (sol[build.pos] * c).sum()

    _fd_check(build, [p_pose, w0], loss_of, TIGHT, 4, gen, "gauss_newton")


@pytest.mark.slow
def test_implicit_gradients_nonlinear_rotation_fit(gen):
    q, _, t, tp, gyro, r_pose, _ = _rig(gen)
    c = torch.randn(q.shape[0], 4, generator=gen, dtype=torch.float64)
    cb = torch.randn(3, generator=gen, dtype=torch.float64)

    def build(g, w_rot):
        so3 = optim.SO3Knots(q, 0, DT_NS)
        bias = optim.VectorVar(torch.zeros(3, dtype=torch.float64))
        build.vars = (so3, bias)
        return optim.Problem([optim.GyroCost(t, g, so3, weight=20.0, bias=bias),
                              optim.SO3Cost(tp, r_pose, so3, weight=w_rot)])

    def loss_of(sol):
        so3, bias = build.vars
        return (sol[so3] * c).sum() + (sol[bias] * cb).sum()

    _fd_check(build, [gyro, torch.tensor(30.0, dtype=torch.float64)], loss_of, TIGHT, 3, gen, "exact")
