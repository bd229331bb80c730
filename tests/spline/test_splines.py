"""Splines against independent references: scipy BSpline, central time differences, geodesic
interpolation, gradcheck, fits to known trajectories, and the CTraj knots of the shared benchmark."""
import numpy as np
import pytest
import torch

from ekalibr_torch.errors import InvalidValueError, OutOfRangeError, ShapeError
from ekalibr_torch.lie import quat_to_matrix, quat_xyzw_to_wxyz, so3_exp, so3_log
from ekalibr_torch.spline import (
    RnSpline,
    SO3Spline,
    blending_matrix,
    cumulative_blending_matrix,
    fit_rn_spline,
    fit_so3_spline,
    rn_local_weights,
    set_backend,
    get_backend,
    so3_local_evaluate,
)
from ekalibr_torch.testing import rotation_angle_error

DT_NS = 50_000_000  # 0.05 s


def _random_so3(n, gen, order=4, scale=0.6):
    phi = torch.cumsum(torch.randn(n, 3, dtype=torch.float64, generator=gen) * scale, dim=0)
    return SO3Spline(so3_exp(phi), 0, DT_NS, order)


def _interior_times(spline, n, gen):
    """Query times away from segment boundaries (time differences would straddle a kink there)."""
    seg = torch.randint(0, spline.num_segments, (n,), generator=gen)
    u = 0.1 + 0.8 * torch.rand(n, dtype=torch.float64, generator=gen)
    return (seg.double() + u) * spline.dt_s


def test_cubic_blending_matrix_matches_closed_form():
    u = np.linspace(0, 1, 7)
    U = np.stack([u ** i for i in range(4)], -1)
    b = U @ blending_matrix(4)
    ref = np.stack([(1 - u) ** 3 / 6, (3 * u ** 3 - 6 * u ** 2 + 4) / 6, (-3 * u ** 3 + 3 * u ** 2 + 3 * u + 1) / 6,
                    u ** 3 / 6], -1)
    np.testing.assert_allclose(b, ref, atol=1e-15)
    bc = U @ cumulative_blending_matrix(4)
    ref_c = np.stack([np.ones_like(u), (5 + 3 * u - 3 * u ** 2 + u ** 3) / 6, (1 + 3 * u + 3 * u ** 2 - 2 * u ** 3) / 6,
                      u ** 3 / 6], -1)
    np.testing.assert_allclose(bc, ref_c, atol=1e-15)


@pytest.mark.parametrize("order", [2, 3, 4, 5, 6])
def test_rn_spline_equals_scipy_bspline(order, gen):
    knots = torch.randn(30, 3, dtype=torch.float64, generator=gen)
    spl = RnSpline(knots, 123_000_000, DT_NS, order)
    t = spl.t_min_ns * 1e-9 + torch.rand(500, dtype=torch.float64, generator=gen) * (spl.t_max_ns - spl.t_min_ns) * 1e-9
    ref = spl.to_scipy()
    vals = spl.evaluate_all(t, max_derivative=2)
    for n in range(min(3, order)):
        np.testing.assert_allclose(vals[n].detach().numpy(), ref(t.numpy(), nu=n), rtol=1e-12, atol=1e-12 / spl.dt_s ** n)


@pytest.mark.parametrize("order", [3, 4, 5])
def test_rn_derivatives_are_time_differences(order, gen):
    spl = RnSpline(torch.randn(40, 2, dtype=torch.float64, generator=gen), 0, DT_NS, order)
    t = _interior_times(spl, 200, gen)
    h = 1e-6
    for n in range(order - 1):
        d_n = lambda tt: spl.evaluate(tt, derivative=n).detach()  # noqa: E731
        num = (d_n(t + h) - d_n(t - h)) / (2 * h)
        ana = spl.evaluate(t, derivative=n + 1).detach()
        rel = (num - ana).norm() / ana.norm()
        assert rel < 1e-6, (n, float(rel))


@pytest.mark.parametrize("order", [3, 4, 5])
def test_so3_angular_velocity_and_acceleration_are_time_differences(order, gen):
    spl = _random_so3(30, gen, order)
    t = _interior_times(spl, 200, gen)
    h = 1e-6
    ev = spl.evaluate(t, derivatives=2)
    r_p, r_m = spl.rotation(t + h), spl.rotation(t - h)
    w_num = so3_log(r_m.transpose(-1, -2) @ r_p) / (2 * h)  # body rate, O(h^2)
    rel_w = (w_num - ev.omega_b).norm() / ev.omega_b.norm()
    assert rel_w < 1e-6, float(rel_w)
    a_num = (spl.evaluate(t + h, derivatives=1).omega_b - spl.evaluate(t - h, derivatives=1).omega_b) / (2 * h)
    rel_a = (a_num - ev.alpha_b).norm() / ev.alpha_b.norm()
    assert rel_a < 1e-6, float(rel_a)


