"""IMU measurement model: eKalibr's gyroscope (G) and accelerometer (A) factors (pipeline.md §6.1).

Frames: the splines give T_w_br(t) (rotation R_w_br and position p_w_br of the reference IMU ``br`` in the
world/board frame ``w``). IMU ``bi`` sits at R_br_bi, p_br_bi in br; its stamps t are shifted onto the
spline clock by tau = t + dt_bi_to_br.

    gyro:  omega_meas = M_g R_g_a R_bi_w(tau) omega_w(tau) + b_g
           = M_g R_g_a R_br_bi^T omega_br(tau) + b_g                                        (rad/s)
    accel: f_meas = M_a R_bi_w(tau) (a_w(tau) + (hat(alpha_w) + hat(omega_w)^2) R_w_br p_br_bi - g_w) + b_a
                                                                                            (m/s^2)
with R_w_bi = R_w_br R_br_bi, omega_w = R_w_br omega_br, alpha_w = R_w_br alpha_br, a_w = d^2 p_w_br/dt^2,
and M = upper_triangular(v) the scale/misalignment maps (v = (1, 1, 1, 0, 0, 0) is the identity).
``R_g_a`` is eKalibr's SO3_AtoG (accelerometer to gyroscope triad rotation, identity by default).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ekalibr_torch.errors import ShapeError

Tensor = torch.Tensor


def upper_triangular(v: Tensor) -> Tensor:
    """eKalibr's MAP_COEFF layout: v (..., 6) -> [[v1, v4, v5], [0, v2, v6], [0, 0, v3]] (..., 3, 3)."""
    if v.shape[-1] != 6:
        raise ShapeError(f"upper_triangular.v: expected shape (..., 6), got {tuple(v.shape)}")
    z = torch.zeros_like(v[..., 0])
    return torch.stack([v[..., 0], v[..., 3], v[..., 4], z, v[..., 1], v[..., 5], z, z, v[..., 2]],
                       dim=-1).reshape(v.shape[:-1] + (3, 3))


def _identity_map(dtype=torch.float64) -> Tensor:
    return torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=dtype)


@dataclass
class ImuIntrinsics:
    """IMU intrinsics (identity at default). All tensors; gradients flow through every field.

    gyro_bias (3,) rad/s, accel_bias (3,) m/s^2, gyro_map / accel_map (6,) upper-triangular coefficients,
    R_g_a (3, 3) accelerometer-to-gyroscope rotation.
    """

    gyro_bias: Tensor = field(default_factory=lambda: torch.zeros(3, dtype=torch.float64))
    accel_bias: Tensor = field(default_factory=lambda: torch.zeros(3, dtype=torch.float64))
    gyro_map: Tensor = field(default_factory=_identity_map)
    accel_map: Tensor = field(default_factory=_identity_map)
    R_g_a: Tensor = field(default_factory=lambda: torch.eye(3, dtype=torch.float64))

    def __post_init__(self) -> None:
        for name, shape in (("gyro_bias", (3,)), ("accel_bias", (3,)), ("gyro_map", (6,)), ("accel_map", (6,)),
                            ("R_g_a", (3, 3))):
            val = torch.as_tensor(getattr(self, name))
            if tuple(val.shape) != shape:
                raise ShapeError(f"ImuIntrinsics.{name}: expected shape {shape}, got {tuple(val.shape)}")
            setattr(self, name, val)

    def to(self, dtype=None, device=None) -> "ImuIntrinsics":
        return ImuIntrinsics(*(getattr(self, n).to(dtype=dtype, device=device) for n in
                               ("gyro_bias", "accel_bias", "gyro_map", "accel_map", "R_g_a")))


def _as(x, like: Tensor, name: str, shape: tuple) -> Tensor:
    x = torch.as_tensor(x, dtype=like.dtype, device=like.device)
    if tuple(x.shape) != shape:
        raise ShapeError(f"{name}: expected shape {shape}, got {tuple(x.shape)}")
    return x


def predict_gyro(so3_spline, t, R_br_bi=None, dt_bi_to_br=0.0, intrinsics: ImuIntrinsics | None = None) -> Tensor:
    """Predicted gyroscope readings of IMU bi at its stamps t. Returns (N, 3) rad/s.

    Args:
        so3_spline: SO3Spline of R_w_br.
        t: (N,) int64 ns (or float s) stamps on the IMU clock.
        R_br_bi: (3, 3) IMU-to-reference rotation (identity for the reference IMU).
        dt_bi_to_br: float or 0-d tensor, seconds (t_br = t_bi + dt_bi_to_br).
    """
    ref = so3_spline.q_ref
    intr = (intrinsics or ImuIntrinsics()).to(ref.dtype, ref.device)
    R_br_bi = torch.eye(3, dtype=ref.dtype, device=ref.device) if R_br_bi is None else _as(R_br_bi, ref, "predict_gyro.R_br_bi", (3, 3))
    ev = so3_spline.evaluate(t, offset_s=dt_bi_to_br, derivatives=1)
    m = upper_triangular(intr.gyro_map) @ intr.R_g_a @ R_br_bi.transpose(-1, -2)
    return ev.omega_b @ m.transpose(-1, -2) + intr.gyro_bias


def predict_accel(so3_spline, pos_spline, t, gravity_w, R_br_bi=None, p_br_bi=None, dt_bi_to_br=0.0,
                  intrinsics: ImuIntrinsics | None = None) -> Tensor:
    """Predicted accelerometer readings (specific force) of IMU bi at its stamps t. Returns (N, 3) m/s^2.

    Args:
        so3_spline, pos_spline: SO3Spline of R_w_br and RnSpline of p_w_br (same clock).
        t: (N,) stamps on the IMU clock. gravity_w: (3,) gravity in w (e.g. (0, 0, -9.81)).
        R_br_bi, p_br_bi: IMU pose in br (identity / zero for the reference IMU).
        dt_bi_to_br: seconds.
    """
    ref = so3_spline.q_ref
    intr = (intrinsics or ImuIntrinsics()).to(ref.dtype, ref.device)
    eye = torch.eye(3, dtype=ref.dtype, device=ref.device)
    R_br_bi = eye if R_br_bi is None else _as(R_br_bi, ref, "predict_accel.R_br_bi", (3, 3))
    p_br_bi = torch.zeros(3, dtype=ref.dtype, device=ref.device) if p_br_bi is None else _as(p_br_bi, ref, "predict_accel.p_br_bi", (3,))
    g_w = _as(gravity_w, ref, "predict_accel.gravity_w", (3,))
    ev = so3_spline.evaluate(t, offset_s=dt_bi_to_br, derivatives=2)
    a_w = pos_spline.evaluate(t, offset_s=dt_bi_to_br, derivative=2)
    # In the br body frame: (hat(alpha_w) + hat(omega_w)^2) R_w_br p = R_w_br (alpha_b x p + omega_b x (omega_b x p))
    w, al = ev.omega_b, ev.alpha_b
    p = p_br_bi.expand_as(w)
    lever_b = torch.linalg.cross(al, p, dim=-1) + torch.linalg.cross(w, torch.linalg.cross(w, p, dim=-1), dim=-1)
    f_br = torch.einsum("nji,nj->ni", ev.R, a_w - g_w) + lever_b  # R_w_br^T (a_w - g) + lever term, in br
    m = upper_triangular(intr.accel_map) @ R_br_bi.transpose(-1, -2)
    return f_br @ m.transpose(-1, -2) + intr.accel_bias
