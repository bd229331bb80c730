"""The compiled per-problem fits (events._fit_kernels) against the batched torch solver and scipy."""
import numpy as np
import pytest
import torch
from scipy.optimize import least_squares

from ekalibr_torch.events import _fit as F
from ekalibr_torch.events import _fit_kernels as K


def _samples(rng, B, n=48, e=0.0):
    """Moving circles (slightly elliptic) with noise and outliers; ragged: problem b keeps its first n_b samples."""
    c0 = rng.uniform(50, 250, (B, 2))
    v = rng.uniform(-300, 300, (B, 2))
    r = rng.uniform(4, 12, B)
    t = np.sort(rng.uniform(-0.02, 0.0, (B, n)), 1)
    ang = rng.uniform(0, 2 * np.pi, (B, n))
    u = np.stack([np.cos(ang), 0.9 * np.sin(ang)], -1)
    side = np.where((u * v[:, None]).sum(-1) > 0, 1.0, -1.0)
    rad = r[:, None] + side * e
    x = c0[:, 0:1] + v[:, 0:1] * t + rad * u[..., 0] + rng.normal(0, 0.05, (B, n))
    y = c0[:, 1:2] + v[:, 1:2] * t + rad * u[..., 1] + rng.normal(0, 0.05, (B, n))
    out = rng.random((B, n)) < 0.08
    x[out] += rng.uniform(-6, 6, out.sum())
    mask = np.arange(n)[None, :] < rng.integers(8, n + 1, B)[:, None]
    return c0, v, r, x, y, t, side, mask


