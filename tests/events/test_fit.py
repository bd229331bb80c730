"""Batched time-varying circle and ellipse fits against exact synthetic samples (pipeline.md §2.7-2.8)."""
import numpy as np
import torch

from ekalibr_torch.events import fit_circles, fit_ellipses
from ekalibr_torch.events._fit import (_circle_fn, _ellipse_fn, _ellipse_radial_fn, _fit_circles_torch, _fit_ellipses_torch,
                                      pad_groups)


def _moving_circles(rng, B, n=120, noise=0.05, outliers=0.05, aspect=1.0, theta=0.0):
    c0 = rng.uniform(50, 250, (B, 2))
    v = rng.uniform(-300, 300, (B, 2))
    r = rng.uniform(4, 12, B)
    t = rng.uniform(-0.02, 0.0, (B, n))
    ang = rng.uniform(0, 2 * np.pi, (B, n))
    ex = r[:, None] * np.cos(ang)
    ey = r[:, None] * aspect * np.sin(ang)
    c, s = np.cos(theta), np.sin(theta)
    x = c0[:, 0:1] + v[:, 0:1] * t + c * ex - s * ey + rng.normal(0, noise, (B, n))
    y = c0[:, 1:2] + v[:, 1:2] * t + s * ex + c * ey + rng.normal(0, noise, (B, n))
    out = rng.random((B, n)) < outliers
    x[out] += rng.uniform(-8, 8, out.sum())
    y[out] += rng.uniform(-8, 8, out.sum())
    return c0, v, r, x, y, t


def test_circle_fit_recovers_centre_velocity_radius():
    rng = np.random.default_rng(0)
    B = 64
    c0, v, r, x, y, t = _moving_circles(rng, B)
    mask = np.ones_like(x, bool)
    mask[:, 100:] = rng.random((B, 20)) < 0.5  # ragged sizes
    init = c0 + rng.normal(0, 1.5, c0.shape)
    p = fit_circles(x, y, t, mask, init, r * 0.8)
    assert np.abs(p[:, 0:2] - c0).max() < 0.15
    assert np.sqrt(((p[:, 0:2] - c0) ** 2).sum(1).mean()) < 0.05
    assert np.abs(p[:, 3:5] - v).max() < 15.0
    r_fit = (p[:, 2] + p[:, 5] * -0.01) ** 2
    assert np.abs(r_fit - r).max() < 0.08


def test_ellipse_fit_recovers_centre_and_shape():
    rng = np.random.default_rng(1)
    B = 16
    c0, v, r, x, y, t = _moving_circles(rng, B, aspect=0.7, theta=0.5, outliers=0.0)
    mask = np.ones_like(x, bool)
    circ = fit_circles(x, y, t, mask, c0, r)
    p = fit_ellipses(x, y, t, mask, circ)
    assert np.abs(p[:, 0:2] - c0).max() < 0.05
    assert np.abs(p[:, 4:6] - v).max() < 10.0
    ax = np.sort(np.stack([p[:, 2] ** 2, p[:, 3] ** 2], 1), 1)
    np.testing.assert_allclose(ax[:, 0], 0.7 * r, atol=0.1)
    np.testing.assert_allclose(ax[:, 1], r, atol=0.1)


def test_analytic_jacobians_match_autograd():
    rng = np.random.default_rng(2)
    X, Y, T = (torch.as_tensor(rng.normal(0, 5, (3, 7)) + 10) for _ in range(3))
    T = T * 0.01
    for fn, P in ((_circle_fn, 6), (_ellipse_fn, 9)):
        p = torch.as_tensor(rng.normal(0, 1, (3, P))) + torch.tensor([10.0, 10.0, 2.0, 2.0] + [0.1] * (P - 4))[:P]
        _, J = fn(p, X, Y, T)
        for b in range(1):
            Jb = torch.autograd.functional.jacobian(lambda q: fn(q[None], X[b:b + 1], Y[b:b + 1], T[b:b + 1],
                                                                 jacobian=False)[0][0], p[b])
            torch.testing.assert_close(J[b].T, Jb, rtol=1e-9, atol=1e-9)  # J is (B, P, N)


def test_radial_jacobian_matches_autograd():
    rng = np.random.default_rng(3)
    B, N = 3, 9
    ang = rng.uniform(0, 2 * np.pi, (B, N))
    X = torch.as_tensor(10 + 5 * np.cos(ang) + rng.normal(0, 0.3, (B, N)))
    Y = torch.as_tensor(10 + 4 * np.sin(ang) + rng.normal(0, 0.3, (B, N)))
    T = torch.as_tensor(rng.uniform(-1, 0, (B, N)))
    S = torch.as_tensor(np.sign(rng.normal(size=(B, N))))
    E = torch.full((B, 1), 0.2, dtype=torch.float64)
    K = torch.full((B, 1), 1 / 400.0, dtype=torch.float64)
    for P in (8, 9):  # e fixed, e free
        p = torch.as_tensor(rng.normal(0, 0.05, (B, P))) + torch.tensor([10.0, 10.0, 0.1, 0.1, 16.0, 0.5, 25.0, 0.05,
                                                                         0.1][:P])
        _, J = _ellipse_radial_fn(p, X, Y, T, S, E, K)
        for b in range(B):
            Jb = torch.autograd.functional.jacobian(
                lambda q: _ellipse_radial_fn(q[None], X[b:b + 1], Y[b:b + 1], T[b:b + 1], S[b:b + 1], E[b:b + 1],
                                             K[b:b + 1], jacobian=False)[0][0], p[b])
            torch.testing.assert_close(J[b].T, Jb, rtol=1e-8, atol=1e-9)  # J is (B, P, N)


