"""InertialAlignment / VisualInertialAlignment: accuracy, gradcheck, gradient steps, degeneracy, quadrature."""
import math

import pytest
import torch

from ekalibr_torch.align import (InertialAlignment, VisualInertialAlignment, fit_gyro_spline, quadrature_weights)
from ekalibr_torch.align._integrands import ImuIntervalIntegrals
from ekalibr_torch.align._inertial import min_blocks_eq18
from ekalibr_torch.sim import make_synthetic_rig
from ekalibr_torch.errors import UnobservableError
from ekalibr_torch.spline import SO3Spline


def _imu_lists(sim, names=("imu0", "imu1")):
    imus = [sim.rig.imus[n] for n in names]
    return ([torch.as_tensor(i.t_ns) for i in imus], [sim.dt_bi_to_br[n] for i in imus for n in [i.name]],
            [torch.as_tensor(i.accel) for i in imus], [sim.R_br_bi[n] for n in names])


def _spline_range(spl):
    return spl.t_min_ns * 1e-9, spl.t_max_ns * 1e-9


def _with_delta(spline: SO3Spline, delta: torch.Tensor, rows=slice(3, 9)) -> SO3Spline:
    """A copy of the spline whose knot perturbations ``rows`` are the given (differentiable) tensor."""
    out = SO3Spline(spline.knot_rotations().detach(), spline.t0_ns, spline.dt_ns, spline.order)
    full = torch.zeros_like(out.delta).detach()
    del out.delta
    out.delta = torch.cat([full[: rows.start], delta, full[rows.stop:]])
    return out


def _replace_rows(x: torch.Tensor, sub: torch.Tensor, start: int) -> torch.Tensor:
    """x with rows start..start+len(sub) replaced by sub (gradcheck on a subset keeps it fast)."""
    return torch.cat([x[:start], sub, x[start + sub.shape[0]:]])


# ---------------------------------------------------------------------------------------------- quadrature
def test_quadrature_exactness_and_cubic_beats_trapezoid():
    t = torch.arange(0.0, 3.0, 0.01, dtype=torch.float64) + 0.003
    a = torch.tensor([0.5012, 1.0, 2.2], dtype=torch.float64)
    b = a + torch.tensor([0.1, 0.337, 0.5], dtype=torch.float64)
    cubic = lambda x: 1.0 - 2.0 * x + 0.7 * x ** 2 + 0.3 * x ** 3  # noqa: E731
    prim = lambda x: x - x ** 2 + 0.7 / 3 * x ** 3 + 0.3 / 4 * x ** 4  # noqa: E731
    idx, w0, w1 = quadrature_weights(t, a, b, "cubic")
    assert torch.allclose((w0 * cubic(t)[idx]).sum(1), prim(b) - prim(a), atol=1e-12)
    # double integral of a constant: (b - a)^2 / 2
    assert torch.allclose((w1 * torch.ones_like(t)[idx]).sum(1), 0.5 * (b - a) ** 2, atol=1e-12)
    errs = {}
    for m in ("trapezoid", "cubic"):
        idx, w0, _ = quadrature_weights(t, a, b, m)
        f = torch.sin(7.0 * t)
        errs[m] = float(((w0 * f[idx]).sum(1) - (torch.cos(7 * a) - torch.cos(7 * b)) / 7).abs().max())
    assert errs["cubic"] < errs["trapezoid"] / 100


def test_integrals_match_the_trajectory(rig_short_clean):
    """b - A p = v_e - v_s - g dt and c - B p = p_e - p_s - v_s dt - g dt^2 / 2 on the ground truth."""
    sim = rig_short_clean
    a = torch.arange(1.0, 8.0, 0.25, dtype=torch.float64)
    b = a + 0.1
    imu = sim.rig.imus["imu1"]
    errs = {}
    for q in ("trapezoid", "cubic"):
        m = ImuIntervalIntegrals(torch.as_tensor(imu.t_ns), sim.dt_bi_to_br["imu1"], a, b, q)
        with torch.no_grad():
            bb, A, c, B, _, _ = m(sim.so3, torch.as_tensor(imu.accel), sim.R_br_bi["imu1"])
            p, g = sim.p_br_bi["imu1"], sim.gravity_w
            va, vb = sim.pos.evaluate(a, derivative=1), sim.pos.evaluate(b, derivative=1)
            dv = vb - va - g * (b - a)[:, None]
            dp = sim.pos.evaluate(b) - sim.pos.evaluate(a) - va * (b - a)[:, None] - 0.5 * g * ((b - a) ** 2)[:, None]
        errs[q] = (float((bb - A @ p - dv).abs().max()), float((c - B @ p - dp).abs().max()))
    assert errs["cubic"][0] < 1e-7 and errs["cubic"][1] < 1e-8
    assert errs["cubic"][0] < errs["trapezoid"][0] / 100


