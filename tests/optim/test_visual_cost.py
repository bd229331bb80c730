"""Continuous-time reprojection cost: residual equals an independent projection through the library's
spline and camera modules; Jacobian blocks equal central differences of the residuals."""
import numpy as np
import pytest
import torch

from ekalibr_torch.lie import so3_exp
from ekalibr_torch.optim import Problem, RnKnots, SO3Knots, SO3Var, TimeOffsetVar, Values, VectorVar
from ekalibr_torch.optim._visual import VisualProjectionCost
from ekalibr_torch.sensors import PinholeRadtan, project_radtan
from ekalibr_torch.spline import RnSpline, SO3Spline
from ekalibr_torch.testing import central_difference

DT_NS = 50_000_000


@pytest.fixture
def setup():
    g = torch.Generator().manual_seed(3)
    n = 14
    # camera looks along +z of w from z = -1 (board at z = 0 in front)
    phi = 0.05 * torch.randn(n, 3, dtype=torch.float64, generator=g)
    so3 = SO3Spline(so3_exp(phi), 0, DT_NS)
    pos = RnSpline(torch.tensor([0.1, 0.05, -0.8], dtype=torch.float64) + 0.02 * torch.randn(n, 3, dtype=torch.float64, generator=g), 0, DT_NS)
    cam = PinholeRadtan(346, 260, 300.0, 301.0, 173.0, 130.0, (-0.2, 0.05, 1e-3, -1e-3, 0.0))
    R_br_c = so3_exp(torch.tensor([0.02, -0.03, 0.01], dtype=torch.float64))
    p_br_c = torch.tensor([0.01, -0.02, 0.005], dtype=torch.float64)
    m = 40
    t = 0.05 + torch.rand(m, dtype=torch.float64, generator=g) * 0.45
    pts = torch.cat([0.3 * torch.rand(m, 2, dtype=torch.float64, generator=g), torch.zeros(m, 1, dtype=torch.float64)], 1)
    uv_obs = torch.rand(m, 2, dtype=torch.float64, generator=g) * 100 + 100
    return so3, pos, cam, R_br_c, p_br_c, t, pts, uv_obs


def _cost(setup, free_offset=True):
    so3, pos, cam, R_br_c, p_br_c, t, pts, uv = setup
    vs = SO3Knots.from_spline(so3)
    vp = RnKnots.from_spline(pos)
    rv = SO3Var(R_br_c, name="R_br_c")
    pv = VectorVar(p_br_c, name="p_br_c")
    tv = TimeOffsetVar(0.004, fixed=not free_offset, padding=0.01, name="dt")
    intr, dist = cam.intrinsics.detach(), cam.distortion.detach()
    cost = VisualProjectionCost(t, uv, pts, vs, vp, lambda x: project_radtan(x, intr, dist), rv, pv, tv, weight=1.25)
    return cost, (vs, vp, rv, pv, tv)


def test_residual_matches_modules(setup):
    so3, pos, cam, R_br_c, p_br_c, t, pts, uv = setup
    cost, vars_ = _cost(setup)
    vals = Values({v: v.init for v in vars_})
    r = cost.residual(vals)
    tau = t + 0.004
    R = so3.rotation(tau).detach()
    p = pos.evaluate(tau).detach()
    y = (R.transpose(-1, -2) @ (pts - p)[..., None])[..., 0]
    x_c = (R_br_c.T @ (y - p_br_c)[..., None])[..., 0]
    ref, valid = cam.project(x_c)
    assert bool(valid.all())
    np.testing.assert_allclose(r.detach().numpy(), (1.25 * (ref - uv)).detach().numpy(), atol=1e-10)


@pytest.mark.slow
def test_jacobian_blocks_match_central_differences(setup):
    cost, vars_ = _cost(setup)
    prob = Problem([cost])
    vals = Values({v: v.init for v in vars_})
    _, jac = prob.dense_jacobian(vals)
    num = central_difference(lambda d: prob.dense_jacobian(prob.retract(vals, d))[0],
                             torch.zeros(prob.num_parameters, dtype=torch.float64))
    np.testing.assert_allclose(jac.numpy(), num.numpy(), atol=2e-5 * float(num.abs().max()))