def test_residuals_and_jacobians_equal_the_torch_functions():
    rng = np.random.default_rng(0)
    n = 11
    x, y = rng.normal(10, 5, n), rng.normal(10, 5, n)
    t = rng.uniform(-2, 0, n)
    side = np.sign(rng.normal(size=n))
    X, Y, T, S = (torch.as_tensor(a)[None] for a in (x, y, t, side))
    for model, P in ((K.CIRCLE, 6), (K.RADIAL, 8), (K.RADIAL, 9)):
        p = rng.normal(0, 0.05, P) + np.array([10.0, 10.0, 0.1, 0.1, 1.0, 0.1, 1.2, 0.05, 0.2])[:P]
        if model == K.CIRCLE:
            p[2] = 2.0
            ref_r, ref_J = F._circle_fn(torch.as_tensor(p)[None], X, Y, T)
        else:
            ref_r, ref_J = F._ellipse_radial_fn(torch.as_tensor(p)[None], X, Y, T, S, torch.full((1, 1), 0.3, dtype=torch.float64),
                                                torch.full((1, 1), 0.04, dtype=torch.float64))
        r, J = np.empty(n), np.empty((P, n))
        K._residuals_jacobian(model, p, x, y, t, side, 0.3, 0.04, n, r, J)
        np.testing.assert_allclose(r, ref_r[0].numpy(), rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(J, ref_J[0].numpy(), rtol=1e-13, atol=1e-12)


def test_solve_equals_numpy():
    rng = np.random.default_rng(1)
    for P in (3, 6, 9):
        A = rng.normal(size=(P, P))
        b = rng.normal(size=P)
        out = np.empty(P)
        K._solve(A.copy(), b.copy(), out)
        np.testing.assert_allclose(out, np.linalg.solve(A, b), rtol=1e-10)


@pytest.mark.parametrize("threads", [1, 2])
def test_kernels_equal_the_torch_solver(threads):
    """Same cost, weights, damping and stopping rules: the same iterates up to rounding (the sums are ordered
    differently), on ragged problems of 8-48 samples with outliers."""
    rng = np.random.default_rng(2)
    B = 40
    c0, v, r, x, y, t, side, mask = _samples(rng, B, e=0.25)
    init = c0 + rng.normal(0, 1.0, c0.shape)
    ref = F._fit_circles_torch(x, y, t, mask, init, r * 0.8)
    start, (xs, ys, ts, ss) = F._ragged_from_mask(mask, x, y, t, side)
    circ = F.fit_circles_grouped(start, xs, ys, ts, init, r * 0.8, threads=threads)
    np.testing.assert_allclose(circ, ref, rtol=1e-9, atol=1e-7)  # velocities are px/s: 1e-7 is 1e-9 px per 10 ms
    for kw in (dict(side=side, edge_offset=None, grazing_px=1.5), dict(side=side, edge_offset=0.25),
               dict(edge_offset=0.0)):
        ref_e = F._fit_ellipses_torch(x, y, t, mask, ref, 0.1, 10, **kw)
        kw_g = dict(kw, side=ss) if "side" in kw else kw
        ell = F.fit_ellipses_grouped(start, xs, ys, ts, ref, 0.1, 10, threads=threads, **kw_g)
        np.testing.assert_allclose(ell, ref_e, rtol=1e-9, atol=1e-7)
    # the padded public functions route to the kernels on the CPU
    np.testing.assert_array_equal(F.fit_circles(x, y, t, mask, init, r * 0.8), F.fit_circles_grouped(
        start, xs, ys, ts, init, r * 0.8))


def test_circle_kernel_reaches_the_scipy_huber_minimum():
    """An independent solver of the same robust problem (scipy's Huber loss has the same minimiser as Ceres')."""
    rng = np.random.default_rng(3)
    c0, v, r, x, y, t, side, mask = _samples(rng, 6, n=64)
    mask[:] = True
    thd = 2.0
    start, (xs, ys, ts) = F._ragged_from_mask(mask, x, y, t)
    got = F.fit_circles_grouped(start, xs, ys, ts, c0 + 0.5, r, thd, 100)
    for b in range(6):
        T = t[b] / F.TIME_SCALE_S

        def res(p):
            m = p[2] + p[5] * T
            return (x[b] - p[0] - p[3] * T) ** 2 + (y[b] - p[1] - p[4] * T) ** 2 - m ** 4

        p0 = np.array([*(c0[b] + 0.5), np.sqrt(r[b]), 0, 0, 0])
        sol = least_squares(res, p0, loss="huber", f_scale=thd ** 2, xtol=1e-14, ftol=1e-14, gtol=1e-14)
        mine = np.concatenate([got[b, 0:3], got[b, 3:6] * F.TIME_SCALE_S])

        def huber_cost(p):
            a, ar = thd ** 2, np.abs(res(p))
            return np.where(ar <= a, ar ** 2, 2 * a * ar - a * a).sum()

        # the LM stops at steps of 1e-3 px or a relative cost decrease of 1e-6: that far from the minimum
        assert huber_cost(sol.x) <= huber_cost(mine) <= huber_cost(sol.x) * (1 + 1e-5)
        np.testing.assert_allclose(mine[0:2], sol.x[0:2], atol=1e-2)


def test_empty_and_degenerate_problems_do_not_crash():
    start = np.array([0, 0, 3], np.int64)  # an empty problem, then three samples (fewer than parameters)
    x = np.array([1.0, 2.0, 3.0])
    circ = F.fit_circles_grouped(start, x, x, -x * 1e-3, np.zeros((2, 2)), np.ones(2))
    ref = F._fit_circles_torch(np.array([[0.0, 0, 0], [1, 2, 3]]), np.array([[0.0, 0, 0], [1, 2, 3]]),
                               np.array([[0.0, 0, 0], [-1e-3, -2e-3, -3e-3]]), np.array([[0, 0, 0], [1, 1, 1]], bool),
                               np.zeros((2, 2)), np.ones(2))
    np.testing.assert_array_equal(circ[0], ref[0])  # no sample: the initial circle, as the torch solver
    assert np.isfinite(circ[1]).all()  # underdetermined: the two solvers' rounding differs, both stay finite
    np.testing.assert_allclose(circ[1, 0:2], ref[1, 0:2], atol=1e-5)
    assert F.fit_ellipses_grouped(np.zeros(1, np.int64), x[:0], x[:0], x[:0], np.zeros((0, 6))).shape == (0, 10)


def test_grouped_torch_path_in_chunks_equals_kernels(monkeypatch):
    """The path a torch device takes (padded chunks sorted by size) gives the kernels' rows, in input order."""
    rng = np.random.default_rng(5)
    c0, v, r, x, y, t, side, mask = _samples(rng, 30, e=0.25)
    start, (xs, ys, ts, ss) = F._ragged_from_mask(mask, x, y, t, side)
    circ = F.fit_circles_grouped(start, xs, ys, ts, c0, r)
    ell = F.fit_ellipses_grouped(start, xs, ys, ts, circ, 0.1, 10, side=ss, edge_offset=None)
    monkeypatch.setattr(F, "_on_cpu", lambda device: False)
    circ_t = F.fit_circles_grouped(start, xs, ys, ts, c0, r, chunk=7)
    ell_t = F.fit_ellipses_grouped(start, xs, ys, ts, circ, 0.1, 10, side=ss, edge_offset=None, chunk=7)
    np.testing.assert_allclose(circ_t, circ, rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(ell_t, ell, rtol=1e-9, atol=1e-7)
