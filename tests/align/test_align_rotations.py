"""Gyro spline, cross-correlation, Kabsch, quaternion hand-eye, IMU/camera rotation extrinsics."""
import math

import numpy as np
import pytest
import torch

from ekalibr_torch.align import (CameraPoses, align_camera_rotation, align_imu_rotation, fit_gyro_spline,
                                 integrate_gyro, kabsch, smallest_eigenvector, solve_handeye_rotation,
                                 xcorr_time_offset)
from ekalibr_torch.align._handeye import _smallest_eigenvector_naive
from ekalibr_torch.errors import UnobservableError
from ekalibr_torch.lie import hat, matrix_to_quat, so3_exp, so3_log
from ekalibr_torch.testing import central_difference


def _deg(Ra, Rb):
    return float(so3_log(Ra.T @ Rb).norm()) * 180 / math.pi


@pytest.fixture(scope="module")
def spline_clean(rig_short_clean):
    t, g, _ = rig_short_clean.rig.imus["imu0"].to_torch()
    return fit_gyro_spline(t, g)


def test_gyro_spline_fits_gyro_and_recovers_relative_rotation(rig_short_clean, spline_clean):
    spl, d = spline_clean
    assert d["rms_rad_s"] < 1e-3  # knots at 0.05 s vs a 0.02 s truth
    t = torch.linspace(1.0, 9.0, 50, dtype=torch.float64)
    with torch.no_grad():
        Rf, Rt = spl.rotation(t), rig_short_clean.so3.rotation(t)
    rel_f = Rf[0].T @ Rf
    rel_t = Rt[0].T @ Rt
    err = so3_log(rel_f.transpose(-1, -2) @ rel_t).norm(dim=-1).max()
    assert float(err) < 2e-4


def test_integrate_gyro_constant_rate():
    t = torch.arange(0, 1.0, 0.005, dtype=torch.float64)
    w = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64).expand(t.shape[0], 3)
    q = integrate_gyro(t, w)
    assert torch.allclose(q[-1], matrix_to_quat(so3_exp(w[0] * t[-1])), atol=1e-12)


def test_xcorr_sign_and_subsample():
    t = np.arange(0, 20, 0.005)
    sig = lambda x: np.sin(2.1 * x) + 0.5 * np.sin(5.3 * x + 1) ** 2  # noqa: E731
    dt_true = 0.0123  # t_a = t_b + dt: b(t) = a(t + dt)
    dt, d = xcorr_time_offset(t, sig(t), t, sig(t + dt_true), max_lag_s=0.2)
    assert abs(dt - dt_true) < 1e-5 and not d["peak_at_search_edge"]


def test_xcorr_flat_signal_is_unobservable():
    t = np.arange(0, 5, 0.01)
    with pytest.raises(UnobservableError):
        xcorr_time_offset(t, np.ones_like(t), t, np.ones_like(t))


def test_kabsch_recovers_rotation_and_is_differentiable():
    torch.manual_seed(0)
    x = torch.randn(50, 3, dtype=torch.float64)
    R = so3_exp(torch.tensor([0.4, -0.7, 1.1], dtype=torch.float64))
    y = x @ R.T
    assert torch.allclose(kabsch(x, y), R, atol=1e-12)
    xr = x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: kabsch(a, y), (xr,))


def test_smallest_eigenvector_gradient_matches_eigh_and_survives_repeated_eigenvalues():
    torch.manual_seed(1)
    q, _ = torch.linalg.qr(torch.randn(4, 4, dtype=torch.float64))
    a = (q * torch.tensor([0.01, 1.0, 2.0, 3.0], dtype=torch.float64)) @ q.T
    a.requires_grad_(True)
    f = lambda m: smallest_eigenvector(0.5 * (m + m.T))[1] * torch.sign(smallest_eigenvector(m)[1][0])  # noqa: E731
    assert torch.autograd.gradcheck(f, (a,))
    g1 = torch.autograd.grad(smallest_eigenvector(a)[1].sum() * 0 + (smallest_eigenvector(a)[1] ** 3).sum(), a)[0]
    g2 = torch.autograd.grad((_smallest_eigenvector_naive(a)[1] ** 3).sum(), a)[0]
    assert torch.allclose(0.5 * (g1 + g1.T), 0.5 * (g2 + g2.T), atol=1e-9)
    # three equal large eigenvalues (isotropic hand-eye excitation): eigh's backward is NaN, ours is finite
    b = torch.diag(torch.tensor([0.01, 2.0, 2.0, 2.0], dtype=torch.float64)).requires_grad_(True)
    g = torch.autograd.grad(smallest_eigenvector(b)[1][0], b)[0]
    assert torch.isfinite(g).all()
    gn = torch.autograd.grad(_smallest_eigenvector_naive(b)[1][0], b)[0]
    assert not torch.isfinite(gn).all()


