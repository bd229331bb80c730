"""The examples (examples/*.py) in reduced size, and central-difference checks of every gradient they use.

Every check compares against an independent reference: the simulator's truth (calibration errors), central
differences of the very function that is differentiated (float64), or the library layer the example
re-implements (batched alignment).
"""
import math
import sys
from pathlib import Path

import pytest
import torch

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
sys.path.insert(0, str(EXAMPLES))

import batched_alignment as ba  # noqa: E402
import refine_end_to_end as e2e  # noqa: E402
import train_imu_correction as tic  # noqa: E402

from ekalibr_torch.testing import central_difference  # noqa: E402

F64 = torch.float64


def _assert_gradient_close(an: torch.Tensor, fd: torch.Tensor, rtol: float = 1e-4):
    """Norm-wise relative error < rtol, and every entry within rtol of the gradient's norm."""
    scale = float(fd.norm())
    assert scale > 0
    err = (an - fd).abs()
    assert float(err.norm()) / scale < rtol, f"relative error {float(err.norm()) / scale:.2e}"
    assert float(err.max()) / scale < rtol, f"worst entry {int(err.argmax())}: {float(err.max()) / scale:.2e}"


# ------------------------------------------------------------------------------------ train_imu_correction
@pytest.mark.slow
def test_training_through_calibration_halves_the_error():
    rep = tic.train(tic.Config.small(), verbose=False)
    for k in ("rotation_deg", "position_mm"):
        assert rep.errors_before[k] > 2.0 * rep.errors_after[k], (k, rep.errors_before[k], rep.errors_after[k])
    # the systematic error is far above the noise: the start is really biased (0.1 deg, 1 mm)
    assert rep.errors_before["rotation_deg"] > 0.1 and rep.errors_before["position_mm"] > 1.0
    assert rep.test_loss_after < rep.test_loss_before / 4
    assert rep.train_loss_after < rep.train_loss_before / 10
    assert all(math.isfinite(v) for v in rep.loss_curve)
    # the loss never saw the IMU model, yet the learned maps moved toward its exact inverse
    assert tic.correction_error(rep.correction) < 0.5 * tic.correction_error(None)


@pytest.mark.slow
def test_training_cli_and_adam_path():
    rep = tic.main(["--size", "small", "--optimizer", "adam", "--steps", "3", "--train-rigs", "2", "--test-rigs", "1"])
    assert len(rep.loss_curve) == 3 and rep.loss_curve[-1] < rep.loss_curve[0]


@pytest.mark.slow
def test_training_gradient_matches_central_differences():
    """d(mean calibration loss)/d(correction parameters): autograd through align_imu_rotation (unrolled
    Gauss-Newton) and InertialAlignment (closed form) vs central differences of the same function."""
    rigs = [tic.prepare(tic.simulate_rig(s, 4.0, 50.0)) for s in (7, 8)]
    corr = tic.ImuCorrection()
    names = [n for n, _ in corr.named_parameters()]
    shapes = [p.shape for p in corr.parameters()]
    x0 = 0.5 * torch.randn(sum(p.numel() for p in corr.parameters()), generator=torch.Generator().manual_seed(3),
                           dtype=F64)

    def loss_at(x):
        off = 0
        with torch.no_grad():
            for p in corr.parameters():
                p.copy_(x[off: off + p.numel()].reshape(p.shape))
                off += p.numel()
        return tic.batch_loss(rigs, corr)

    assert len(names) == 4 and [tuple(s) for s in shapes] == [(3, 3), (3,), (3, 3), (3,)]
    # a generic point, and the identity correction, where the rotation stage starts at its optimum (Kabsch at
    # the converged dt_init): the hard case for an unrolled derivative that stops early
    for x in (x0, torch.zeros_like(x0)):
        grads = torch.autograd.grad(loss_at(x), list(corr.parameters()))
        an = torch.cat([g.reshape(-1) for g in grads])
        with torch.no_grad():
            fd = central_difference(loss_at, x, 1e-5)
        _assert_gradient_close(an, fd)


# ----------------------------------------------------------------------------------------- refine_end_to_end
@pytest.mark.slow
def test_end_to_end_refinement_and_batch_resolve():
    rep = e2e.run(e2e.Config.small(), verbose=False)
    s, r, b = rep.start, rep.end_to_end, rep.batch
    assert s["rotation_deg"] == pytest.approx(2.0) and s["position_mm"] == pytest.approx(20.0)
    # the downstream loss fell, and with it the error against the simulator's truth and on unseen frames (the
    # lever arm is the weakly observed part: one 0.4 s held-out gap at this size)
    assert rep.loss_curve[-1] < rep.loss_curve[0] / 20
    assert r["held_out_rms_px"] < s["held_out_rms_px"] / 4 and r["test_rms_px"] < s["test_rms_px"] / 2
    assert r["rotation_deg"] < s["rotation_deg"] / 4 and r["position_mm"] < 0.75 * s["position_mm"]
    # the reference re-solve recovers the extrinsic (0.3 px detections)
    assert b["rotation_deg"] < 0.2 and b["position_mm"] < 2.0
    assert b["test_rms_px"] < s["test_rms_px"] / 4


