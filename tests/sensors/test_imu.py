"""IMU model against a closed-form trajectory that the cubic splines represent exactly.

Trajectory: R_w_br(t) = R0 Exp(theta(t) a) with a fixed axis a and a cubic theta(t), p_w_br(t) a cubic
polynomial. Cumulative cubic B-splines reproduce both exactly, so predictions must equal the closed-form
body rates and specific forces to round-off. The lever-arm reference differentiates the IMU's world
position p + R p_br_bi twice in closed form (Rodrigues), independently of the model's alpha/omega terms.
"""
import numpy as np
import pytest
import torch

from ekalibr_torch.errors import ShapeError
from ekalibr_torch.lie import hat, so3_exp
from ekalibr_torch.sensors import ImuIntrinsics, predict_accel, predict_gyro, upper_triangular
from ekalibr_torch.spline import SO3Spline, fit_rn_spline
from ekalibr_torch.testing import central_difference

DT_NS = 50_000_000
G_W = torch.tensor([0.0, 0.0, -9.81], dtype=torch.float64)
TH = [0.3, 0.8, -0.35, 0.07]  # theta(t) = sum TH[i] t^i
PC = torch.tensor([[0.1, -0.2, 0.3], [0.5, 0.2, -0.1], [-0.3, 0.4, 0.2], [0.05, -0.08, 0.03]], dtype=torch.float64)
AXIS = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64), dim=0)
R0 = so3_exp(torch.tensor([0.2, 0.1, -0.4], dtype=torch.float64))


def theta(t, n=0):
    c = np.polynomial.polynomial.polyder(TH, n) if n else TH
    return torch.as_tensor(np.polynomial.polynomial.polyval(t.numpy(), c))


def pos(t, n=0):
    c = np.polynomial.polynomial.polyder(PC.numpy(), n) if n else PC.numpy()
    return torch.as_tensor(np.stack([np.polynomial.polynomial.polyval(t.numpy(), c[:, i]) for i in range(3)], -1))


@pytest.fixture(scope="module")
def splines():
    t_fit = torch.linspace(0.0, 3.0, 400, dtype=torch.float64)
    th = fit_rn_spline(t_fit, theta(t_fit)[:, None], 0, DT_NS, n_knots=64)
    so3 = SO3Spline(R0 @ so3_exp(th.knots.detach() * AXIS), 0, DT_NS)
    p = fit_rn_spline(t_fit, pos(t_fit), 0, DT_NS, n_knots=64)
    return so3, p


def closed_form(t):
    th, thd, thdd = theta(t), theta(t, 1), theta(t, 2)
    k = hat(AXIS)
    r = R0 @ so3_exp(th[:, None] * AXIS)
    w_b = thd[:, None] * AXIS
    a_b = thdd[:, None] * AXIS
    # second time derivative of Exp(theta a) = I + sin K + (1 - cos) K^2
    s, c = torch.sin(th)[:, None, None], torch.cos(th)[:, None, None]
    d1, d2 = thd[:, None, None], thdd[:, None, None]
    rdd = R0 @ ((d2 * c - d1 ** 2 * s) * k + (d2 * s + d1 ** 2 * c) * (k @ k))
    return r, w_b, a_b, rdd


def test_gyro_equals_closed_form_body_rate(splines):
    so3, _ = splines
    t = torch.linspace(0.1, 2.5, 97, dtype=torch.float64)
    _, w_b, _, _ = closed_form(t)
    np.testing.assert_allclose(predict_gyro(so3, t).detach().numpy(), w_b.numpy(), atol=1e-9)
    ev = so3.evaluate(t, derivatives=2)
    np.testing.assert_allclose(ev.alpha_b.detach().numpy(), closed_form(t)[2].numpy(), atol=1e-9)


def test_accel_equals_closed_form_specific_force_with_lever_arm(splines):
    so3, p = splines
    t = torch.linspace(0.1, 2.5, 97, dtype=torch.float64)
    r, _, _, rdd = closed_form(t)
    R_br_bi = so3_exp(torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64))
    p_br_bi = torch.tensor([0.12, -0.05, 0.2], dtype=torch.float64)
    a_bi_w = pos(t, 2) + (rdd @ p_br_bi)  # d^2/dt^2 of p + R p_br_bi
    r_w_bi = r @ R_br_bi
    ref = (r_w_bi.transpose(-1, -2) @ (a_bi_w - G_W)[..., None])[..., 0]
    got = predict_accel(so3, p, t, G_W, R_br_bi, p_br_bi)
    np.testing.assert_allclose(got.detach().numpy(), ref.numpy(), atol=1e-9)
    # without lever arm: R^T (a - g)
    ref0 = (r.transpose(-1, -2) @ (pos(t, 2) - G_W)[..., None])[..., 0]
    np.testing.assert_allclose(predict_accel(so3, p, t, G_W).detach().numpy(), ref0.numpy(), atol=1e-9)