def test_order2_so3_spline_is_geodesic_interpolation(gen):
    r_knots = so3_exp(torch.randn(10, 3, dtype=torch.float64, generator=gen))
    spl = SO3Spline(r_knots, 0, DT_NS, order=2)
    t = torch.rand(300, dtype=torch.float64, generator=gen) * (spl.num_segments * spl.dt_s)
    s = torch.floor(t / spl.dt_s).long()
    u = t / spl.dt_s - s
    r0, r1 = r_knots[s], r_knots[s + 1]
    ref = r0 @ so3_exp(u[:, None] * so3_log(r0.transpose(-1, -2) @ r1))
    np.testing.assert_allclose(spl.rotation(t).detach().numpy(), ref.numpy(), atol=1e-13)


def test_int_ns_and_float_seconds_queries_agree(gen):
    spl = _random_so3(20, gen)
    t_ns = torch.randint(0, spl.t_max_ns, (100,), generator=gen)
    a = spl.evaluate(t_ns, derivatives=2)
    b = spl.evaluate(t_ns.double() * 1e-9, derivatives=2)
    np.testing.assert_allclose(a.R.detach().numpy(), b.R.detach().numpy(), atol=1e-12)
    np.testing.assert_allclose(a.omega_b.detach().numpy(), b.omega_b.detach().numpy(), atol=1e-9)
    assert torch.equal(a.first_index, torch.div(t_ns, DT_NS, rounding_mode="floor"))


def test_time_offset_shifts_query(gen):
    spl = _random_so3(20, gen)
    t = torch.linspace(0.1, 0.6, 11, dtype=torch.float64)
    np.testing.assert_allclose(spl.rotation(t, offset_s=0.0123).detach().numpy(),
                               spl.rotation(t + 0.0123).detach().numpy(), atol=1e-13)
    rn = RnSpline(torch.randn(20, 3, dtype=torch.float64, generator=gen), 0, DT_NS)
    np.testing.assert_allclose(rn.evaluate(t, offset_s=-0.02).detach().numpy(), rn.evaluate(t - 0.02).detach().numpy(),
                               atol=1e-13)


def test_gradcheck_wrt_knots_and_time_offset(gen):
    so3 = _random_so3(8, gen)
    rn = RnSpline(torch.randn(8, 3, dtype=torch.float64, generator=gen), 0, DT_NS)
    t = torch.tensor([0.031, 0.122, 0.207], dtype=torch.float64)
    delta = (0.1 * torch.randn(8, 3, dtype=torch.float64, generator=gen)).requires_grad_(True)
    off = torch.tensor(0.004, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d, o: _so3_outputs(so3, d, o, t), (delta, off), eps=1e-7, atol=1e-6)
    knots = rn.knots.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda k, o: _rn_outputs(rn, k, o, t), (knots, off), eps=1e-7, atol=1e-6)


class _EvalWrap(torch.nn.Module):
    def __init__(self, spl):
        super().__init__()
        self.spl = spl

    def forward(self, t, off):
        ev = self.spl.evaluate(t, offset_s=off, derivatives=2)
        return ev.R, ev.omega_b, ev.alpha_b


def _so3_outputs(spl, delta, off, t):
    return torch.func.functional_call(_EvalWrap(spl), {"spl.delta": delta}, (t, off))


def _rn_outputs(spl, knots, off, t):
    return torch.func.functional_call(_RnWrap(spl), {"spl.knots": knots}, (t, off))


class _RnWrap(torch.nn.Module):
    def __init__(self, spl):
        super().__init__()
        self.spl = spl

    def forward(self, t, off):
        return tuple(self.spl.evaluate_all(t, offset_s=off, max_derivative=2))


def test_gradients_at_identity_knots_are_finite_and_correct():
    """Identity knots (the usual initial state) are the singular point of Log between knots."""
    spl = SO3Spline.from_range(0, 400_000_000, DT_NS)
    t = torch.tensor([0.05, 0.17], dtype=torch.float64)
    delta = torch.zeros_like(spl.delta).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda d: _so3_outputs(spl, d, None, t), (delta,), eps=1e-7, atol=1e-6)