@pytest.mark.slow
def test_end_to_end_gradient_matches_central_differences():
    """d(held-out loss)/d(extrinsic coordinates) through the batch solve's implicit gradients (exact Hessian)
    and the continuous-time reprojection vs central differences with re-solved inner problems."""
    from dataclasses import replace

    scene = e2e.simulate_scene(0, 3.0, 50.0, 15.0)
    R0, p0 = e2e.wrong_start(scene, e2e.Config.small())
    inner = e2e.TrajectoryProblem(scene, R0, p0)
    held = e2e.HeldOutReprojection(scene, inner.so3, inner.pos)
    assert scene.held_out.sum() >= 4 and scene.train.sum() >= 20
    # tight inner solves for the differences (their noise floor is ~1e-5 relative at this step)
    tight = replace(e2e.TIGHT, function_tolerance=0.0, parameter_tolerance=1e-18, gradient_tolerance=1e-13,
                    max_iterations=12)
    x0 = torch.tensor([0.3, -0.2, 0.5, 0.4, -0.1, 0.2], dtype=F64)
    with torch.no_grad():
        inner.solve(*e2e.extrinsic(R0, p0, x0), differentiable=False, config=replace(tight, max_iterations=60))

    def loss_at(x):
        R, p = e2e.extrinsic(R0, p0, x)
        return held(inner.solve(R, p, config=tight, differentiable=torch.is_grad_enabled()).values, R, p)

    x = x0.clone().requires_grad_(True)
    loss_at(x).backward()
    with torch.no_grad():
        fd = central_difference(loss_at, x0, 1e-2)  # 1e-4 rad / 1e-4 m
    _assert_gradient_close(x.grad, fd)


# ----------------------------------------------------------------------------------------- batched_alignment
@pytest.fixture(scope="module")
def small_batch():
    rigs = [tic.prepare(tic.simulate_rig(1000 + i, 4.0, 50.0)) for i in range(3)]
    return rigs, ba.stack_rigs(rigs)


@pytest.mark.slow
def test_batched_alignment_equals_the_layer(small_batch):
    rigs, batch = small_batch
    with torch.no_grad():
        R_b, dt_b = ba.batched_rotation_and_offset(batch)
        R_l, dt_l = ba.looped_rotation_and_offset(rigs)
    from ekalibr_torch.lie import so3_log

    assert float(so3_log(R_l.transpose(-1, -2) @ R_b).norm(dim=-1).max()) < 1e-10
    assert float((dt_l - dt_b).abs().max()) < 1e-12
    # and both are close to the truth up to the IMU's systematic error (~0.5 deg), far from a random rotation
    truth = torch.stack([r.R_br_bi for r in rigs])
    assert float(so3_log(truth.transpose(-1, -2) @ R_b).norm(dim=-1).max()) < math.radians(1.5)
    out = ba.run(n_rigs=3, duration_s=4.0, rate_hz=50.0, verbose=False)
    assert out["max_rotation_diff_rad"] < 1e-10 and out["grad_rel_diff"] < 1e-9
    # the lever arms: vmap of InertialAlignment equals the loop, values and gradients, and is near the truth
    assert out["max_lever_arm_diff_m"] < 1e-12 and out["inertial_grad_rel_diff"] < 1e-9
    assert out["rms_lever_arm_error_mm"] < 20.0


@pytest.mark.slow
def test_batched_alignment_gradient_matches_central_differences(small_batch):
    """d loss / d gyro through the vmapped estimator (and through the layer) vs central differences."""
    rigs, batch = small_batch
    w = torch.randn(len(rigs), 4, generator=torch.Generator().manual_seed(5), dtype=F64)

    def loss(R, dt):
        from ekalibr_torch.lie import so3_log

        truth = torch.stack([r.R_br_bi for r in rigs])
        e = so3_log(truth.transpose(-1, -2) @ R)
        return (w[:, :3] * e).sum() * 1e2 + (w[:, 3] * dt).sum() * 1e3

    # 4 random samples of each rig inside its window (those outside carry no gradient), in the full tensor
    gen = torch.Generator().manual_seed(6)
    rows = []
    for b in range(len(rigs)):
        inside = torch.nonzero(batch.window[b] > 0)[:, 0]
        rows.append(inside[torch.randperm(inside.numel(), generator=gen)[:4]])
    sub0 = torch.stack([batch.gyro[b, rows[b]] for b in range(len(rigs))]).reshape(-1)

    def full_gyro(sub):
        s = sub.reshape(len(rigs), -1, 3)
        return torch.stack([batch.gyro[b].index_put((rows[b],), s[b]) for b in range(len(rigs))])

    f_vmap = lambda sub: loss(*ba.batched_rotation_and_offset(batch, full_gyro(sub)))  # noqa: E731
    f_layer = lambda sub: loss(*ba.looped_rotation_and_offset(rigs, list(full_gyro(sub))))  # noqa: E731
    for f in (f_vmap, f_layer):
        with torch.no_grad():
            fd = central_difference(f, sub0, 1e-6)
        x = sub0.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(f(x), x)
        _assert_gradient_close(g, fd)


