"""Known optima: linear least squares, a small spline fit (vs scipy.optimize.least_squares), Huber, errors."""
import math

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares

from ekalibr_torch import optim
from ekalibr_torch.errors import InvalidValueError
from ekalibr_torch.lie import so3_exp

from optim_helpers import DT_NS, random_knots, sample_times


def _linear_cost(a, b, x, name="lin", loss=None):
    return optim.AutoDiffCost(lambda xv, A, B: (A @ xv - B)[:, None], [x], {"A": a, "B": b}, loss=loss, name=name)


@pytest.mark.parametrize("strategy", ["dogleg", "levenberg_marquardt"])
def test_linear_least_squares(strategy, gen):
    a = torch.randn(30, 5, generator=gen, dtype=torch.float64)
    b = torch.randn(30, generator=gen, dtype=torch.float64)
    x = optim.VectorVar(torch.zeros(5, dtype=torch.float64))
    cfg = optim.SolverConfig(strategy=strategy, function_tolerance=1e-14, parameter_tolerance=1e-14)
    sol = optim.solve(optim.Problem([_linear_cost(a, b, x)]), config=cfg)
    ref = torch.linalg.lstsq(a, b[:, None]).solution[:, 0]
    # LM stops once cost differences are round-off (~1e-16 relative), a few 1e-9 short of the optimum
    torch.testing.assert_close(sol[x], ref, atol=1e-12 if strategy == "dogleg" else 1e-7, rtol=0)
    assert sol.summary.success and sol.summary.iterations <= (3 if strategy == "dogleg" else 12)
    assert sol.summary.cost_history[0] == sol.summary.initial_cost
    assert len(sol.summary.iteration_times) == sol.summary.iterations


@torch.no_grad()
def _small_fit_problem(gen):
    n = 8
    q_true, p_true = random_knots(n, gen, rot_scale=0.5)
    spl_r = optim.SO3Knots(q_true, 0, DT_NS).to_spline(q_true)
    spl_p = optim.RnKnots(p_true, 0, DT_NS).to_spline(p_true)
    t = sample_times(n, 40, gen)
    ev = spl_r.evaluate(t, derivatives=1)
    acc = spl_p.evaluate(t, derivative=2)
    g = torch.tensor([0.0, 0.0, -9.81], dtype=torch.float64)
    f = torch.einsum("nji,nj->ni", ev.R, acc - g)
    noise = lambda s: torch.randn(40, 3, generator=gen, dtype=torch.float64) * s
    tp = sample_times(n, 12, gen)
    rp = spl_r.rotation(tp) @ so3_exp(torch.randn(12, 3, generator=gen, dtype=torch.float64) * 0.01)
    pp = spl_p.evaluate(tp) + torch.randn(12, 3, generator=gen, dtype=torch.float64) * 0.01
    q0 = optim.SO3Knots(q_true, 0, DT_NS).retract(q_true, 0.1 * torch.randn(n * 3, generator=gen, dtype=torch.float64))
    so3 = optim.SO3Knots(q0, 0, DT_NS)
    pos = optim.RnKnots(p_true + 0.05 * torch.randn(n, 3, generator=gen, dtype=torch.float64), 0, DT_NS)
    bias = optim.VectorVar(torch.zeros(3, dtype=torch.float64), name="bg")
    costs = [optim.GyroCost(t, ev.omega_b + noise(0.01), so3, weight=10.0, bias=bias),
             optim.AccelCost(t, f + noise(0.05), so3, pos, gravity=g, weight=5.0),
             optim.SO3Cost(tp, rp, so3, weight=20.0),
             optim.PositionCost(tp, pp, pos, weight=30.0)]
    return optim.Problem(costs)