def test_radial_ellipse_with_edge_offset():
    """Leading-edge samples on r + e, trailing ones on r - e: the centre is recovered and e estimated."""
    rng = np.random.default_rng(4)
    B, n, e_true = 32, 128, 0.25
    c0 = rng.uniform(50, 250, (B, 2))
    v = rng.uniform(-300, 300, (B, 2))
    r = rng.uniform(5, 10, B)
    t = rng.uniform(-0.02, 0.0, (B, n))
    ang = rng.uniform(0, 2 * np.pi, (B, n))
    u = np.stack([np.cos(ang), np.sin(ang)], -1)
    side = np.where((u * v[:, None]).sum(-1) > 0, 1.0, -1.0)  # leading half: ahead of the motion
    rad = r[:, None] + side * e_true + rng.normal(0, 0.03, (B, n))
    x = c0[:, 0:1] + v[:, 0:1] * t + rad * u[..., 0]
    y = c0[:, 1:2] + v[:, 1:2] * t + rad * u[..., 1]
    mask = np.ones_like(x, bool)
    circ = fit_circles(x, y, t, mask, c0 + rng.normal(0, 0.5, c0.shape), r)
    # one circle through both edges is displaced along the motion by ~ 4 e / pi
    vdir = v / np.linalg.norm(v, axis=1, keepdims=True)
    assert np.median(((circ[:, 0:2] - c0) * vdir).sum(1)) > 0.2
    free = fit_ellipses(x, y, t, mask, circ, 0.1, 20, side=side, edge_offset=None)
    assert abs(np.median(free[:, 9]) - e_true) < 0.03
    fixed = fit_ellipses(x, y, t, mask, circ, 0.1, 20, side=side, edge_offset=e_true)
    assert np.abs(fixed[:, 0:2] - c0).max() < 0.05
    assert np.abs(fixed[:, 4:6] - v).max() < 10.0
    np.testing.assert_allclose(np.sqrt(fixed[:, 2] ** 2 * fixed[:, 3] ** 2), r, atol=0.05)
    # eKalibr's algebraic residual keeps the displacement
    alg = fit_ellipses(x, y, t, mask, circ, 2.0, 50, model="algebraic")
    assert np.median(((alg[:, 0:2] - c0) * vdir).sum(1)) > 0.2


def test_pad_groups_layout():
    g = np.array([0, 0, 2, 2, 2])
    mask, (a,) = pad_groups(g, 3, np.arange(5.0))
    np.testing.assert_array_equal(mask, [[1, 1, 0], [0, 0, 0], [1, 1, 1]])
    np.testing.assert_array_equal(a[2], [2, 3, 4])


def test_batched_fits_equal_one_problem_at_a_time():
    """(Batched torch solver) Problems converge after different numbers of LM iterations: freezing the converged
    ones and compacting the working set must leave every problem's result as if it had been fitted alone."""
    rng = np.random.default_rng(5)
    B = 24
    c0, v, r, x, y, t = _moving_circles(rng, B, n=64, outliers=0.1)
    mask = np.ones_like(x, bool)
    init = c0 + rng.normal(0, rng.uniform(0.1, 3.0, (B, 1)), c0.shape)  # spread of iteration counts
    batch = _fit_circles_torch(x, y, t, mask, init, r * 0.8)
    alone = np.concatenate([_fit_circles_torch(x[b:b + 1], y[b:b + 1], t[b:b + 1], mask[b:b + 1], init[b:b + 1],
                                        r[b:b + 1] * 0.8) for b in range(B)])
    np.testing.assert_allclose(batch, alone, rtol=0, atol=1e-9)
    side = np.where(rng.random(x.shape) < 0.5, 1.0, -1.0)
    ell = _fit_ellipses_torch(x, y, t, mask, batch, side=side, edge_offset=None)
    ell_alone = np.concatenate([_fit_ellipses_torch(x[b:b + 1], y[b:b + 1], t[b:b + 1], mask[b:b + 1], batch[b:b + 1],
                                             side=side[b:b + 1], edge_offset=None) for b in range(B)])
    np.testing.assert_allclose(ell, ell_alone, rtol=0, atol=1e-9)
