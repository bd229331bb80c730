"""Contrast maximisation (ekalibr_torch.refine): gradients, sharpness, contrast curve, recovery, errors."""
import math
import time

import numpy as np
import pytest
import torch

from ekalibr_torch.align import fit_gyro_spline
from ekalibr_torch.data import EventStream
from ekalibr_torch.errors import InvalidValueError, OutOfRangeError, ShapeError
from ekalibr_torch.lie import so3_exp, so3_log
from ekalibr_torch.refine import ContrastMaximization, RefineConfig, contrast_curve, refine_camera_imu_rotation
from ekalibr_torch.sensors.camera import PinholeRadtan
from ekalibr_torch.sim import simulate, texture_scenario
from ekalibr_torch.spline import SO3Spline
from ekalibr_torch.testing import central_difference

W, H = 48, 36


def _spline(t1_ns=1_000_000_000, seed=0):
    """A smooth random rotation spline R_w_br over [0, t1] (5 ms knots, about 1 rad/s)."""
    sp = SO3Spline.from_range(0, t1_ns, 5_000_000, dtype=torch.float64)
    kt = sp.knot_times_ns().double() * 1e-9
    g = np.random.default_rng(seed)
    f, ph = g.uniform(1.0, 3.0, 3), g.uniform(0, 2 * np.pi, 3)
    phi = torch.stack([0.1 * torch.sin(2 * math.pi * float(f[i]) * kt + float(ph[i])) for i in range(3)], -1)
    sp.set_knots(so3_exp(phi))
    return sp


def _camera():
    return PinholeRadtan(W, H, 40.0, 39.5, 23.7, 17.2, dist=(-0.05, 0.01, 1e-3, -5e-4, 0.0))


@torch.no_grad()
def _world_point_events(sp, cam, R_br_cj, dt, n_pts=25, n_t=40, t0=0.3, t1=0.5, seed=1):
    """Events of points at infinity at random times: the exact (unrounded-time) warp maps them together."""
    g = np.random.default_rng(seed)
    d_c0 = torch.as_tensor(np.c_[g.uniform(-0.4, 0.4, (n_pts, 2)), np.ones(n_pts)])
    t = np.sort(g.uniform(t0, t1, n_t))
    R_ref = sp.rotation(torch.tensor([0.5 * (t0 + t1) + dt], dtype=torch.float64))[0] @ R_br_cj
    d_w = d_c0 @ R_ref.T
    R = sp.rotation(torch.as_tensor(t + dt)) @ R_br_cj  # (n_t, 3, 3) R_w_c
    p_c = torch.einsum("kji,pj->kpi", R, d_w)
    uv, ok = cam.project(p_c)
    ok = ok & cam.in_image(uv)
    uv = uv[ok].round()
    tt = np.broadcast_to(t[:, None], ok.shape)[ok.numpy()]
    o = np.argsort(tt, kind="stable")
    return EventStream(uv[o, 0].numpy().astype(np.int16), uv[o, 1].numpy().astype(np.int16),
                       np.rint(tt[o] * 1e9).astype(np.int64), np.ones(len(o), bool), W, H, "synthetic")


def _cfg(**kw):
    base = dict(window_s=0.2, stride_s=None, max_windows=None, events_per_window=10_000, dtype=torch.float64,
                blur_sigma_px=1.0, iwe_padding_px=8)
    base.update(kw)
    return RefineConfig(**base)


@pytest.fixture(scope="module")
def tiny():
    sp = _spline()
    cam = _camera()
    C = so3_exp(torch.tensor([0.02, -0.03, 0.01], dtype=torch.float64))
    ev = _world_point_events(sp, cam, C, 0.004, n_pts=6, n_t=12)
    return sp, cam, C, ev


