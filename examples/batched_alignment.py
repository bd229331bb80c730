"""Batched use: many independent small alignment problems at once (leading batch dimension / torch.func.vmap).

What batches and what does not (measured here, torch 2.13; details in docs/differentiable.md):

* batch-native (leading dims): the ``lie`` functions, ``spline.so3_local_evaluate`` /
  ``rn_local_weights``, the camera functional cores;
* ``torch.func.vmap``: ``align.kabsch`` (not a leading dim: its einsum is written for (N, 3) inputs);
* per problem only (a Python loop): ``align_imu_rotation``, ``align_camera_rotation``, ``InertialAlignment``,
  ``VisualInertialAlignment`` and ``optim.solve`` convert tensors to Python numbers (observability checks,
  diagnostics, convergence tests: ``.item()`` is refused under vmap) and index with data-dependent masks
  (the valid-sample window, the quadrature's sample selection) written for one problem;
  ``smallest_eigenvector`` (and so ``solve_handeye_rotation``) has no vmap rule, and with a leading batch
  dim it silently returns a wrong vector (``vec[:, 0]`` instead of ``vec[..., 0]``).

This script shows the supported patterns on B simulated rigs (``train_imu_correction.simulate_rig``):

1. the rotation extrinsic R_br_bi and time offset dt_bi_to_br of B rigs by the estimator of
   ``align_imu_rotation`` (Kabsch, then Gauss-Newton on omega_bi = R_br_bi^T omega_br(t + dt)) written once
   for *one* rig from batch-safe primitives (``kabsch``, ``so3_local_evaluate``, ``hat``, ``so3_exp``, a fixed
   number of iterations, no ``.item()``), then ``torch.func.vmap``-ed over the rigs. It is checked against a
   loop over the library layer (same answer) and is differentiable (gradients checked by central differences
   in tests/test_examples.py, and equal to the layer's);
2. the lever arms by a loop over ``InertialAlignment`` (the per-problem layer), timed.

Run:  python examples/batched_alignment.py [--rigs 32] [--duration 6]   (one CPU thread)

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

from ekalibr_torch.align import align_imu_rotation, kabsch  # noqa: E402
from ekalibr_torch.lie import hat, so3_exp, so3_log  # noqa: E402
from ekalibr_torch.spline import so3_local_evaluate  # noqa: E402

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
    dt0 = torch.tensor([r.dt_init for r in rigs], dtype=F64)
    tq = t_ns.double()[None] * 1e-9 + dt0[:, None]
    window = ((tq >= s0.t_min_ns * 1e-9 + pad_s) & (tq < s0.t_max_ns * 1e-9 - pad_s)).to(F64)
    with torch.no_grad():
        knots = torch.stack([r.spline.knot_quaternions() for r in rigs])
    return RigBatch(knots, s0.t0_ns, s0.dt_ns, s0.order, t_ns, torch.stack([r.gyro_bi for r in rigs]), dt0, window)


def spline_rates(knots: Tensor, t0_ns: int, knot_ns: int, t_ns: Tensor, dt: Tensor):
    """omega_b, alpha_b (N, 3) of ONE spline (knots (n, 4)) at t + dt (dt 0-d, differentiable).

    The segment index is integer arithmetic (no gradient); u carries the gradient of dt. Written without
    Python control flow on values, so it runs under vmap (batched knots and dt)."""
    n, k = knots.shape[0], 4
    x = ((t_ns - t0_ns).double() * 1e-9 + dt) / (knot_ns * 1e-9)
    s = torch.floor(x.detach()).long().clamp(0, n - k)
    u = x - s.double()
    idx = s[:, None] + torch.arange(k)[None, :]  # (N, k)
    _, omega, alpha = so3_local_evaluate(knots[idx], u, knot_ns * 1e-9, derivatives=2)
    return omega, alpha


def rotation_and_offset(knots: Tensor, gyro: Tensor, window: Tensor, dt0: Tensor, t_ns: Tensor, t0_ns: int,
                        knot_ns: int, iterations: int = 8) -> tuple[Tensor, Tensor]:
    """R_br_bi (3, 3) and dt_bi_to_br 0-d [s] of ONE rig: ``align_imu_rotation``'s estimator.

    Kabsch on (gyro, omega_br(t + dt0)) over the window, then ``iterations`` Gauss-Newton steps on
    r = R^T omega_br(t + dt) - gyro in (R <- R Exp(phi), dt), window-weighted. Args: knots (n, 4) of the
    reference spline, gyro (N, 3) rad/s, window (N,) 0/1, dt0 0-d s, t_ns (N,) int64. Differentiable w.r.t.
    gyro (and knots, dt0) through the unrolled steps; vmap over (knots, gyro, window, dt0).
    """
    with torch.no_grad():
        w0, _ = spline_rates(knots, t0_ns, knot_ns, t_ns, dt0)
    R = kabsch(gyro, w0, window)
    dt = dt0
    for _ in range(iterations):  # a fixed count: converged well before 8 (the layer stops at |dx| < 1e-12)
        w, a = spline_rates(knots, t0_ns, knot_ns, t_ns, dt)
        pred = w @ R  # R^T omega per row
        r = (pred - gyro) * window[:, None]
        jac = torch.cat([hat(pred), (a @ R)[..., None]], dim=-1) * window[:, None, None]  # (N, 3, 4)
        jac = jac.reshape(-1, 4)
        dx = -torch.linalg.solve(jac.T @ jac, jac.T @ r.reshape(-1))
        R = R @ so3_exp(dx[:3])
        dt = dt + dx[3]
    return R, dt


def batched_rotation_and_offset(batch: RigBatch, gyro: Tensor | None = None, iterations: int = 8):
    """vmap of :func:`rotation_and_offset` over the rigs: (R_br_bi (B, 3, 3), dt_bi_to_br (B,))."""
    g = batch.gyro if gyro is None else gyro

    def one(q, gy, win, d0):
        return rotation_and_offset(q, gy, win, d0, batch.t_ns, batch.t0_ns, batch.knot_ns, iterations)

    return vmap(one)(batch.knots, g, batch.window, batch.dt0)


def looped_rotation_and_offset(rigs: list, gyros: list | None = None):
    """The library layer, one rig at a time: (R (B, 3, 3), dt (B,))."""
    out = [align_imu_rotation(r.spline, r.t_bi_ns, r.gyro_bi if gyros is None else gyros[i], dt_init=r.dt_init)
           for i, r in enumerate(rigs)]
    return torch.stack([o[0] for o in out]), torch.stack([o[1] for o in out])


def vmap_refusals(rig) -> dict:
    """The layers under vmap: {layer: the exception's first line} (what a user would hit)."""
    out = {}
    g2 = torch.stack([rig.gyro_bi, rig.gyro_bi])
    a2 = torch.stack([rig.accel_bi, rig.accel_bi])
    eye = torch.eye(3, dtype=F64)
    trials = {
        "align_imu_rotation": lambda: vmap(lambda g: align_imu_rotation(rig.spline, rig.t_bi_ns, g,
                                                                        dt_init=rig.dt_init)[0])(g2),
        "InertialAlignment": lambda: vmap(lambda a: rig.inertial(rig.spline, [rig.accel_br, a],
                                                                 [eye, rig.R_br_bi]).p_br_bi)(a2),
    }
    for name, fn in trials.items():
        try:
            fn()
            out[name] = "ok"
        except Exception as exc:  # noqa: BLE001 - reported, not handled
            out[name] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:110]}"
    return out


