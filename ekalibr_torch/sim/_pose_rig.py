"""The simulator's pose-level rig for the alignment tests and benchmark (no rendering: the library's own models).

The ground truth is a smooth SO3Spline / RnSpline pair (knots from sums of sinusoids, 0.02 s spacing) of
the reference IMU ``br`` in the board frame ``w``. IMU samples come from :func:`predict_gyro` /
:func:`predict_accel` (eKalibr's G and A models, identity intrinsics, no bias) plus white noise; camera
poses T_w_cj(t) = T_w_br(t + dt_cj) T_br_cj, optionally as PinholeRadtan detections of a planar board
with pixel noise (then recovered by PnP in the initialiser).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ekalibr_torch.data import GridDetections, ImuSamples, RigData
from ekalibr_torch.lie import so3_exp
from ekalibr_torch.sensors import PinholeRadtan, predict_accel, predict_gyro
from ekalibr_torch.spline import RnSpline, SO3Spline

SIGMA_G = 1.87e-4  # rad/s/sqrt(Hz) (eKalibr dataset configs)
SIGMA_A = 1.86e-3  # m/s^2/sqrt(Hz)


@dataclass
class SyntheticRig:
    """A simulated recording and its ground truth (all extrinsics in the reference IMU frame br)."""

    rig: RigData
    so3: SO3Spline
    pos: RnSpline
    gravity_w: torch.Tensor
    R_br_bi: dict = field(default_factory=dict)
    p_br_bi: dict = field(default_factory=dict)
    dt_bi_to_br: dict = field(default_factory=dict)
    R_br_cj: dict = field(default_factory=dict)
    p_br_cj: dict = field(default_factory=dict)
    dt_cj_to_br: dict = field(default_factory=dict)
    cameras: dict = field(default_factory=dict)
    poses: dict = field(default_factory=dict)  # name -> (t_ns (P,), R_w_c (P,3,3), p_w_c (P,3)) numpy


def _motion(t: np.ndarray, kind: str, rng: np.random.Generator, rot_amp: float, pos_amp: float):
    """Rotation vectors (n, 3) and positions (n, 3) of smooth motion at times t (s)."""
    n = t.shape[0]
    phi = np.zeros((n, 3))
    pos = np.zeros((n, 3))
    freqs_r = np.array([[0.31, 0.73, 1.13], [0.43, 0.91, 1.27], [0.37, 0.61, 1.41]])
    freqs_p = np.array([[0.23, 0.53, 0.97], [0.29, 0.67, 1.07], [0.19, 0.47, 0.83]])
    ph = rng.uniform(0, 2 * np.pi, size=(2, 3, 3))
    for ax in range(3):
        for h in range(3):
            if kind == "full":
                phi[:, ax] += rot_amp / (h + 1) * np.sin(2 * np.pi * freqs_r[ax, h] * t + ph[0, ax, h])
            pos[:, ax] += pos_amp / (h + 1) * np.sin(2 * np.pi * freqs_p[ax, h] * t + ph[1, ax, h])
    if kind == "one_axis":
        axis = np.array([0.2, 0.3, 1.0]) / np.linalg.norm([0.2, 0.3, 1.0])
        ang = sum(rot_amp * 1.5 / (h + 1) * np.sin(2 * np.pi * freqs_r[0, h] * t + ph[0, 0, h]) for h in range(3))
        phi = ang[:, None] * axis[None, :]
    return phi, pos


def make_synthetic_rig(duration_s: float = 30.0, n_imus: int = 2, imu_rate_hz: float = 200.0,
                       camera_rates_hz: tuple = (25.0, 40.0), noise: bool = True, seed: int = 0,
                       motion: str = "full", detections: bool = True, pixel_sigma: float = 0.2,
                       rot_amp: float = 0.35, pos_amp: float = 0.15, order: int = 6,
                       dtype=torch.float64) -> SyntheticRig:
    """Build a simulated rig (see the module docstring).

    Args:
        motion: "full" (3-axis rotation + translation), "one_axis" (rotation about one axis only) or
            "no_rotation" (translation only).
        order: B-spline order of the ground truth (6 = quintic: the accelerations are C^3, so no sampling
            rate is special; an order-4 truth has piecewise-linear accelerations that the trapezoid rule
            integrates exactly when samples fall on its knots).
        detections: also project a 6x6 board (0.08 m pitch) into each camera (PinholeRadtan, 640x480).
        noise: white IMU noise (sigma_g, sigma_a densities at the IMU rate) and pixel noise.
    """
    rng = np.random.default_rng(seed)
    dt_ns = 20_000_000
    pad = 1.0
    t0_ns = -int(pad * 1e9)
    n_knots = int(math.ceil((duration_s + 2 * pad) / 0.02)) + order
    tk = (t0_ns + (np.arange(n_knots) - (order - 2) / 2) * dt_ns) * 1e-9
    phi, pos = _motion(tk, motion, rng, rot_amp, pos_amp)
    # nominal attitude: camera 0 (R_br_c0 below) looks at the board from ~0.9 m (board frame w, z = 0 plane)
    R_br_c = [so3_exp(torch.tensor([0.6, -1.2, 0.9], dtype=dtype)), so3_exp(torch.tensor([0.5, -1.1, 1.15], dtype=dtype))]
    R_w_c_nom = torch.eye(3, dtype=dtype)
    R0 = R_w_c_nom @ R_br_c[0].T
    p_center = torch.tensor([0.2, 0.2, -0.9], dtype=dtype)
    rots = R0 @ so3_exp(torch.as_tensor(phi, dtype=dtype))
    so3 = SO3Spline(rots, t0_ns, dt_ns, order)
    pos_spl = RnSpline(torch.as_tensor(pos, dtype=dtype) + p_center, t0_ns, dt_ns, order)
    g_dir = torch.tensor([0.1, 1.0, 0.15], dtype=dtype)
    gravity = 9.81 * g_dir / g_dir.norm()

    out = SyntheticRig(RigData(), so3, pos_spl, gravity)
    imu_rots = [torch.eye(3, dtype=dtype), so3_exp(torch.tensor([0.3, -0.2, 1.0], dtype=dtype)),
                so3_exp(torch.tensor([-1.0, 0.4, 0.2], dtype=dtype))]
    imu_pos = [torch.zeros(3, dtype=dtype), torch.tensor([0.06, -0.03, 0.02], dtype=dtype),
               torch.tensor([-0.04, 0.05, -0.03], dtype=dtype)]
    imu_dt = [0.0, 0.0031, -0.0047]
    imus = {}
    with torch.no_grad():
        for i in range(n_imus):
            name = f"imu{i}"
            period = 1.0 / imu_rate_hz
            t = (np.arange(int(duration_s * imu_rate_hz)) * period + (0.0 if i == 0 else 0.0013 * i))
            t_ns = np.round(t * 1e9).astype(np.int64)
            tt = torch.as_tensor(t_ns)
            gyro = predict_gyro(so3, tt, imu_rots[i], imu_dt[i]).numpy()
            acc = predict_accel(so3, pos_spl, tt, gravity, imu_rots[i], imu_pos[i], imu_dt[i]).numpy()
            if noise:
                gyro = gyro + rng.normal(0, SIGMA_G * math.sqrt(imu_rate_hz), gyro.shape)
                acc = acc + rng.normal(0, SIGMA_A * math.sqrt(imu_rate_hz), acc.shape)
            imus[name] = ImuSamples(t_ns, gyro, acc, name, SIGMA_G, SIGMA_A)
            out.R_br_bi[name], out.p_br_bi[name], out.dt_bi_to_br[name] = imu_rots[i], imu_pos[i], imu_dt[i]

    cam_pos = [torch.tensor([0.03, 0.06, -0.01], dtype=dtype), torch.tensor([-0.08, 0.05, 0.02], dtype=dtype)]
    cam_dt = [0.0052, -0.0083]
    bx, by = np.meshgrid(np.arange(6) * 0.08, np.arange(6) * 0.08, indexing="xy")
    board = np.stack([bx.ravel(), by.ravel(), np.zeros(36)], axis=1)
    dets = {}
    for j, rate in enumerate(camera_rates_hz):
        name = f"cam{j}"
        cam = PinholeRadtan(640, 480, 420.0 + 20 * j, 418.0 + 20 * j, 320.0, 240.0,
                            (-0.12, 0.03, 1e-4, -2e-4, 0.0))
        t = np.arange(int(duration_s * rate)) / rate + 0.01
        t_ns = np.round(t * 1e9).astype(np.int64)
        with torch.no_grad():
            tt = torch.as_tensor(t_ns)
            R_w_br = so3.rotation(tt, cam_dt[j])
            p_w_br = pos_spl.evaluate(tt, cam_dt[j])
            R_w_c = R_w_br @ R_br_c[j]
            p_w_c = p_w_br + R_w_br @ cam_pos[j]
        out.R_br_cj[name], out.p_br_cj[name], out.dt_cj_to_br[name], out.cameras[name] = R_br_c[j], cam_pos[j], cam_dt[j], cam
        out.poses[name] = (t_ns, R_w_c.numpy(), p_w_c.numpy())
        if detections:
            bp = torch.as_tensor(board, dtype=dtype)
            p_c = torch.einsum("gji,gpj->gpi", R_w_c, bp[None] - p_w_c[:, None])  # R_c_w (p - p_w_c)
            with torch.no_grad():
                uv, valid = cam.project(p_c)
            uv = uv.numpy()
            if noise and pixel_sigma > 0:
                uv = uv + rng.normal(0, pixel_sigma, uv.shape)
            valid = valid.numpy() & (uv[..., 0] > 0) & (uv[..., 0] < 639) & (uv[..., 1] > 0) & (uv[..., 1] < 479)
            uv = np.where(valid[..., None], uv, -1.0)
            dets[name] = GridDetections(t_ns, uv, valid, board, 640, 480, name)
    out.rig = RigData(imus=imus, detections=dets, reference_imu="imu0")
    return out
