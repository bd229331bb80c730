"""The batch sandwich covariance against independent references: the dense knot elimination, and the exact
covariance of the linearised estimate under a known AR(1) noise covariance (where the inverse Hessian is
several times too small)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ekalibr_torch.errors import ConfigError
from ekalibr_torch.optim import PositionCost, Problem, RnKnots, SolverConfig, TimeOffsetVar, batch_covariance, solve
from ekalibr_torch.optim._sandwich import bartlett_meat

RATE, DUR, KNOT_DT = 100.0, 20.0, 0.1


def _motion(t):
    return np.stack([0.3 * np.sin(2.1 * t) + 0.1 * np.sin(5.3 * t), 0.2 * np.cos(1.7 * t + 0.3),
                     0.25 * np.sin(3.1 * t + 1.0)], axis=1)


def _ar1(rng, n, rho, sigma):
    e = np.empty((n, 3))
    e[0] = sigma * rng.normal(size=3)
    a = np.sqrt(1 - rho ** 2) * sigma
    for i in range(1, n):
        e[i] = rho * e[i - 1] + a * rng.normal(size=3)
    return e


def _problem(rho: float, seed: int = 0, sigma: float = 0.01, dt_true: float = 0.02):
    """A spline p(t) seen directly (cost A) and through an unknown time offset (cost B), AR(1) noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, DUR, 1.0 / RATE)
    t_ns = torch.as_tensor((t * 1e9).round().astype(np.int64))
    knots = RnKnots(torch.zeros(int(DUR / KNOT_DT) + 3, 3, dtype=torch.float64), 0, int(KNOT_DT * 1e9), 4, name="p")
    # initialise the knots near the motion (control points ~ values at the knot peaks)
    tk = (np.arange(knots.num_knots) - 1) * KNOT_DT
    knots = RnKnots(torch.as_tensor(_motion(tk)), 0, int(KNOT_DT * 1e9), 4, name="p")
    off = TimeOffsetVar(0.0, padding=0.1, name="dt_test")
    pa = _motion(t) + _ar1(rng, t.size, rho, sigma)
    pb = _motion(t + dt_true) + _ar1(rng, t.size, rho, sigma)
    ca = PositionCost(t_ns, torch.as_tensor(pa), knots, weight=1.0 / sigma, name="a")
    cb = PositionCost(t_ns, torch.as_tensor(pb), knots, weight=1.0 / sigma, time_offset=off, name="b")
    prob = Problem([ca, cb])
    sol = solve(prob, config=SolverConfig(strategy="levenberg_marquardt", max_iterations=30))
    return sol, off


def _reduced_dense(sol):
    """Dense reference: r (M,), reduced border Jacobian Jr (M, nb) = J_b - J_k (J_k^T J_k)^-1 J_k^T J_b."""
    prob = sol.problem
    r, J = prob.dense_jacobian(sol.values)
    r, J = r.numpy(), J.numpy()
    Jk, Jb = J[:, :prob.nk], J[:, prob.nk:]
    Jr = Jb - Jk @ np.linalg.solve(Jk.T @ Jk, Jk.T @ Jb)
    return r, Jr


def test_scores_match_the_dense_knot_elimination():
    sol, off = _problem(rho=0.0)
    r, Jr = _reduced_dense(sol)
    S_inv = np.linalg.inv(Jr.T @ Jr)
    # per-residual scores binned like batch_covariance: residual rows are (cost, sample, axis)
    t = np.concatenate([c.t.numpy() * 1e-9 for c in sol.problem.costs for _ in range(1)])
    t_rows = np.repeat(t, 3)
    s = Jr * r[:, None]
    t_min = t.min()
    b = ((t_rows - t_min) / 0.1).astype(int)
    g = np.zeros((b.max() + 1, Jr.shape[1]))
    np.add.at(g, b, s)
    centres = t_min + (np.arange(g.shape[0]) + 0.5) * 0.1
    V = g.shape[0]
    omega = bartlett_meat(torch.as_tensor(g), torch.as_tensor(centres), 0.5).numpy() * V / (V - 1)
    expected = S_inv @ omega @ S_inv
    bc = batch_covariance(sol, "hac", 0.1, 0.5, floor=False)
    np.testing.assert_allclose(bc.hessian.matrix.numpy(), S_inv, rtol=1e-6)
    np.testing.assert_allclose(bc.reported.matrix.numpy(), expected, rtol=1e-5)
    assert bc.bandwidth_s == 0.5 and bc.n_bins == V


def _exact_std(sol, rho: float, sigma_w: float = 1.0) -> float:
    """std of the linearised estimate S^-1 Jr^T e for whitened AR(1) noise e (unit variance), per cost and axis."""
    r, Jr = _reduced_dense(sol)
    S_inv = np.linalg.inv(Jr.T @ Jr)
    a = np.sqrt(1 - rho ** 2)
    total = np.zeros((Jr.shape[1], Jr.shape[1]))
    o = 0
    for c in sol.problem.costs:
        n = c.num_residuals  # the offset cost drops a few samples at the ends (a contiguous AR(1) still)
        rows, o = Jr[o: o + 3 * n], o + 3 * n
        for ax in range(3):
            X = rows[ax::3]  # (n, nb) rows of one axis, in time order
            # L^T X for the AR(1) generator L (e = L w): backward recursion z_s = x_s + rho z_{s+1}
            z = np.zeros_like(X)
            acc = np.zeros(X.shape[1])
            for s_ in range(n - 1, -1, -1):
                acc = X[s_] + rho * acc
                z[s_] = acc * (1.0 if s_ == 0 else a)
            total += z.T @ z
    cov = S_inv @ total @ S_inv
    return float(np.sqrt(cov[0, 0]))


def test_hac_follows_correlated_noise_where_the_hessian_does_not():
    rho = 0.9  # per 10 ms sample: correlation time ~0.1 s
    sol, off = _problem(rho=rho, seed=1)
    exact = _exact_std(sol, rho)
    bc = batch_covariance(sol)
    hac = float(bc.reported.stddev(off)[0])
    hess = float(bc.hessian.stddev(off)[0])
    assert exact > 2.5 * hess  # the inverse Hessian understates it
    assert hac == pytest.approx(exact, rel=0.3)
    assert bc.differing(2.0) == {"dt_test": pytest.approx(hac / hess)}
    assert "differs from the inverse Hessian by more than 2x: dt_test" in bc.summary()


def test_white_noise_keeps_the_inverse_hessian():
    sol, off = _problem(rho=0.0, seed=2)
    bc = batch_covariance(sol)
    ratio = float(bc.reported.stddev(off)[0] / bc.hessian.stddev(off)[0])
    assert 1.0 <= ratio < 1.3
    plain = batch_covariance(sol, "hessian")
    assert plain.method == "hessian" and torch.equal(plain.reported.matrix, bc.hessian.matrix)
    with pytest.raises(ConfigError, match="method"):
        batch_covariance(sol, "bootstrap")
    with pytest.raises(ConfigError, match="bin_s"):
        batch_covariance(sol, "hac", 0.0)