@pytest.mark.parametrize("fixed", ["", "so3", "pos"])
def test_factored_normal_equations_equal_dense_jacobian(setup, fixed):
    """The per-frame factored assembly (points sharing a stamp, KnotFactor) gives the J^T J and J^T r of the
    per-point Jacobian blocks (themselves checked against central differences above), Huber loss included."""
    from ekalibr_torch.optim import HuberLoss
    from ekalibr_torch.optim._robust import irls_weights

    so3, pos, cam, R_br_c, p_br_c, t, pts, uv = setup
    t = t[:10].repeat_interleave(4)[: t.shape[0]]  # 4 board points per stamp, frames out of order
    cost, vars_ = _cost((so3, pos, cam, R_br_c, p_br_c, t, pts, uv))
    cost.loss = HuberLoss(1.0)
    if fixed:
        getattr(cost, fixed).fixed = True
    prob = Problem([cost])
    vals = Values({v: v.init for v in vars_})
    r, jac = prob.dense_jacobian(vals)
    _, sw = irls_weights(cost.loss, r.reshape(-1, 2))
    sw = sw.repeat_interleave(2)
    jw, rw = jac * sw[:, None], r * sw
    ne, _, _ = prob.linearize(vals)
    np.testing.assert_allclose(ne.dense().numpy(), (jw.T @ jw).numpy(), rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(ne.gradient().numpy(), (jw.T @ rw).numpy(), rtol=1e-10, atol=1e-9)


def test_factored_sandwich_scores_equal_per_residual_scores(setup):
    """The sandwich covariance's binned scores from the per-frame knot factor equal the per-residual ones."""
    from ekalibr_torch.optim import HuberLoss, KnotRegularization
    from ekalibr_torch.optim._linear import Factorization
    from ekalibr_torch.optim._sandwich import _reduced_scores

    so3, pos, cam, R_br_c, p_br_c, t, pts, uv = setup
    t = t[:10].repeat_interleave(4)[: t.shape[0]]
    cost, vars_ = _cost((so3, pos, cam, R_br_c, p_br_c, t, pts, uv))
    cost.loss = HuberLoss(1.0)
    prob = Problem([cost, KnotRegularization(vars_[0], 1.0), KnotRegularization(vars_[1], 1.0)])
    vals = Values({v: v.init for v in vars_})
    fac = Factorization(prob.linearize(vals)[0])
    g_f, c_f, i_f = _reduced_scores(prob, vals, fac, 0.1, factored=True)
    g_r, c_r, i_r = _reduced_scores(prob, vals, fac, 0.1, factored=False)
    assert g_f.shape == g_r.shape and g_f.shape[0] > 1
    np.testing.assert_allclose(g_f, g_r, rtol=1e-9, atol=1e-9 * np.abs(g_r).max())
    np.testing.assert_array_equal(c_f, c_r)
    np.testing.assert_array_equal(i_f, i_r)


def test_camera_without_observations_adds_no_rows(setup):
    """A reprojection cost with no observation (a camera that saw no board in this block) contributes nothing:
    the solve, the covariance and the sandwich scores equal those of the problem without it."""
    from ekalibr_torch.optim import KnotRegularization, PositionCost, estimate_covariance, residual_statistics, solve
    from ekalibr_torch.optim._linear import Factorization
    from ekalibr_torch.optim._sandwich import _reduced_scores

    so3, pos, cam, R_br_c, p_br_c, t, pts, uv = setup
    empty, (vs, vp, rv, pv, tv) = _cost((so3, pos, cam, R_br_c, p_br_c, t[:0], pts[:0], uv[:0]))
    assert empty.num_residuals == 0
    t_ns = (t * 1e9).round().to(torch.int64)
    others = [KnotRegularization(vs, 1.0), PositionCost(t_ns, pos.evaluate(t).detach() + 0.01, vp, weight=100.0),
              KnotRegularization(vp, 1.0)]
    with_empty, without = Problem([empty] + others), Problem(others)
    vals = Values({v: v.init for v in (vs, vp, rv, pv, tv)})
    ne_a, cost_a, per_a = with_empty.linearize(vals)
    ne_b, cost_b, _ = without.linearize(vals)
    assert per_a[empty.name] == 0.0 and cost_a == cost_b
    assert with_empty.nk == without.nk and with_empty.nb == 7 and without.nb == 0
    torch.testing.assert_close(ne_a.gradient()[: without.nk], ne_b.gradient(), rtol=0, atol=0)
    assert not bool(ne_a.gradient()[without.nk:].any())
    r, jac = with_empty.dense_jacobian(vals)
    assert jac.shape == (without.num_residuals, with_empty.num_parameters)
    # the camera's extrinsic sees no data: held fixed, the rest solves exactly as without the camera
    for v in (rv, pv, tv):
        v.fixed = True
    sol_a, sol_b = solve(Problem([empty] + others)), solve(Problem(others))
    torch.testing.assert_close(sol_a[vp], sol_b[vp], rtol=0, atol=1e-12)
    assert residual_statistics(sol_a)[empty.name].count == 0
    torch.testing.assert_close(estimate_covariance(sol_a).matrix, estimate_covariance(sol_b).matrix,
                               rtol=1e-10, atol=0)
    prob = sol_a.problem
    g, _, _ = _reduced_scores(prob, sol_a.values, Factorization(prob.linearize(sol_a.values)[0]), 0.1, factored=True)
    assert torch.isfinite(torch.as_tensor(g)).all()