def run(n_rigs: int = 32, duration_s: float = 6.0, rate_hz: float = 100.0, verbose: bool = True) -> dict:
    say = print if verbose else (lambda *a, **k: None)
    t = time.perf_counter()
    rigs = [tic.prepare(tic.simulate_rig(1000 + i, duration_s, rate_hz)) for i in range(n_rigs)]
    batch = stack_rigs(rigs)
    say(f"{n_rigs} rigs, {duration_s:g} s at {rate_hz:g} Hz ({time.perf_counter() - t:.1f} s to simulate)")
    out = {}
    # --- 1. rotation extrinsics and time offsets: vmap vs the layer in a loop
    with torch.no_grad():  # warm-up of both paths (first calls load kernels)
        batched_rotation_and_offset(batch)
        looped_rotation_and_offset(rigs[:1])
    t = time.perf_counter()
    with torch.no_grad():
        R_b, dt_b = batched_rotation_and_offset(batch)
    out["seconds_vmap"] = time.perf_counter() - t
    t = time.perf_counter()
    with torch.no_grad():
        R_l, dt_l = looped_rotation_and_offset(rigs)
    out["seconds_loop"] = time.perf_counter() - t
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
    t = time.perf_counter()
    R_b, dt_b = batched_rotation_and_offset(batch, g)
    (so3_log(truth_R.transpose(-1, -2) @ R_b).pow(2).sum() + dt_b.pow(2).sum()).backward()
    out["seconds_vmap_grad"] = time.perf_counter() - t
    gl = [r.gyro_bi.clone().requires_grad_(True) for r in rigs]
    t = time.perf_counter()
    R_l, dt_l = looped_rotation_and_offset(rigs, gl)
    (so3_log(truth_R.transpose(-1, -2) @ R_l).pow(2).sum() + dt_l.pow(2).sum()).backward()
    out["seconds_loop_grad"] = time.perf_counter() - t
    g_loop = torch.stack([x.grad for x in gl])
    out["grad_rel_diff"] = float((g.grad - g_loop).norm() / g_loop.norm())
    say(f"  forward + backward: vmap {out['seconds_vmap_grad'] * 1e3:.0f} ms, loop {out['seconds_loop_grad'] * 1e3:.0f}"
        f" ms; gradients w.r.t. the gyro samples agree to {out['grad_rel_diff']:.1e} (relative)")
    # --- 2. lever arms: the per-problem InertialAlignment in a loop
    eye = torch.eye(3, dtype=F64)
    t = time.perf_counter()
    with torch.no_grad():
        p = torch.stack([r.inertial(r.spline, [r.accel_br, r.accel_bi], [eye, R_l[i].detach()]).p_br_bi[1]
                         for i, r in enumerate(rigs)])
    out["seconds_inertial_loop"] = time.perf_counter() - t
    say(f"lever arms, loop over InertialAlignment: {out['seconds_inertial_loop'] * 1e3:.0f} ms for {n_rigs} rigs "
        f"({out['seconds_inertial_loop'] / n_rigs * 1e3:.1f} ms each); RMS error vs truth "
        f"{1e3 * float((p - torch.stack([r.p_br_bi for r in rigs])).norm(dim=-1).pow(2).mean().sqrt()):.2f} mm")
    out["vmap_refusals"] = vmap_refusals(rigs[0])
    for k, v in out["vmap_refusals"].items():
        say(f"vmap over {k}: {v}")
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rigs", type=int, default=32)
    p.add_argument("--duration", type=float, default=6.0)
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    return run(a.rigs, a.duration, a.rate)


if __name__ == "__main__":
    main(sys.argv[1:])