def _relative_pairs(n_pairs, axis_mode="full", seed=0):
    g = torch.Generator().manual_seed(seed)
    R_bc = so3_exp(torch.tensor([0.6, -1.2, 0.9], dtype=torch.float64))
    phi = torch.randn(n_pairs, 3, generator=g, dtype=torch.float64) * 0.3
    if axis_mode == "one_axis":
        phi = phi[:, :1] * torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    R_b = so3_exp(phi)
    R_c = R_bc.T @ R_b @ R_bc
    return R_bc, matrix_to_quat(R_b), matrix_to_quat(R_c)


def test_handeye_closed_form_exact_and_reports_singular_values():
    R_bc, qb, qc = _relative_pairs(40)
    R, d = solve_handeye_rotation(qb, qc)
    assert _deg(R, R_bc) < 1e-8
    assert len(d["singular_values"]) == 4 and d["singular_values"][3] < 1e-6 < d["singular_values"][2]


def test_handeye_one_axis_rotation_is_unobservable():
    _, qb, qc = _relative_pairs(40, "one_axis")
    with pytest.raises(UnobservableError) as ei:
        solve_handeye_rotation(qb, qc)
    assert "singular_values" in ei.value.diagnostics


def test_handeye_too_few_pairs():
    _, qb, qc = _relative_pairs(10)
    with pytest.raises(UnobservableError, match="pose pairs"):
        solve_handeye_rotation(qb, qc)


def test_imu_rotation_and_time_offset_clean(rig_short_clean, spline_clean):
    spl, _ = spline_clean
    t, g, _ = rig_short_clean.rig.imus["imu1"].to_torch()
    R, dt, d = align_imu_rotation(spl, t, g)
    assert _deg(R.detach(), rig_short_clean.R_br_bi["imu1"]) < 0.01
    assert abs(float(dt.detach()) - rig_short_clean.dt_bi_to_br["imu1"]) < 1e-4
    assert len(d["omega_singular_values"]) == 3


def test_camera_rotation_and_time_offset_clean(rig_short_clean, spline_clean):
    spl, _ = spline_clean
    poses = CameraPoses(*rig_short_clean.poses["cam1"], name="cam1")
    R, dt, d = align_camera_rotation(spl, poses)
    assert _deg(R.detach(), rig_short_clean.R_br_cj["cam1"]) < 0.01
    assert abs(float(dt.detach()) - rig_short_clean.dt_cj_to_br["cam1"]) < 1e-4
    assert d["handeye_singular_values"][2] > 0.25


def test_camera_rotation_gradient_matches_central_differences(rig_short_clean, spline_clean):
    """d(w . R_br_c + 10 dt) / d(board poses) through the hand-eye Gauss-Newton, along a random tangent
    direction of every pose (R_w_c <- R_w_c Exp(eps v_i)), against central differences of re-solves."""
    spl, _ = spline_clean
    t, Rw, pw = rig_short_clean.poses["cam0"]
    Rw = torch.as_tensor(Rw)
    g = torch.Generator().manual_seed(0)
    v = torch.randn(Rw.shape[0], 3, generator=g, dtype=torch.float64)
    w = torch.randn(3, 3, generator=g, dtype=torch.float64)

    def loss(R_w_c):
        R, dt, _ = align_camera_rotation(spl, CameraPoses(t, R_w_c, pw, "cam0"))
        return (w * R).sum() + 10.0 * dt

    x = Rw.clone().requires_grad_(True)
    loss(x).backward()
    analytic = float((x.grad * (Rw @ hat(v))).sum())  # <dL/dR_i, R_i hat(v_i)> summed over the poses
    with torch.no_grad():
        fd = float(central_difference(lambda e: loss(Rw @ so3_exp(e * v)), torch.zeros(1, dtype=torch.float64),
                                      1e-5)[0])
    assert abs(fd) > 1e-2
    assert analytic == pytest.approx(fd, rel=1e-4)