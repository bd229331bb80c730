"""Batched use: many independent small alignment problems at once with torch.func.vmap over the layers.

``align_imu_rotation``, ``InertialAlignment`` and ``VisualInertialAlignment`` run under ``torch.func.vmap``
(measured here, torch 2.13; details in docs/differentiable.md): under vmap they run a fixed number of
Gauss-Newton steps (no early stop on a Python number), turn a per-problem sample window into 0/1 weights,
and skip what needs Python numbers (observability checks, RMS diagnostics; ``diagnostics["batched"]``).
Check those on one problem (or afterwards on the outputs); the estimates are the same ops, so the batched
and the looped results agree to rounding.

This script, on B simulated rigs (``train_imu_correction.simulate_rig``; every rig has its own reference
spline, all on one knot grid):

1. R_br_bi and dt_bi_to_br of every rig: ``vmap`` of ``align_imu_rotation`` over (spline knots, gyro,
   dt_init) against a loop over the same layer, forward and forward + backward (gradients w.r.t. the gyro
   samples: checked by central differences in tests/examples/test_examples.py);
2. the lever arms: ``vmap`` of one ``InertialAlignment`` (its quadrature fixed at the batch's mean time
   offset, since a layer's sample weights are constructor buffers) over (spline knots, accelerometers,
   R_br_bi) against a loop, forward and forward + backward.

``torch.func.vmap`` over ``VisualInertialAlignment`` (camera positions and accelerometers batched) is
tested in tests/align/test_vmap_layers.py. ``smallest_eigenvector`` (and so ``solve_handeye_rotation``)
still has no vmap rule (a custom autograd.Function).

Run:  python examples/batched_alignment.py [--rigs 32] [--duration 6] [--device cpu|cuda]   (one CPU thread)

``--device``: the rigs are simulated on the CPU and moved there; the splines, both layers (vmapped and looped)
and the gradients run on it (a clear error where the device is not there).

Frames / units as in train_imu_correction.py: br reference IMU, bi IMU under test; rad, s, m.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass

import torch
from torch.func import vmap

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import train_imu_correction as tic  # noqa: E402  (the rig simulator of the training example)

from ekalibr_torch import ConfigError, resolve_device  # noqa: E402
from ekalibr_torch.align import InertialAlignment, align_imu_rotation  # noqa: E402
from ekalibr_torch.lie import so3_log  # noqa: E402
from ekalibr_torch.spline import SO3Spline  # noqa: E402

Tensor = torch.Tensor
F64 = torch.float64


@dataclass
class RigBatch:
    """B rigs stacked along dim 0 (same sample count and spline grid).

    knots: (B, n, 4) wxyz knot quaternions of each rig's gyro spline R_w_br (fixed, no graph).
    t0_ns, knot_ns, order: the common spline grid. t_ns: (N,) int64 stamps of bi (same on every rig).
    gyro: (B, N, 3) rad/s of bi. dt0: (B,) s, the starting time offsets (cross-correlation).
    window: (B, N) float 0/1, the samples the layer would use at dt0 (inside the spline, 0.1 s padding).
    """

    knots: Tensor
    t0_ns: int
    knot_ns: int
    order: int
    t_ns: Tensor
    gyro: Tensor
    dt0: Tensor
    window: Tensor


def stack_rigs(rigs: list, pad_s: float = 0.1) -> RigBatch:
    """Stack prepared rigs (``train_imu_correction.prepare``) whose splines share one grid."""
    s0 = rigs[0].spline
    for r in rigs:
        sp = r.spline
        if (sp.t0_ns, sp.dt_ns, sp.order, sp.num_knots) != (s0.t0_ns, s0.dt_ns, s0.order, s0.num_knots) or \
                not torch.equal(r.t_bi_ns, rigs[0].t_bi_ns):
            raise ValueError("stack_rigs: the rigs must share the spline grid and the sample stamps")
    t_ns = rigs[0].t_bi_ns
    dt0 = torch.tensor([r.dt_init for r in rigs], dtype=F64, device=t_ns.device)
    tq = t_ns.double()[None] * 1e-9 + dt0[:, None]
    window = ((tq >= s0.t_min_ns * 1e-9 + pad_s) & (tq < s0.t_max_ns * 1e-9 - pad_s)).to(F64)
    with torch.no_grad():
        knots = torch.stack([r.spline.knot_quaternions() for r in rigs])
    return RigBatch(knots, s0.t0_ns, s0.dt_ns, s0.order, t_ns, torch.stack([r.gyro_bi for r in rigs]), dt0, window)


def _spline(q: Tensor, batch: RigBatch) -> SO3Spline:
    """The reference spline of one rig from its knots (n, 4) (under vmap: that rig's slice)."""
    return SO3Spline(q, batch.t0_ns, batch.knot_ns, batch.order)


def batched_rotation_and_offset(batch: RigBatch, gyro: Tensor | None = None, iterations: int = 8):
    """vmap of ``align_imu_rotation`` over the rigs: (R_br_bi (B, 3, 3), dt_bi_to_br (B,))."""
    g = batch.gyro if gyro is None else gyro

    def one(q, gy, d0):
        R, dt, _ = align_imu_rotation(_spline(q, batch), batch.t_ns, gy, dt_init=d0, iterations=iterations)
        return R, dt

    return vmap(one)(batch.knots, g, batch.dt0)


def looped_rotation_and_offset(rigs: list, gyros: list | None = None, iterations: int = 8):
    """The library layer, one rig at a time: (R (B, 3, 3), dt (B,))."""
    out = [align_imu_rotation(r.spline, r.t_bi_ns, r.gyro_bi if gyros is None else gyros[i], dt_init=r.dt_init,
                              iterations=iterations) for i, r in enumerate(rigs)]
    return torch.stack([o[0] for o in out]), torch.stack([o[1] for o in out])


def common_inertial_layer(rigs: list, batch: RigBatch) -> InertialAlignment:
    """One InertialAlignment for every rig (shared stamps; quadrature at the batch's mean time offset)."""
    return tic.inertial_layer(rigs[0], float(batch.dt0.mean()), rigs[0].spline)


def batched_lever_arms(layer: InertialAlignment, batch: RigBatch, accel_br: Tensor, accel_bi: Tensor,
                       R_br_bi: Tensor) -> Tensor:
    """vmap of ``layer`` over the rigs: p_br_bi (B, 3) of bi. accel_*: (B, N, 3), R_br_bi (B, 3, 3)."""
    eye = torch.eye(3, dtype=F64, device=batch.knots.device)

    def one(q, a_r, a_i, R):
        return layer(_spline(q, batch), [a_r, a_i], [eye, R]).p_br_bi[1]

    return vmap(one)(batch.knots, accel_br, accel_bi, R_br_bi)


def looped_lever_arms(layer: InertialAlignment, rigs: list, accel_bi: list, R_br_bi: Tensor) -> Tensor:
    eye = torch.eye(3, dtype=F64, device=R_br_bi.device)
    return torch.stack([layer(r.spline, [r.accel_br, accel_bi[i]], [eye, R_br_bi[i]]).p_br_bi[1]
                        for i, r in enumerate(rigs)])


def _now() -> float:
    """Wall clock after the queued GPU work (CUDA kernels run asynchronously)."""
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return time.perf_counter()


def run(n_rigs: int = 32, duration_s: float = 6.0, rate_hz: float = 100.0, verbose: bool = True,
        device: str = "cpu") -> dict:
    say = print if verbose else (lambda *a, **k: None)
    dev = resolve_device(device, "--device")
    t = _now()
    rigs = [tic.prepare(tic.simulate_rig(1000 + i, duration_s, rate_hz, device=dev)) for i in range(n_rigs)]
    batch = stack_rigs(rigs)
    say(f"{n_rigs} rigs, {duration_s:g} s at {rate_hz:g} Hz on {dev} ({_now() - t:.1f} s to simulate)")
    out = {}
    # --- 1. rotation extrinsics and time offsets: vmap vs the layer in a loop
    with torch.no_grad():  # warm-up of both paths (first calls load kernels)
        batched_rotation_and_offset(batch)
        looped_rotation_and_offset(rigs[:1])
    t = _now()
    with torch.no_grad():
        R_b, dt_b = batched_rotation_and_offset(batch)
    out["seconds_vmap"] = _now() - t
    t = _now()
    with torch.no_grad():
        R_l, dt_l = looped_rotation_and_offset(rigs)
    out["seconds_loop"] = _now() - t
    out["max_rotation_diff_rad"] = float(so3_log(R_l.transpose(-1, -2) @ R_b).norm(dim=-1).max())
    out["max_dt_diff_s"] = float((dt_l - dt_b).abs().max())
    truth_R = torch.stack([r.R_br_bi for r in rigs])
    out["rms_rotation_error_deg"] = math.degrees(float(so3_log(truth_R.transpose(-1, -2) @ R_b).norm(dim=-1)
                                                       .pow(2).mean().sqrt()))
    say(f"rotation + offset, {n_rigs} rigs: vmap {out['seconds_vmap'] * 1e3:.0f} ms, loop over align_imu_rotation "
        f"{out['seconds_loop'] * 1e3:.0f} ms; max difference {out['max_rotation_diff_rad']:.2e} rad, "
        f"{out['max_dt_diff_s']:.2e} s; RMS error vs truth {out['rms_rotation_error_deg']:.3f} deg (the IMU has "
        f"the systematic error of train_imu_correction.py)")
    # gradients: one backward through the vmapped estimator vs one per rig through the layer
    g = batch.gyro.clone().requires_grad_(True)
    t = _now()
    R_b, dt_b = batched_rotation_and_offset(batch, g)
    (so3_log(truth_R.transpose(-1, -2) @ R_b).pow(2).sum() + dt_b.pow(2).sum()).backward()
    out["seconds_vmap_grad"] = _now() - t
    gl = [r.gyro_bi.clone().requires_grad_(True) for r in rigs]
    t = _now()
    R_l, dt_l = looped_rotation_and_offset(rigs, gl)
    (so3_log(truth_R.transpose(-1, -2) @ R_l).pow(2).sum() + dt_l.pow(2).sum()).backward()
    out["seconds_loop_grad"] = _now() - t
    g_loop = torch.stack([x.grad for x in gl])
    out["grad_rel_diff"] = float((g.grad - g_loop).norm() / g_loop.norm())
    say(f"  forward + backward: vmap {out['seconds_vmap_grad'] * 1e3:.0f} ms, loop {out['seconds_loop_grad'] * 1e3:.0f}"
        f" ms; gradients w.r.t. the gyro samples agree to {out['grad_rel_diff']:.1e} (relative)")
    # --- 2. lever arms: vmap of one InertialAlignment over the rigs vs a loop over it
    layer = common_inertial_layer(rigs, batch)
    acc_br = torch.stack([r.accel_br for r in rigs])
    acc_bi = torch.stack([r.accel_bi for r in rigs])
    R_fix = R_l.detach()
    with torch.no_grad():
        batched_lever_arms(layer, batch, acc_br, acc_bi, R_fix)  # warm-up (first calls load kernels)
        t = _now()
        p_b = batched_lever_arms(layer, batch, acc_br, acc_bi, R_fix)
        out["seconds_inertial_vmap"] = _now() - t
        t = _now()
        p_l = looped_lever_arms(layer, rigs, list(acc_bi), R_fix)
        out["seconds_inertial_loop"] = _now() - t
    out["max_lever_arm_diff_m"] = float((p_b - p_l).abs().max())
    out["rms_lever_arm_error_mm"] = 1e3 * float((p_b - torch.stack([r.p_br_bi for r in rigs])).norm(dim=-1)
                                                .pow(2).mean().sqrt())
    say(f"lever arms, {n_rigs} rigs: vmap of InertialAlignment {out['seconds_inertial_vmap'] * 1e3:.0f} ms, loop "
        f"{out['seconds_inertial_loop'] * 1e3:.0f} ms; max difference {out['max_lever_arm_diff_m']:.2e} m; RMS "
        f"error vs truth {out['rms_lever_arm_error_mm']:.2f} mm")
    a_b = acc_bi.clone().requires_grad_(True)
    t = _now()
    batched_lever_arms(layer, batch, acc_br, a_b, R_fix).pow(2).sum().backward()
    out["seconds_inertial_vmap_grad"] = _now() - t
    a_l = [a.clone().requires_grad_(True) for a in acc_bi]
    t = _now()
    looped_lever_arms(layer, rigs, a_l, R_fix).pow(2).sum().backward()
    out["seconds_inertial_loop_grad"] = _now() - t
    g_loop = torch.stack([x.grad for x in a_l])
    out["inertial_grad_rel_diff"] = float((a_b.grad - g_loop).norm() / g_loop.norm())
    say(f"  forward + backward: vmap {out['seconds_inertial_vmap_grad'] * 1e3:.0f} ms, loop "
        f"{out['seconds_inertial_loop_grad'] * 1e3:.0f} ms; gradients w.r.t. the accelerometer samples agree to "
        f"{out['inertial_grad_rel_diff']:.1e} (relative)")
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rigs", type=int, default=32)
    p.add_argument("--duration", type=float, default=6.0)
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu", help="cpu (default), cuda or cuda:N")
    a = p.parse_args(argv)
    try:
        resolve_device(a.device, "--device")
    except ConfigError as exc:
        p.error(str(exc))
    torch.set_num_threads(a.threads)
    return run(a.rigs, a.duration, a.rate, device=a.device)


if __name__ == "__main__":
    main(sys.argv[1:])