@pytest.mark.parametrize("loss", ["variance", "sos", "gradient"])
def test_gradients_match_finite_differences(tiny, loss):
    sp, cam, C, ev = tiny
    cm = ContrastMaximization(ev, sp, cam, C, 0.004, _cfg(loss=loss))
    assert 20 < cm.n_events < 200
    i0 = cam.intrinsic_params.detach().clone()
    phi0 = torch.tensor([0.003, -0.002, 0.004], dtype=torch.float64)  # away from the optimum (non-zero grad)
    x0 = torch.cat([phi0, torch.tensor([0.0061]), i0[:1]]).requires_grad_(True)

    def f(x):
        R = C @ so3_exp(x[:3])
        intr = torch.cat([x[4:5], i0[1:]])
        return cm.loss_at(R, x[3], intr)

    f(x0).backward()
    g = x0.grad.clone()
    h = torch.tensor([1e-6, 1e-6, 1e-6, 1e-7, 1e-5], dtype=torch.float64)
    with torch.no_grad():
        fd = central_difference(f, x0, h)
    assert torch.allclose(g, fd, rtol=2e-3, atol=1e-4 * float(fd.abs().max())), (g, fd)


def test_true_warp_is_sharper(tiny):
    sp, cam, C, ev = tiny
    ev = _world_point_events(sp, cam, C, 0.004, n_pts=25, n_t=40)
    cm = ContrastMaximization(ev, sp, cam, C, 0.004, _cfg(blur_sigma_px=0.0))
    with torch.no_grad():
        f_true = -float(cm.loss_at(C, torch.tensor(0.004, dtype=torch.float64), cm.intrinsics))
        f_dt = -float(cm.loss_at(C, torch.tensor(0.024, dtype=torch.float64), cm.intrinsics))
        f_rot = -float(cm.loss_at(C @ so3_exp(torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64)),
                                  torch.tensor(0.004, dtype=torch.float64), cm.intrinsics))
    assert f_true > 1.1 * f_dt and f_true > 1.1 * f_rot, (f_true, f_dt, f_rot)


# ----------------------------------------------------------------------------------------- simulated case
@pytest.fixture(scope="module")
def textured():
    res = simulate(texture_scenario(duration_s=1.2, width=160, height=120, fx=135.0), seed=3)
    imu = res.rig.imus["imu0"]
    sp, _ = fit_gyro_spline(torch.as_tensor(imu.t_ns), torch.as_tensor(imu.gyro), dt_ns=20_000_000)
    return res.rig.events["cam0"], sp, res.truth.cameras["cam0"]


@pytest.mark.slow
def test_contrast_curve_peaks_at_true_offset(textured):
    ev, sp, ct = textured
    step = 1e-3
    dts = ct.dt_cj_to_br + step * np.arange(-6, 7)
    cfg = RefineConfig(events_per_window=4000)
    d, f = contrast_curve(ev, sp, ct.model, ct.R_br_cj, dts, cfg)
    assert d.shape == f.shape == (13,)
    assert abs(d[int(np.argmax(f))] - ct.dt_cj_to_br) <= step + 1e-12, (d, f)


@pytest.mark.slow
def test_recovery_reduced(textured):
    ev, sp, ct = textured
    t = time.perf_counter()
    R_true = torch.as_tensor(ct.R_br_cj)
    ax = torch.tensor([0.6, -0.5, 0.62], dtype=torch.float64)
    R0 = R_true @ so3_exp(ax / ax.norm() * math.radians(1.0))
    res = refine_camera_imu_rotation(ev, sp, ct.model, R0, ct.dt_cj_to_br + 0.003,
                                     RefineConfig(stride_s=0.1))
    rot_err = math.degrees(float(so3_log(torch.as_tensor(res.R_br_cj).T @ R_true).norm()))
    dt_err = abs(res.dt_cj_to_br - ct.dt_cj_to_br)
    assert rot_err < 0.2 and dt_err < 1e-3, (rot_err, dt_err * 1e3)
    assert res.focus_final > res.focus_init
    assert time.perf_counter() - t < 20.0