def test_local_evaluation_equals_module(gen):
    spl = _random_so3(20, gen)
    t = torch.rand(50, dtype=torch.float64, generator=gen) * spl.num_segments * spl.dt_s
    ev = spl.evaluate(t, derivatives=2)
    s, u = spl.segment(t)
    q = spl.knot_quaternions()[s[:, None] + torch.arange(4)]
    r, w, a = so3_local_evaluate(q, u, spl.dt_s, derivatives=2)
    np.testing.assert_allclose(r.detach().numpy(), ev.R.detach().numpy(), atol=1e-13)
    np.testing.assert_allclose(w.detach().numpy(), ev.omega_b.detach().numpy(), atol=1e-10)
    np.testing.assert_allclose(a.detach().numpy(), ev.alpha_b.detach().numpy(), atol=1e-8)
    rn = RnSpline(torch.randn(20, 3, dtype=torch.float64, generator=gen), 0, DT_NS)
    wts = rn_local_weights(u, 4, rn.dt_s, derivative=2)
    ref = (wts[:, :, None] * rn.knots[s[:, None] + torch.arange(4)]).sum(1)
    np.testing.assert_allclose(ref.detach().numpy(), rn.evaluate(t, derivative=2).detach().numpy(), atol=1e-10)


def test_retract_keeps_the_curve_and_delta_is_on_group(gen):
    spl = _random_so3(12, gen)
    t = torch.linspace(0.0, 0.4, 9, dtype=torch.float64)
    with torch.no_grad():
        spl.delta.copy_(0.3 * torch.randn(12, 3, dtype=torch.float64, generator=gen))
    before = spl.rotation(t).detach()
    spl.retract_()
    assert float(spl.delta.detach().abs().max()) == 0.0
    np.testing.assert_allclose(spl.rotation(t).detach().numpy(), before.numpy(), atol=1e-13)
    q = spl.q_ref
    np.testing.assert_allclose(q.norm(dim=-1).numpy(), np.ones(12), atol=1e-15)


def test_fit_recovers_smooth_rotation_60s():
    t = torch.arange(0, 60_000_000_000, 40_000_000)  # 25 Hz samples
    ts = t.double() * 1e-9
    phi = torch.stack([0.9 * torch.sin(0.7 * ts), 0.5 * torch.cos(1.1 * ts + 0.3), 1.2 * torch.sin(0.4 * ts + 1)], -1)
    r = so3_exp(phi)
    spl = fit_so3_spline(t, r, 0, DT_NS, iterations=4)
    err = rotation_angle_error(spl.rotation(t).detach(), r)
    assert float(err.pow(2).mean().sqrt()) < 1e-4
    # the fitted rates follow the analytic ones: omega_b = J_r(phi) phi_dot
    from ekalibr_torch.lie import so3_right_jacobian
    phid = torch.stack([0.63 * torch.cos(0.7 * ts), -0.55 * torch.sin(1.1 * ts + 0.3), 0.48 * torch.cos(0.4 * ts + 1)], -1)
    w_true = (so3_right_jacobian(phi) @ phid[..., None])[..., 0]
    w = spl.evaluate(t[10:-10], derivatives=1).omega_b.detach()
    assert float((w - w_true[10:-10]).norm(dim=-1).pow(2).mean().sqrt()) < 1e-3


def test_fit_rn_spline_reproduces_samples(gen):
    spl_true = RnSpline(torch.randn(30, 3, dtype=torch.float64, generator=gen), 0, DT_NS)
    t = torch.arange(0, spl_true.t_max_ns, 5_000_000)
    fit = fit_rn_spline(t, spl_true.evaluate(t).detach(), 0, DT_NS, n_knots=30)
    np.testing.assert_allclose(fit.knots.detach().numpy(), spl_true.knots.detach().numpy(), atol=1e-8)


def test_from_range_covers_end_inclusive():
    spl = RnSpline.from_range(1_000, 1_000 + 2 * DT_NS, DT_NS)
    assert spl.t_min_ns == 1_000 and spl.t_max_ns > 1_000 + 2 * DT_NS
    spl.evaluate(torch.tensor([1_000 + 2 * DT_NS]))  # no error
    so3 = SO3Spline.from_range(0, 10 * DT_NS, DT_NS, order=3)
    assert so3.num_knots == 13
    np.testing.assert_allclose(so3.rotation(torch.tensor([0.1])).detach().numpy()[0], np.eye(3), atol=1e-15)


def test_out_of_range_error_names_time_range_and_knots():
    spl = SO3Spline.from_range(0, 1_000_000_000, DT_NS)
    with pytest.raises(OutOfRangeError, match=r"query time 1\.5.*valid range \[0\.0+, 1\.05.*24 knots"):
        spl.rotation(torch.tensor([0.2, 1.5], dtype=torch.float64))
    with pytest.raises(OutOfRangeError, match="RnSpline"):
        RnSpline.from_range(0, 1_000_000_000, DT_NS).evaluate(torch.tensor([-5]))
    with pytest.raises(OutOfRangeError):
        spl.rotation(torch.tensor([1.0], dtype=torch.float64), offset_s=0.2)