@pytest.mark.slow
def test_small_spline_fit_matches_scipy(gen):
    problem = _small_fit_problem(gen)
    sol = optim.solve(problem, config=optim.SolverConfig(function_tolerance=1e-12, parameter_tolerance=1e-12))
    assert sol.summary.success
    # scipy on the same residuals, parameterised by the tangent at the initial point
    x0 = problem.initial_values()

    def fun(d):
        v = problem.retract(x0, torch.as_tensor(d))
        return torch.cat([c.residual(v).reshape(-1) for c in problem.costs]).numpy()

    ref = least_squares(fun, np.zeros(problem.num_parameters), method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    ref_cost = 0.5 * float(np.sum(ref.fun ** 2))
    assert abs(sol.summary.final_cost - ref_cost) <= 1e-9 * ref_cost
    v_ref = problem.retract(x0, torch.as_tensor(ref.x))
    for var in problem.knot_vars + problem.border_vars:
        torch.testing.assert_close(sol[var], v_ref[var], atol=1e-7, rtol=0)


def test_huber_weights_and_robust_optimum(gen):
    loss = optim.HuberLoss(1.5)
    s = torch.tensor([0.0, 1.0, 2.25, 9.0], dtype=torch.float64)
    rho, drho = loss.rho(s)
    torch.testing.assert_close(rho, torch.tensor([0.0, 1.0, 2.25, 2 * 1.5 * 3 - 2.25], dtype=torch.float64))
    torch.testing.assert_close(drho, torch.tensor([1.0, 1.0, 1.0, 0.5], dtype=torch.float64))
    _, w = optim.irls_weights(loss, torch.tensor([[3.0, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(w, torch.tensor([0.5 ** 0.5], dtype=torch.float64))
    # line fit with outliers vs scipy's huber loss (same rho with f_scale = delta)
    tt = torch.linspace(0, 1, 40, dtype=torch.float64)
    y = 2.0 * tt + 0.5 + 0.05 * torch.randn(40, generator=gen, dtype=torch.float64)
    y[::7] += 3.0
    a = torch.stack([tt, torch.ones_like(tt)], -1)
    x = optim.VectorVar(torch.zeros(2, dtype=torch.float64))
    sol = optim.solve(optim.Problem([_linear_cost(a * 10, y * 10, x, loss=loss)]),
                      config=optim.SolverConfig(function_tolerance=1e-14, parameter_tolerance=1e-14))
    ref = least_squares(lambda z: (a.numpy() @ z - y.numpy()) * 10, np.zeros(2), loss="huber", f_scale=1.5,
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(sol[x].numpy(), ref.x, atol=1e-8)
    for name, l in (("cauchy", optim.CauchyLoss(2.0)),):
        r2, d2 = l.rho(s)
        torch.testing.assert_close(d2, 1.0 / (1.0 + s / 4.0))


def test_non_finite_measurements_name_the_group(gen):
    q, _ = random_knots(8, gen)
    so3 = optim.SO3Knots(q, 0, DT_NS)
    t = sample_times(8, 10, gen)
    meas = torch.zeros(10, 3, dtype=torch.float64)
    meas[3, 1] = float("nan")
    problem = optim.Problem([optim.GyroCost(t, meas, so3, name="gyro_imu0")])
    with pytest.raises(InvalidValueError, match="gyro_imu0"):
        optim.solve(problem)


def test_divergence_is_reported_not_raised():
    x0 = torch.zeros(1, dtype=torch.float64)
    # finite only exactly at the start point: every trial step is NaN
    def fn(x):
        return ((x - 2.0) * torch.where(x == 0, torch.ones_like(x), torch.full_like(x, float("nan"))))[:, None]

    x = optim.VectorVar(x0)
    sol = optim.solve(optim.Problem([optim.AutoDiffCost(fn, [x])]))
    assert not sol.summary.success
    assert sol.summary.termination in ("invalid_steps", "trust_region_collapsed")
    assert math.isfinite(sol.summary.final_cost)
    torch.testing.assert_close(sol[x], x0)
    sol = optim.solve(optim.Problem([optim.AutoDiffCost(lambda x: (torch.exp(x) - 5.0)[:, None], [x])]),
                      config=optim.SolverConfig(max_iterations=1))
    assert sol.summary.termination == "max_iterations" and not sol.summary.success


def test_time_offset_recovered_within_bounds(gen):
    """A gyro fit with an unknown time offset recovers it (exact knot windows follow the offset)."""
    n = 14
    q, _ = random_knots(n, gen, rot_scale=0.8)
    ref = optim.SO3Knots(q, 0, DT_NS)
    spl = ref.to_spline(q)
    t = torch.linspace(0.05, 0.95, 200, dtype=torch.float64)
    true_dt = 0.012
    gyro = spl.evaluate(t + true_dt).omega_b.detach()
    so3 = optim.SO3Knots(q, 0, DT_NS, fixed=True)
    dt = optim.TimeOffsetVar(0.0, padding=0.03)
    sol = optim.solve(optim.Problem([optim.GyroCost(t, gyro, so3, weight=100.0, time_offset=dt)]))
    assert abs(float(sol[dt]) - true_dt) < 1e-8
    # box bound: a tight box stops at the bound
    dt2 = optim.TimeOffsetVar(0.0, padding=0.005)
    sol = optim.solve(optim.Problem([optim.GyroCost(t, gyro, so3, weight=100.0, time_offset=dt2)]))
    assert abs(float(sol[dt2]) - 0.005) < 1e-12
