"""Every residual group's analytic Jacobian blocks vs central differences of its residual (all variables,
including calibration parameters and nonzero time offsets, and at identity knots)."""
import pytest
import torch

from ekalibr_torch import optim
from ekalibr_torch.lie import so3_exp
from ekalibr_torch.sensors import imu

from optim_helpers import DT_NS, central_jacobian, random_knots, sample_times


def _vec(x):
    return torch.tensor(x, dtype=torch.float64)


def _calib(gen):
    return {
        "bias": optim.VectorVar(_vec([0.01, -0.02, 0.03]), name="bias"),
        "map": optim.VectorVar(_vec([1.01, 0.98, 1.02, 0.01, -0.02, 0.015]), name="map"),
        "R_g_a": optim.SO3Var(so3_exp(_vec([0.02, -0.01, 0.03])), name="R_g_a"),
        "R_br_bi": optim.SO3Var(so3_exp(_vec([0.3, -0.2, 0.5])), name="R_br_bi"),
        "p_br_bi": optim.VectorVar(_vec([0.05, -0.03, 0.08]), name="p_br_bi"),
        "dt": optim.TimeOffsetVar(0.013, padding=0.02, name="dt"),
        "g": optim.S2Var(_vec([0.3, -0.2, -9.8]), name="gravity"),
    }


def _check(costs, atol=1e-6):
    problem = optim.Problem(costs)
    values = problem.initial_values()
    _, j = problem.dense_jacobian(values)
    j_fd = central_jacobian(problem, values)
    scale = max(1.0, float(j_fd.abs().max()))
    err = (j - j_fd).abs().max() / scale
    assert err < atol, f"max relative Jacobian error {float(err):.3g}"
    return problem


@pytest.mark.parametrize("identity", [False, True])
def test_gyro_cost(identity, gen):
    n = 9
    q, _ = random_knots(n, gen, rot_scale=0.0 if identity else 0.7)
    so3 = optim.SO3Knots(q, 0, DT_NS)
    c = _calib(gen)
    t = sample_times(n, 20, gen, margin=0.03)
    meas = torch.randn(20, 3, generator=gen, dtype=torch.float64)
    cost = optim.GyroCost(t, meas, so3, weight=2.0, bias=c["bias"], gyro_map=c["map"], R_g_a=c["R_g_a"],
                          R_br_bi=c["R_br_bi"], time_offset=c["dt"])
    problem = _check([cost])
    # matches sensors.imu.predict_gyro
    values = problem.initial_values()
    intr = imu.ImuIntrinsics(gyro_bias=c["bias"].init, gyro_map=c["map"].init, R_g_a=c["R_g_a"].init)
    pred = imu.predict_gyro(so3.to_spline(values[so3]), t, c["R_br_bi"].init, 0.013, intr)
    torch.testing.assert_close(cost.residual(values), 2.0 * (pred - meas), atol=1e-10, rtol=0)


@pytest.mark.slow
@pytest.mark.parametrize("identity", [False, True])
@pytest.mark.parametrize("lever", [True, False])
def test_accel_cost(identity, lever, gen):
    n = 9
    q, p = random_knots(n, gen, rot_scale=0.0 if identity else 0.7)
    so3 = optim.SO3Knots(q, 0, DT_NS)
    pos = optim.RnKnots(p, 0, DT_NS)
    c = _calib(gen)
    t = sample_times(n, 20, gen, margin=0.03)
    meas = torch.randn(20, 3, generator=gen, dtype=torch.float64)
    w = torch.rand(20, generator=gen, dtype=torch.float64) + 0.5
    p_var = c["p_br_bi"] if lever else None
    cost = optim.AccelCost(t, meas, so3, pos, gravity=c["g"], weight=w, bias=c["bias"], accel_map=c["map"],
                           R_br_bi=c["R_br_bi"], p_br_bi=p_var, time_offset=c["dt"])
    problem = _check([cost])
    values = problem.initial_values()
    intr = imu.ImuIntrinsics(accel_bias=c["bias"].init, accel_map=c["map"].init)
    pred = imu.predict_accel(so3.to_spline(values[so3]), pos.to_spline(values[pos]), t, c["g"].init,
                             c["R_br_bi"].init, c["p_br_bi"].init if lever else None, 0.013, intr)
    torch.testing.assert_close(cost.residual(values), w[:, None] * (pred - meas), atol=1e-9, rtol=0)


@pytest.mark.slow
@pytest.mark.parametrize("form", ["meas_inv_spline", "spline_meas_inv"])
def test_so3_and_position_costs(form, gen):
    n = 9
    q, p = random_knots(n, gen)
    so3 = optim.SO3Knots(q, 0, DT_NS)
    pos = optim.RnKnots(p, 0, DT_NS)
    dt = optim.TimeOffsetVar(-0.021, padding=0.03)
    t = sample_times(n, 15, gen, margin=0.05)
    rm = so3_exp(torch.randn(15, 3, generator=gen, dtype=torch.float64))
    pm = torch.randn(15, 3, generator=gen, dtype=torch.float64)
    _check([optim.SO3Cost(t, rm, so3, weight=3.0, time_offset=dt, form=form),
            optim.PositionCost(t, pm, pos, weight=0.5, time_offset=dt)])