def test_bad_input_raises_typed_errors():
    with pytest.raises(ShapeError, match=r"RnSpline.knots.*\(n >= 4, d\)"):
        RnSpline(torch.zeros(3, 2), 0, DT_NS)
    with pytest.raises(InvalidValueError, match="NaN"):
        RnSpline(torch.full((5, 3), float("nan")), 0, DT_NS)
    with pytest.raises(InvalidValueError, match="dt_ns must be a positive"):
        RnSpline(torch.zeros(5, 3), 0, 0)
    with pytest.raises(InvalidValueError, match="order must be an integer >= 2"):
        SO3Spline.from_range(0, 10, DT_NS, order=1)
    with pytest.raises(ShapeError, match=r"SO3Spline.knots: expected \(n, 3, 3\)"):
        SO3Spline(torch.zeros(5, 3), 0, DT_NS)
    with pytest.raises(InvalidValueError, match="NaN"):
        SO3Spline(torch.full((5, 4), float("nan")), 0, DT_NS)
    spl = SO3Spline.from_range(0, 10 * DT_NS, DT_NS)
    with pytest.raises(InvalidValueError, match="NaN"):
        spl.rotation(torch.tensor([float("nan")], dtype=torch.float64))
    with pytest.raises(ShapeError, match=r"shape \(N,\)"):
        spl.rotation(torch.zeros(2, 2, dtype=torch.float64))
    with pytest.raises(InvalidValueError, match="offset_s"):
        spl.rotation(torch.tensor([0.1], dtype=torch.float64), offset_s=float("inf"))


def test_float32_evaluation(gen):
    spl64 = _random_so3(20, gen)
    spl32 = SO3Spline(spl64.knot_quaternions().detach().float(), 0, DT_NS)
    t = torch.randint(0, spl64.t_max_ns, (100,), generator=gen)
    e64, e32 = spl64.evaluate(t), spl32.evaluate(t)
    assert e32.R.dtype == torch.float32
    np.testing.assert_allclose(e32.R.detach().numpy(), e64.R.detach().numpy(), atol=1e-5)


@pytest.mark.slow
def test_compiled_kernels_match_eager(gen):
    """The torch.compile backend gives the same numbers as eager (skipped if compilation is impossible)."""
    spl = _random_so3(40, gen)
    rn = RnSpline(torch.randn(40, 3, dtype=torch.float64, generator=gen), 0, DT_NS)
    t = torch.randint(0, spl.t_max_ns, (2000,), generator=gen)
    old = get_backend()
    try:
        set_backend("eager")
        ref = spl.evaluate(t, derivatives=2)
        ref_rn = rn.evaluate_all(t, max_derivative=2)
        set_backend("compiled")
        with torch.no_grad():
            got = spl.evaluate(t, derivatives=2)
            got_rn = rn.evaluate_all(t, max_derivative=2)
    finally:
        set_backend(old)
    np.testing.assert_allclose(got.R.numpy(), ref.R.detach().numpy(), atol=1e-13)
    np.testing.assert_allclose(got.omega_b.numpy(), ref.omega_b.detach().numpy(), rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(got.alpha_b.numpy(), ref.alpha_b.detach().numpy(), rtol=1e-10, atol=1e-9)
    for a, b in zip(got_rn, ref_rn):
        np.testing.assert_allclose(a.numpy(), b.detach().numpy(), rtol=1e-12, atol=1e-10)


def test_ctraj_reference_knots_reproduce_reference_accuracy(bench_dir):
    """Item 1 of ../shared/bench/README.md: CTraj's knots in our splines give CTraj's accuracy figures."""
    prob = np.load(bench_dir / "spline_fit_problem.npz")
    ref = np.load(bench_dir / "reference_knots.npz")
    q = quat_xyzw_to_wxyz(torch.as_tensor(ref["dogleg_b_q_xyzw"]))
    so3 = SO3Spline(q, 0, DT_NS, 4)
    pos = RnSpline(torch.as_tensor(ref["dogleg_b_p"]), 0, DT_NS, 4)
    t = torch.as_tensor(prob["t_gt"])
    with torch.no_grad():
        ev = so3.evaluate(t, derivatives=1)
        p = pos.evaluate(t)
    r_gt = quat_to_matrix(quat_xyzw_to_wxyz(torch.as_tensor(prob["gt_q_xyzw"])))
    rot_rms = float(rotation_angle_error(ev.R, r_gt).pow(2).mean().sqrt()) * 180 / np.pi
    pos_rms = float((p - torch.as_tensor(prob["gt_p"])).norm(dim=-1).pow(2).mean().sqrt()) * 1e3
    w_rms = float((ev.omega_b - torch.as_tensor(prob["gt_omega_b"])).norm(dim=-1).pow(2).mean().sqrt())
    assert rot_rms == pytest.approx(0.0117, abs=0.00015)
    assert pos_rms == pytest.approx(0.585, abs=0.0015)
    assert w_rms == pytest.approx(0.00095, abs=0.00002)