def test_time_offset_and_extrinsic_rotation_shift_predictions(splines):
    so3, p = splines
    t = torch.linspace(0.1, 2.0, 31, dtype=torch.float64)
    dt = 0.0137  # t_br = t_bi + dt
    R_br_bi = so3_exp(torch.tensor([-0.4, 0.2, 0.1], dtype=torch.float64))
    _, w_b, _, _ = closed_form(t + dt)
    ref = (R_br_bi.T @ w_b[..., None])[..., 0]
    np.testing.assert_allclose(predict_gyro(so3, t, R_br_bi, dt).detach().numpy(), ref.numpy(), atol=1e-9)
    np.testing.assert_allclose(predict_accel(so3, p, t, G_W, dt_bi_to_br=dt).detach().numpy(),
                               predict_accel(so3, p, t + dt, G_W).detach().numpy(), atol=1e-12)


def test_intrinsics_maps_biases_and_accel_to_gyro_rotation(splines):
    so3, p = splines
    t = torch.linspace(0.1, 2.0, 31, dtype=torch.float64)
    intr = ImuIntrinsics(gyro_bias=torch.tensor([0.01, -0.02, 0.005], dtype=torch.float64),
                         accel_bias=torch.tensor([0.1, 0.05, -0.2], dtype=torch.float64),
                         gyro_map=torch.tensor([1.01, 0.99, 1.02, 0.003, -0.002, 0.001], dtype=torch.float64),
                         accel_map=torch.tensor([0.98, 1.03, 1.0, 0.01, 0.0, -0.004], dtype=torch.float64),
                         R_g_a=so3_exp(torch.tensor([0.01, 0.02, -0.01], dtype=torch.float64)))
    m_g = torch.tensor([[1.01, 0.003, -0.002], [0, 0.99, 0.001], [0, 0, 1.02]], dtype=torch.float64)
    m_a = torch.tensor([[0.98, 0.01, 0.0], [0, 1.03, -0.004], [0, 0, 1.0]], dtype=torch.float64)
    np.testing.assert_allclose(upper_triangular(intr.gyro_map).numpy(), m_g.numpy())
    _, w_b, _, _ = closed_form(t)
    ref_g = (m_g @ intr.R_g_a @ w_b[..., None])[..., 0] + intr.gyro_bias
    np.testing.assert_allclose(predict_gyro(so3, t, intrinsics=intr).detach().numpy(), ref_g.numpy(), atol=1e-9)
    f0 = predict_accel(so3, p, t, G_W)
    ref_a = (m_a @ f0[..., None])[..., 0] + intr.accel_bias
    np.testing.assert_allclose(predict_accel(so3, p, t, G_W, intrinsics=intr).detach().numpy(),
                               ref_a.detach().numpy(), atol=1e-12)


def test_defaults_are_identity_and_gradients_match_central_differences(splines):
    so3, p = splines
    t = torch.linspace(0.2, 1.0, 5, dtype=torch.float64)
    # defaults = identity rotation, no lever arm, no offset, identity intrinsics = the closed-form body values
    _, w_b, _, _ = closed_form(t)
    explicit = dict(R_br_bi=torch.eye(3, dtype=torch.float64), dt_bi_to_br=0.0, intrinsics=ImuIntrinsics())
    np.testing.assert_allclose(predict_gyro(so3, t).detach().numpy(), w_b.numpy(), atol=1e-9)
    np.testing.assert_array_equal(predict_gyro(so3, t).detach().numpy(),
                                  predict_gyro(so3, t, **explicit).detach().numpy())
    np.testing.assert_array_equal(predict_accel(so3, p, t, G_W).detach().numpy(),
                                  predict_accel(so3, p, t, G_W, p_br_bi=torch.zeros(3, dtype=torch.float64),
                                                **explicit).detach().numpy())
    # gradients w.r.t. the time offset and the lever arm (a generic weighted sum of the readings)
    wts = torch.randn(5, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    dt0, lever0 = torch.tensor(0.003, dtype=torch.float64), torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64)

    def loss(dt, lever):
        return (wts * predict_accel(so3, p, t, G_W, p_br_bi=lever, dt_bi_to_br=dt)).sum()

    dt, lever = dt0.clone().requires_grad_(True), lever0.clone().requires_grad_(True)
    loss(dt, lever).backward()
    with torch.no_grad():
        fd_dt = central_difference(lambda d: loss(d, lever0), dt0, 1e-6)
        fd_lever = central_difference(lambda x: loss(dt0, x), lever0, 1e-6)
    assert float(fd_dt.abs().max()) > 1e-2 and float(fd_lever.abs().max()) > 1e-2  # not a trivially zero check
    np.testing.assert_allclose(dt.grad.reshape(1).numpy(), fd_dt.numpy(), rtol=1e-6)
    np.testing.assert_allclose(lever.grad.numpy(), fd_lever.numpy(), rtol=1e-6, atol=1e-9)


def test_bad_shapes_raise():
    with pytest.raises(ShapeError, match="gyro_map"):
        ImuIntrinsics(gyro_map=torch.ones(5))
    with pytest.raises(ShapeError, match="upper_triangular"):
        upper_triangular(torch.ones(3))
