"""Analytic SO(3) spline Jacobians (right knot perturbations) vs forward-mode autodiff of the spline."""
import pytest
import torch
from torch.func import jacfwd, vmap

from ekalibr_torch.lie import quat_exp, quat_multiply, so3_log
from ekalibr_torch.spline import SO3Spline, rn_local_weights, so3_local_evaluate, so3_local_jacobians


def _autodiff_blocks(q, u, dt):
    k = q.shape[1]

    def f(delta, qn, un):
        qp = quat_multiply(qn, quat_exp(delta.reshape(k, 3)))
        rp, wp, ap = so3_local_evaluate(qp[None], un[None], dt, 2)
        rn, _, _ = so3_local_evaluate(qn[None], un[None], dt, 0)
        return torch.cat([so3_log(rn[0].T @ rp[0]), wp[0], ap[0]])

    zero = torch.zeros(3 * k, dtype=torch.float64)
    return vmap(jacfwd(f), in_dims=(None, 0, 0))(zero, q, u)


@pytest.mark.parametrize("order", [3, 4, 5])
@pytest.mark.parametrize("scale", [0.7, 1e-9, 0.0])
def test_so3_jacobians_match_autodiff(order, scale, gen):
    n = 6
    q = quat_exp(torch.randn(n, order, 3, generator=gen, dtype=torch.float64) * scale)
    u = torch.rand(n, generator=gen, dtype=torch.float64)
    dt = 0.05
    ev = so3_local_jacobians(q, u, dt, derivatives=2)
    r, w, a = so3_local_evaluate(q, u, dt, 2)
    torch.testing.assert_close(ev.R, r, atol=1e-13, rtol=0)
    torch.testing.assert_close(ev.omega, w, atol=1e-11, rtol=0)
    torch.testing.assert_close(ev.alpha, a, atol=1e-9, rtol=0)
    ref = _autodiff_blocks(q, u, dt)  # (n, 9, 3k)

    def flat(j):
        return j.permute(0, 2, 1, 3).reshape(n, 3, 3 * order)

    torch.testing.assert_close(flat(ev.J_R), ref[:, 0:3], atol=1e-11, rtol=1e-10)
    torch.testing.assert_close(flat(ev.J_omega), ref[:, 3:6], atol=1e-9, rtol=1e-10)
    torch.testing.assert_close(flat(ev.J_alpha), ref[:, 6:9], atol=1e-7, rtol=1e-10)


def test_local_evaluation_matches_spline_module(gen):
    q = quat_exp(torch.randn(12, 3, generator=gen, dtype=torch.float64) * 0.8)
    spl = SO3Spline(q, 0, 50_000_000)
    t = torch.rand(40, generator=gen, dtype=torch.float64) * 0.45
    ev = spl.evaluate(t, derivatives=2)
    s, u = spl.segment(t)
    ql = q[s[:, None] + torch.arange(4)]
    loc = so3_local_jacobians(ql, u, 0.05, derivatives=2, jacobians=False)
    torch.testing.assert_close(loc.R, ev.R, atol=1e-12, rtol=0)
    torch.testing.assert_close(loc.omega, ev.omega_b, atol=1e-10, rtol=0)
    torch.testing.assert_close(loc.alpha, ev.alpha_b, atol=1e-8, rtol=0)
    assert loc.J_R is None


def test_rn_weights_derivatives_are_the_time_derivatives_of_the_weights(gen):
    """Partition of unity, each derivative the central difference (in t = u dt) of the one below, zero at order."""
    dt, h = 0.05, 1e-5
    u = 0.1 + 0.8 * torch.rand(20, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(rn_local_weights(u, 4, dt, 0).sum(-1), torch.ones_like(u), atol=1e-14, rtol=0)
    for d in range(1, 4):
        fd = (rn_local_weights(u + h, 4, dt, d - 1) - rn_local_weights(u - h, 4, dt, d - 1)) / (2 * h * dt)
        torch.testing.assert_close(rn_local_weights(u, 4, dt, d), fd, atol=1e-6 * dt ** -d, rtol=1e-6)
    assert rn_local_weights(u, 4, dt, 4).abs().max() == 0


@pytest.mark.parametrize("order", [4, 6])
def test_alpha_rate_matches_forward_mode_and_central_differences(order, gen):
    """d alpha_b / dt of the analytic recursion vs jvp in u and vs central differences of alpha_b(t)."""
    from torch.func import jvp

    from ekalibr_torch.spline.jacobians import so3_alpha_rate_soa, so3_local_soa

    n, dt = 40, 0.05
    q = quat_exp(torch.randn(n, order, 3, generator=gen, dtype=torch.float64) * 0.6).permute(2, 1, 0).contiguous()
    u = 0.05 + 0.9 * torch.rand(n, generator=gen, dtype=torch.float64)
    alpha = lambda uu: so3_local_soa(q, uu, dt, 2, jacobians=False)[2]  # noqa: E731
    got = so3_alpha_rate_soa(q, u, dt)
    _, ref = jvp(alpha, (u,), (torch.full_like(u, 1.0 / dt),))
    torch.testing.assert_close(got, ref, atol=1e-9, rtol=1e-10)
    h = 1e-5
    fd = (alpha(u + h) - alpha(u - h)) / (2 * h * dt)
    torch.testing.assert_close(got, fd, atol=1e-4 * float(got.abs().max()), rtol=1e-5)