# ------------------------------------------------------------------------------------------------ --device
_ALL = ("ekalibr_torch/", "examples/")


def test_examples_thread_the_device():
    """After the (CPU, seeded) simulation every tensor the examples and the library make on their paths gets
    the requested device (a factory call without ``device=`` would stay on the CPU beside CUDA inputs): spline
    fits, both alignment layers vmapped and looped, the correction, the inner solves and their implicit
    gradients; outputs and gradients are on the device."""
    from ekalibr_torch.testing.device import UndevicedFactories

    dev = torch.device("cpu")
    rigs = [tic.simulate_rig(s, 4.0, 50.0, device=dev) for s in (1000, 1001)]
    scene = e2e.simulate_scene(0, 3.0, 50.0, 15.0, device=dev)
    with UndevicedFactories(_ALL) as rec:
        prepared = [tic.prepare(r) for r in rigs]
        corr = tic.ImuCorrection(device=dev)
        tic.batch_loss(prepared, corr).backward()
        batch = ba.stack_rigs(prepared)
        R_b, dt_b = ba.batched_rotation_and_offset(batch)
        layer = ba.common_inertial_layer(prepared, batch)
        p_b = ba.batched_lever_arms(layer, batch, torch.stack([r.accel_br for r in prepared]),
                                    torch.stack([r.accel_bi for r in prepared]), R_b)
        R0, p0 = e2e.wrong_start(scene, e2e.Config.small())
        inner = e2e.TrajectoryProblem(scene, R0, p0)
        held = e2e.HeldOutReprojection(scene, inner.so3, inner.pos)
        x = torch.zeros(6, dtype=F64, device=dev, requires_grad=True)
        e2e.downstream_loss(x, R0, p0, inner, held).backward()
    assert not rec.calls, f"tensors made without device= (they would not follow --device): {sorted(set(rec.calls))}"
    for t in (corr.gyro_matrix.grad, R_b, dt_b, p_b, x.grad, inner.poses.R_w_c, prepared[0].spline.q_ref):
        assert t.device == dev
    assert torch.isfinite(x.grad).all() and float(corr.gyro_matrix.grad.abs().sum()) > 0
    # the recorder does see a factory without a device in the examples (so the check above can fail)
    with UndevicedFactories(_ALL) as rec2:
        tic.ImuCorrection()
    assert rec2.calls and rec2.calls[0][2] == "zeros"


@pytest.mark.parametrize("example", [tic, ba, e2e], ids=["train_imu_correction", "batched_alignment",
                                                          "refine_end_to_end"])
def test_examples_refuse_a_device_that_is_not_there(example, capsys):
    """--device gpu0 / --device cuda without a GPU: argparse's usage error (exit 2) naming --device, no traceback."""
    bad = ["gpu0"] + ([] if torch.cuda.is_available() else ["cuda"])
    for d in bad:
        with pytest.raises(SystemExit) as exc:
            example.main(["--device", d])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "--device" in err and repr(d) in err, err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (no GPU on this machine)")
def test_examples_on_cuda_equal_cpu():
    out = {d: ba.run(n_rigs=2, duration_s=4.0, rate_hz=50.0, verbose=False, device=d) for d in ("cpu", "cuda")}
    assert out["cuda"]["max_rotation_diff_rad"] < 1e-10 and out["cuda"]["grad_rel_diff"] < 1e-9
    assert abs(out["cuda"]["rms_rotation_error_deg"] - out["cpu"]["rms_rotation_error_deg"]) < 1e-9
    assert abs(out["cuda"]["rms_lever_arm_error_mm"] - out["cpu"]["rms_lever_arm_error_mm"]) < 1e-6
    from dataclasses import replace

    small = replace(tic.Config.small(), train_rigs=2, test_rigs=1, steps=2)
    a, b = tic.train(small, verbose=False), tic.train(replace(small, device="cuda"), verbose=False)
    assert b.correction.gyro_bias.device.type == "cuda"
    assert abs(a.train_loss_after - b.train_loss_after) < 1e-6 * a.train_loss_before
    cfg = replace(e2e.Config.small(), iterations=2)
    ra, rb = e2e.run(cfg, verbose=False), e2e.run(replace(cfg, device="cuda"), verbose=False)
    assert abs(ra.end_to_end["rotation_deg"] - rb.end_to_end["rotation_deg"]) < 1e-6
    assert abs(ra.batch["position_mm"] - rb.batch["position_mm"]) < 1e-6