# ------------------------------------------------------------------------------------------------ errors
def test_bad_inputs_raise_typed_errors(tiny):
    sp, cam, C, ev = tiny
    empty = EventStream(np.zeros(0, np.int16), np.zeros(0, np.int16), np.zeros(0, np.int64), np.zeros(0, bool), W, H)
    with pytest.raises(InvalidValueError, match="empty"):
        ContrastMaximization(empty, sp, cam, C, 0.0, _cfg())
    late = EventStream(ev.x, ev.y, ev.t_ns + 5_000_000_000, ev.polarity, W, H)
    with pytest.raises(OutOfRangeError, match="spline covers"):
        ContrastMaximization(late, sp, cam, C, 0.0, _cfg())
    with pytest.raises(InvalidValueError):
        ContrastMaximization(ev, sp, cam, C, float("nan"), _cfg())
    with pytest.raises(InvalidValueError):
        ContrastMaximization(ev, sp, cam, torch.full((3, 3), float("inf"), dtype=torch.float64), 0.0, _cfg())
    with pytest.raises(ShapeError):
        ContrastMaximization(ev, sp, cam, torch.eye(4, dtype=torch.float64), 0.0, _cfg())
    with pytest.raises(InvalidValueError):
        ContrastMaximization(ev, sp, cam, C, 0.0, _cfg(loss="entropy"))
    cm = ContrastMaximization(ev, sp, cam, C, 0.004, _cfg())
    with pytest.raises(InvalidValueError):
        cm.loss_at(C, torch.tensor(float("nan"), dtype=torch.float64), cm.intrinsics)
    with pytest.raises(InvalidValueError):
        contrast_curve(ev, sp, cam, C, [0.0, float("inf")], _cfg())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(tiny):
    sp, cam, C, ev = tiny
    cm = ContrastMaximization(ev, sp, cam, C, 0.004, _cfg())
    sp_c = _spline().cuda()
    cm_c = ContrastMaximization(ev, sp_c, cam, C, 0.004, _cfg(device="cuda"))
    assert abs(float(cm()) - float(cm_c().cpu())) < 1e-9 * abs(float(cm()))


def test_device_is_threaded_through(tiny):
    """``config.device`` reaches every per-event tensor (no factory without ``device=`` in refine/, the spline
    and the camera code while building and evaluating), gives the default's loss and gradient, and a device
    that is not there is a ConfigError before any work."""
    from ekalibr_torch.errors import ConfigError
    from ekalibr_torch.testing.device import UndevicedFactories

    sp, cam, C, ev = tiny
    mods = ("ekalibr_torch/refine/", "ekalibr_torch/spline/", "ekalibr_torch/sensors/camera.py")
    with UndevicedFactories(mods) as rec:
        cm = ContrastMaximization(ev, sp, cam, C, 0.004, _cfg(device="cpu"))
        loss = cm()
        loss.backward()
    assert not rec.calls, f"tensors created without device= in refine: {sorted(set(rec.calls))}"
    assert all(b.device.type == "cpu" for b in cm.buffers())
    ref = ContrastMaximization(ev, sp, cam, C, 0.004, _cfg())
    ref_loss = ref()
    ref_loss.backward()
    assert float(loss.detach()) == float(ref_loss.detach())
    torch.testing.assert_close(cm.rot.grad, ref.rot.grad, rtol=0, atol=0)
    with pytest.raises(ConfigError, match="not a torch device"):
        ContrastMaximization(ev, sp, cam, C, 0.004, _cfg(device="gpu0"))
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="refine: config.device.*no usable CUDA"):
            ContrastMaximization(ev, sp, cam, C, 0.004, _cfg(device="cuda"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_events_with_a_host_spline_match_cpu(tiny):
    """Per-event work on CUDA, the spline left on the CPU (evaluated there, rotations moved): same loss and
    gradient (also into the spline's knots, which stay in the caller's graph)."""
    sp, cam, C, ev = tiny
    cm = ContrastMaximization(ev, sp, cam, C, 0.004, _cfg())
    cm_c = ContrastMaximization(ev, sp, cam, C, 0.004, _cfg(device="cuda"))
    a, b = cm(), cm_c()
    assert b.device.type == "cuda"
    assert abs(float(a) - float(b.cpu())) < 1e-9 * abs(float(a))
    (g_a,) = torch.autograd.grad(a, sp.delta)
    (g_b,) = torch.autograd.grad(b, sp.delta)
    torch.testing.assert_close(g_b, g_a, rtol=1e-6, atol=1e-9 * float(g_a.abs().max()))