# ---------------------------------------------------------------------------------------------- inertial
def test_inertial_alignment_accuracy(rig_short_clean, rig_short_noisy):
    for sim, tol in ((rig_short_clean, 1e-5), (rig_short_noisy, 2e-3)):
        t, dts, acc, Rs = _imu_lists(sim)
        ia = InertialAlignment(t, dts, t_range_s=(0.3, 9.6))
        with torch.no_grad():
            res = ia(sim.so3, acc, Rs)
        assert float((res.p_br_bi[1] - sim.p_br_bi["imu1"]).norm()) < tol
        assert float(res.p_br_bi[0].abs().max()) == 0.0
        d = res.diagnostics
        assert d["num_blocks"] == 93 and len(d["singular_values"]) == 3 and d["gravity_observable"] is False


def test_inertial_alignment_counting_rank_and_imu_count():
    assert min_blocks_eq18(2) == 3 and min_blocks_eq18(3) == 2
    sim = make_synthetic_rig(duration_s=3.0, noise=False, detections=False, camera_rates_hz=())
    t, dts, acc, Rs = _imu_lists(sim)
    with pytest.raises(UnobservableError, match="eq. 18") as ei:
        InertialAlignment(t, dts, t_range_s=(0.5, 0.75))  # M = 2 < 3
    assert ei.value.diagnostics["min_blocks_eq18"] == 3
    with pytest.raises(UnobservableError, match=">= 2 IMUs"):
        InertialAlignment(t[:1], dts[:1])
    still = make_synthetic_rig(duration_s=3.0, noise=False, detections=False, camera_rates_hz=(), motion="no_rotation")
    t, dts, acc, Rs = _imu_lists(still)
    ia = InertialAlignment(t, dts, t_range_s=(0.3, 2.6))
    with pytest.raises(UnobservableError, match="unobservable") as ei:
        ia(still.so3, acc, Rs)
    assert "rotate" in str(ei.value) and "singular_values" in ei.value.diagnostics


@pytest.fixture(scope="module")
def tiny():
    """1.2 s, 50 Hz IMUs, one 20 Hz camera, and a coarse (0.1 s) spline: small enough for gradcheck."""
    sim = make_synthetic_rig(duration_s=1.4, imu_rate_hz=50.0, camera_rates_hz=(20.0,), noise=False,
                             detections=False, seed=3)
    t, g, _ = sim.rig.imus["imu0"].to_torch()
    spl, _ = fit_gyro_spline(t, g, dt_ns=100_000_000)
    return sim, spl


def test_inertial_alignment_gradcheck(tiny):
    sim, spl = tiny
    t, dts, acc, Rs = _imu_lists(sim)
    ia = InertialAlignment(t, dts, t_range_s=(0.1, 1.2), check=False)
    a1 = acc[1][20:28].clone().requires_grad_(True)
    f = lambda a: ia(spl, [acc[0], _replace_rows(acc[1], a, 20)], Rs).p_br_bi[1]  # noqa: E731
    assert torch.autograd.gradcheck(f, (a1,), eps=1e-6, atol=1e-5)
    delta = torch.zeros(6, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d: ia(_with_delta(spl, d), acc, Rs).p_br_bi[1], (delta,), eps=1e-6, atol=1e-5)
    R1 = Rs[1].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda r: ia(spl, acc, [Rs[0], r]).p_br_bi[1], (R1,), eps=1e-6, atol=1e-5)


def test_inertial_alignment_gradient_step_lowers_loss(rig_short_noisy):
    sim = rig_short_noisy
    t, dts, acc, Rs = _imu_lists(sim)
    ia = InertialAlignment(t, dts, t_range_s=(0.3, 9.6))
    a1 = acc[1].clone().requires_grad_(True)
    target = sim.p_br_bi["imu1"] + 0.01
    loss = (ia(sim.so3, [acc[0], a1], Rs).p_br_bi[1] - target).pow(2).sum()
    (g,) = torch.autograd.grad(loss, a1)
    with torch.no_grad():
        loss2 = (ia(sim.so3, [acc[0], a1 - 1e-1 * g / g.norm()], Rs).p_br_bi[1] - target).pow(2).sum()
    assert float(loss2) < float(loss.detach())