@pytest.mark.slow
def test_regularisation_and_priors(gen):
    n = 8
    q, p = random_knots(n, gen)
    so3 = optim.SO3Knots(q, 0, DT_NS)
    pos = optim.RnKnots(p, 0, DT_NS)
    r = optim.SO3Var(so3_exp(_vec([0.4, 0.1, -0.3])))
    v = optim.VectorVar(_vec([1.0, 2.0, 3.0]))
    to = optim.TimeOffsetVar(0.004, padding=0.01)
    _check([optim.KnotRegularization(so3, 1e-1), optim.KnotRegularization(pos, 1e-1, name="reg_pos"),
            optim.PriorCost(r, so3_exp(_vec([0.1, 0.1, 0.1])), 10.0),
            optim.PriorCost(v, _vec([0.5, 0.5, 0.5]), 2.0, name="prior_v"),
            optim.PriorCost(to, torch.tensor(0.001, dtype=torch.float64), 5.0, name="prior_t")])


def test_time_offset_window_follows_offset(gen):
    """The active knots follow the current offset: residual at offset dt equals the spline at t + dt."""
    n = 9
    q, _ = random_knots(n, gen)
    so3 = optim.SO3Knots(q, 0, DT_NS)
    dt = optim.TimeOffsetVar(0.0, bounds=(-0.2, 0.2))
    t = torch.tensor([0.25, 0.31, 0.39], dtype=torch.float64)
    cost = optim.GyroCost(t, torch.zeros(3, 3, dtype=torch.float64), so3, time_offset=dt)
    values = optim.Problem([cost]).initial_values()
    values[dt] = torch.tensor(0.137, dtype=torch.float64)
    lin = cost.linearize(values)
    spl = so3.to_spline(values[so3])
    torch.testing.assert_close(lin.residual, spl.evaluate(t + 0.137).omega_b, atol=1e-12, rtol=0)
    assert lin.first_knot.tolist() == spl.segment(t + 0.137)[0].tolist()


def test_offset_bounds_drop_residuals(gen):
    q, _ = random_knots(8, gen)
    so3 = optim.SO3Knots(q, 0, DT_NS)  # valid range [0, 0.5)
    dt = optim.TimeOffsetVar(0.0, padding=0.05)
    t = torch.tensor([0.01, 0.2, 0.47], dtype=torch.float64)
    cost = optim.GyroCost(t, torch.zeros(3, 3, dtype=torch.float64), so3, time_offset=dt)
    assert cost.num_residuals == 1 and cost.num_dropped == 2


@pytest.mark.slow
def test_time_varying_bias_costs(gen):
    """Piecewise-linear bias knots: Jacobians vs central differences, and the residual equals the constant-bias
    residual evaluated with the interpolated bias of each sample (independent computation)."""
    n = 9
    q, p = random_knots(n, gen)
    so3 = optim.SO3Knots(q, 0, DT_NS)
    pos = optim.RnKnots(p, 0, DT_NS)
    c = _calib(gen)
    t = sample_times(n, 25, gen, margin=0.03)
    t_ns = (t * 1e9).round().long()
    k = 4
    w = optim.bias_interpolation(t_ns, int(t_ns.min()), int(t_ns.max()), k)
    torch.testing.assert_close(w.sum(1), torch.ones(25, dtype=torch.float64))
    knots = torch.randn(k, 3, generator=gen, dtype=torch.float64) * 0.05
    bg = optim.VectorVar(knots.reshape(-1), name="bg knots")
    ba = optim.VectorVar(-knots.reshape(-1), name="ba knots")
    meas = torch.randn(25, 3, generator=gen, dtype=torch.float64)
    gyro = optim.GyroCost(t, meas, so3, 2.0, bg, c["map"], c["R_g_a"], c["R_br_bi"], c["dt"], bias_weights=w)
    acc = optim.AccelCost(t, meas, so3, pos, c["g"], 1.5, ba, c["map"], c["R_br_bi"], c["p_br_bi"], c["dt"],
                          bias_weights=w, name="accel")
    walk = optim.BiasRandomWalk(bg, sigma_rw=0.01, knot_dt_s=0.1)
    problem = _check([gyro, acc, walk])
    values = problem.initial_values()
    b_n = w @ knots
    zero = optim.VectorVar(torch.zeros(3, dtype=torch.float64), name="zero")
    g0 = optim.GyroCost(t, meas - b_n, so3, 2.0, zero, c["map"], c["R_g_a"], c["R_br_bi"], c["dt"])
    torch.testing.assert_close(gyro.residual(values), g0.residual(optim.Problem([g0]).initial_values()),
                               atol=1e-10, rtol=0)
    # random-walk residual: (b_{k+1} - b_k) / (sigma sqrt(dt))
    torch.testing.assert_close(walk.residual(values), (knots[1:] - knots[:-1]) / (0.01 * 0.1 ** 0.5))


def test_bias_interpolation_is_linear_in_time():
    t = torch.tensor([0, 5_000_000_000, 7_500_000_000, 10_000_000_000, 12_000_000_000])
    w = optim.bias_interpolation(t, 0, 10_000_000_000, 3)
    expect = torch.tensor([[1, 0, 0], [0, 1, 0], [0, 0.5, 0.5], [0, 0, 1], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(w, expect)
    assert optim.bias_knot_count(0, 30_000_000_000, 10.0) == 4
    assert optim.bias_knot_count(0, 29_000_000_000, 10.0) == 4
    with pytest.raises(Exception, match="bias knot spacing"):
        optim.bias_knot_count(0, 1, 0.0)