# ---------------------------------------------------------------------------------------- visual-inertial
def _via(sim, names=("imu0", "imu1"), cams=("cam0", "cam1"), **kw):
    t, dts, acc, Rs = _imu_lists(sim, names)
    via = VisualInertialAlignment(t, dts, [torch.as_tensor(sim.poses[c][0]) for c in cams],
                                  [sim.dt_cj_to_br[c] for c in cams], _spline_range(sim.so3), **kw)
    pw = [torch.as_tensor(sim.poses[c][2]) for c in cams]
    return via, acc, Rs, pw


def test_visual_inertial_alignment_accuracy(rig_short_clean, rig_short_noisy):
    for sim, tol_c, tol_g in ((rig_short_clean, 1e-6, 1e-5), (rig_short_noisy, 5e-3, 0.1)):
        via, acc, Rs, pw = _via(sim)
        if sim is rig_short_noisy:
            gen = torch.Generator().manual_seed(0)
            pw = [p + 2e-3 * torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in pw]
        with torch.no_grad():
            res = via(sim.so3, acc, Rs, pw)
        for j, c in enumerate(("cam0", "cam1")):
            assert float((res.p_br_cj[j] - sim.p_br_cj[c]).norm()) < tol_c
        assert float((res.p_br_bi[1] - sim.p_br_bi["imu1"]).norm()) < tol_c
        cos = float(res.gravity @ sim.gravity_w / (res.gravity.norm() * sim.gravity_w.norm()))
        assert math.degrees(math.acos(min(1.0, cos))) < tol_g
        assert abs(float(res.gravity.norm()) - 9.81) < 1e-9
        d = res.diagnostics
        assert d["condition_number"] > 1 and set(d["residual_rms_whitened"]) == {"cam0/imu0", "cam0/imu1",
                                                                               "cam1/imu0", "cam1/imu1"}


def test_visual_inertial_alignment_with_accel_bias(rig_short_clean):
    sim = rig_short_clean
    via, acc, Rs, pw = _via(sim, estimate_accel_bias=True)
    bias = torch.tensor([[0.05, -0.1, 0.08], [-0.04, 0.02, 0.1]], dtype=torch.float64)
    with torch.no_grad():
        res = via(sim.so3, [a + b for a, b in zip(acc, bias)], Rs, pw)
    assert torch.allclose(res.accel_bias, bias, atol=1e-6)
    assert float((res.p_br_cj[0] - sim.p_br_cj["cam0"]).norm()) < 1e-5


def test_visual_inertial_alignment_gradcheck_and_step(tiny):
    sim, spl = tiny
    via, acc, Rs, pw = _via(sim, names=("imu0",), cams=("cam0",), check=False, pad_s=0.05)
    ps = pw[0][6:11].clone().requires_grad_(True)
    f = lambda p: torch.cat([(r := via(spl, acc, Rs, [_replace_rows(pw[0], p, 6)])).p_br_cj[0], r.gravity])  # noqa: E731
    assert torch.autograd.gradcheck(f, (ps,), eps=1e-6, atol=1e-5)
    a0 = acc[0][20:25].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: via(spl, [_replace_rows(acc[0], a, 20)], Rs, pw).p_br_cj[0], (a0,),
                                    eps=1e-6, atol=1e-5)
    delta = torch.zeros(6, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d: via(_with_delta(spl, d), acc, Rs, pw).p_br_cj[0], (delta,),
                                    eps=1e-6, atol=1e-5)
    # a gradient step on the camera positions lowers a loss on the estimated lever arm
    p0 = pw[0].clone().requires_grad_(True)
    target = torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64)
    loss = (via(spl, acc, Rs, [p0]).p_br_cj[0] - target).pow(2).sum()
    (g,) = torch.autograd.grad(loss, p0)
    with torch.no_grad():
        loss2 = (via(spl, acc, Rs, [p0 - 1e-3 * g / g.norm()]).p_br_cj[0] - target).pow(2).sum()
    assert float(loss2) < float(loss.detach())


def test_visual_inertial_alignment_no_rotation_is_unobservable():
    sim = make_synthetic_rig(duration_s=4.0, noise=False, detections=False, motion="no_rotation")
    via, acc, Rs, pw = _via(sim)
    with pytest.raises(UnobservableError, match="unobservable") as ei:
        via(sim.so3, acc, Rs, pw)
    assert "std" in ei.value.diagnostics
