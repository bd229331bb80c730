"""Ground-truth motion: an analytic design (sums of sinusoids around a look-at pose), sampled into splines.

The design gives the pose of a *view* frame v (camera axes, z towards the board) in the board frame w:

    p_w_v(t) = c + (0, 0, -d) + A * o(s t) + sweep(t)            o: sum of sinusoids per axis, |o_k| <= 1
    R_w_v(t) = LookAt(p_w_v(t), c + target(t)) Rz(roll0) Exp(B * r(s t))

with c the board centre, d = ``distance_m``, A = ``position_amplitude_m`` (scaled down if needed),
B = ``rotation_amplitude_deg``, r another sum of sinusoids, LookAt the rotation whose z axis points at the
target with the image y axis as close to the board's +y as possible, and s a frequency scale solved so that
the RMS angular rate equals ``angular_rate_rms``; the position amplitude scale is then chosen (<= 1) to
reach ``acceleration_rms``. The view modes add a slow sweep of the look-at target ("partial") or a smooth
pan away from the board in the middle of the recording ("leave"). The degenerate modes replace parts of
the design (see :class:`~ekalibr_torch.sim.TrajectorySpec`).

Ground truth is the *spline*, not the design: the knots of a cubic SO3Spline (R_w_br) and RnSpline (p_w_br)
with spacing ``knot_dt_s`` (<= 10 ms) are set to the design at the knot peak times, so that every consumer
(IMU synthesis, rendering, tests, calibration) evaluates exactly the same trajectory.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.lie import matrix_to_quat
from ekalibr_torch.spline.rn import RnSpline
from ekalibr_torch.spline.so3 import SO3Spline
from ekalibr_torch.sim._config import Scenario, TrajectorySpec
from ekalibr_torch.sim._geometry import rotvec_to_matrix_np

SPLINE_ORDER = 4


@dataclass
class _Sines:
    """sum_h a_h sin(2 pi f_h t + phi_h) per axis (3 axes), normalised so sum_h |a_h| = 1 per axis."""

    amp: np.ndarray  # (3, H)
    freq: np.ndarray  # (3, H) Hz at unit speed
    phase: np.ndarray  # (3, H)

    @classmethod
    def random(cls, rng: np.random.Generator, harmonics: int, f_lo: float, f_hi: float) -> "_Sines":
        amp = rng.uniform(0.5, 1.0, size=(3, harmonics))
        amp /= amp.sum(axis=1, keepdims=True)
        freq = rng.uniform(f_lo, f_hi, size=(3, harmonics))
        phase = rng.uniform(0.0, 2 * np.pi, size=(3, harmonics))
        return cls(amp, freq, phase)

    def __call__(self, t: np.ndarray, speed: float, deriv: int = 0) -> np.ndarray:
        """(N, 3) value (or derivative of order 0..2 w.r.t. t) of o(speed * t)."""
        w = 2 * np.pi * self.freq * speed  # (3, H)
        arg = t[:, None, None] * w[None] + self.phase[None]
        if deriv == 0:
            v = np.sin(arg)
        elif deriv == 1:
            v = np.cos(arg) * w
        else:
            v = -np.sin(arg) * w ** 2
        return (v * self.amp[None]).sum(axis=2)


def _smootherstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6 * x - 15) + 10)


def _look_at(p: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(N, 3, 3) R_w_v with z_v towards target and y_v as close to +y_w as possible."""
    z = target - p
    z = z / np.linalg.norm(z, axis=1, keepdims=True)
    up = np.broadcast_to(np.array([0.0, 1.0, 0.0]), z.shape)
    x = np.cross(up, z)
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


class TrajectoryDesign:
    """The analytic design of the view-frame pose; call :meth:`pose` on br-clock times (seconds)."""

    def __init__(self, sc: Scenario, rng: np.random.Generator):
        tr: TrajectorySpec = sc.trajectory
        self.tr = tr
        self.duration = float(sc.duration_s)
        self.t_rec0 = float(sc.start_s)  # the recording starts here on the br clock
        pts = sc.board.points()
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        self.center = 0.5 * (lo + hi)
        self.board_size = hi - lo
        self.pos_sines = _Sines.random(rng, int(tr.num_harmonics), 0.1, 0.5)
        self.rot_sines = _Sines.random(rng, int(tr.num_harmonics), 0.1, 0.45)
        self.tgt_sines = _Sines.random(rng, int(tr.num_harmonics), 0.05, 0.25)
        self.speed = 1.0
        self.pos_scale = 1.0
        self.rot_amp = np.radians(np.asarray(tr.rotation_amplitude_deg, dtype=np.float64))
        if self.rot_amp.shape == ():
            self.rot_amp = np.full(3, float(self.rot_amp))
        self.pos_amp = np.asarray(tr.position_amplitude_m, dtype=np.float64)
        self.axis = np.asarray(tr.axis_v, dtype=np.float64) / np.linalg.norm(tr.axis_v)
        self.roll0 = math.radians(float(tr.roll_deg))
        mode = tr.mode
        if mode == "near_static":
            self.rot_amp = self.rot_amp * 1e-3
            self.pos_amp = self.pos_amp * 1e-3
        if mode in ("handheld", "pure_rotation", "single_axis"):
            self._calibrate_excitation()

    # ------------------------------------------------------------------------------------------------ design
    def _sweep(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) offset of the look-at target in the board plane for the view modes."""
        out = np.zeros((t.shape[0], 3))
        long_axis = int(np.argmax(self.board_size))
        rel = t - self.t_rec0  # seconds into the recording
        T = self.duration
        if self.tr.view == "partial":
            # slow sweep (period duration/2, between 2 s and 15 s): the board slides partly out and back
            period = min(max(T / 2.0, 2.0), 15.0)
            out[:, long_axis] = 0.42 * np.sin(2 * np.pi * rel / period) * self.tr.distance_m
        elif self.tr.view == "leave":
            # pan away (ramp of min(1.5 s, T/4)), stay away for 0.16 T, come back; centred in the recording
            ramp = min(1.5, 0.25 * T)
            t_out = 0.5 * T - 0.08 * T - ramp
            t_back = 0.5 * T + 0.08 * T
            up = _smootherstep((rel - t_out) / ramp)
            down = _smootherstep((rel - t_back) / ramp)
            out[:, long_axis] = 1.6 * self.tr.distance_m * (up - down)
        return out

    def _positions(self, t: np.ndarray) -> np.ndarray:
        mode = self.tr.mode
        base = self.center + np.array([0.0, 0.0, -float(self.tr.distance_m)])
        p = np.broadcast_to(base, (t.shape[0], 3)).copy()
        if mode in ("handheld", "near_static"):
            p += self.pos_scale * self.pos_amp * self.pos_sines(t, self.speed)
        elif mode == "constant_velocity":
            p += np.asarray(self.tr.velocity_w, dtype=np.float64) * (t - self.t_rec0 - 0.5 * self.duration)[:, None]
        return p

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_w_v (N, 3, 3), p_w_v (N, 3)) at br-clock times t (seconds)."""
        t = np.asarray(t, dtype=np.float64)
        mode = self.tr.mode
        p = self._positions(t)
        target = self.center + self._sweep(t)
        if mode in ("handheld", "near_static"):
            target = target + 0.15 * self.pos_scale * np.concatenate(
                [self.pos_amp[:2] * self.tgt_sines(t, self.speed)[:, :2], np.zeros((t.shape[0], 1))], axis=1)
        if mode == "constant_velocity":  # fixed orientation: look at the board from the middle of the path
            p_mid = self._positions(np.array([self.t_rec0 + 0.5 * self.duration]))
            R = np.broadcast_to(_look_at(p_mid, target[:1] if target.ndim == 2 else target[None]), (t.shape[0], 3, 3))
        else:
            R = _look_at(p, np.broadcast_to(target, p.shape))
        roll = rotvec_to_matrix_np(np.array([0.0, 0.0, self.roll0]))
        R = R @ roll
        if mode in ("handheld", "near_static", "pure_rotation"):
            R = R @ rotvec_to_matrix_np(self.rot_amp * self.rot_sines(t, self.speed))
        elif mode == "single_axis":
            theta = (np.abs(self.axis) @ self.rot_amp) * self.rot_sines(t, self.speed)[:, 0]
            R = R @ rotvec_to_matrix_np(self.axis[None] * theta[:, None])
        return R, p

    # ------------------------------------------------------------------------------------------------ scaling
    def _rates(self, n: int = 4000) -> tuple[float, float]:
        """RMS angular rate (rad/s) and RMS acceleration (m/s^2) of the design over the recording."""
        t = np.linspace(self.t_rec0, self.t_rec0 + self.duration, n)
        h = 1e-4
        R0, p0 = self.pose(t - h)
        R1, p1 = self.pose(t)
        R2, p2 = self.pose(t + h)
        dR = np.swapaxes(R1, 1, 2) @ (R2 - R0) / (2 * h)  # hat(omega_b)
        omega = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], 1) / 2
        acc = (p2 - 2 * p1 + p0) / h ** 2
        return float(np.sqrt((omega ** 2).sum(1).mean())), float(np.sqrt((acc ** 2).sum(1).mean()))

    def _calibrate_excitation(self) -> None:
        """Solve the frequency scale for angular_rate_rms, then the position scale (<= 1) for acceleration_rms."""
        tr = self.tr
        for _ in range(3):
            w_rms, a_rms = self._rates()
            if tr.angular_rate_rms > 0 and w_rms > 1e-12:
                self.speed *= tr.angular_rate_rms / w_rms
            if tr.mode == "handheld" and tr.acceleration_rms > 0:
                _, a_rms = self._rates()
                if a_rms > 1e-12:
                    self.pos_scale = min(1.0, self.pos_scale * tr.acceleration_rms / a_rms)

    def stats(self) -> dict:
        w_rms, a_rms = self._rates()
        return {"angular_rate_rms": w_rms, "acceleration_rms": a_rms, "frequency_scale": self.speed,
                "position_scale": self.pos_scale}


def build_splines(design: TrajectoryDesign, t_end_s: float, knot_dt_s: float, R_v_br: np.ndarray,
                  p_v_br: np.ndarray) -> tuple[SO3Spline, RnSpline]:
    """Cubic SO3Spline (R_w_br) and RnSpline (p_w_br) on [0, t_end_s] (br clock) from the design.

    Knot i is set to the design pose at its basis peak t0 + (i - 1) dt (the CTraj/Basalt layout), composed
    with the fixed view-to-reference-IMU transform (R_v_br, p_v_br). In the degenerate modes the rig
    rotates about the reference IMU's origin (p_w_br follows the designed position, the cameras move on
    their lever arms), so that "pure rotation" is pure for the reference IMU.
    """
    dt_ns = int(round(knot_dt_s * 1e9))
    t_end_ns = int(math.ceil(t_end_s * 1e9))
    n = (t_end_ns // dt_ns) + SPLINE_ORDER + 1
    t_knots = (np.arange(n, dtype=np.float64) - (SPLINE_ORDER - 2) / 2) * (dt_ns * 1e-9)
    R_w_v, p_w_v = design.pose(t_knots)
    R_w_br = R_w_v @ R_v_br
    if design.tr.mode in ("handheld",):
        p_w_br = p_w_v + R_w_v @ p_v_br
    else:
        p_w_br = p_w_v + design.pose(np.array([design.t_rec0]))[0][0] @ p_v_br
    q = matrix_to_quat(torch.as_tensor(R_w_br)).numpy().copy()
    # sign continuity (shortest path between neighbouring knots)
    flip = np.cumprod(np.where((q[1:] * q[:-1]).sum(1) < 0, -1.0, 1.0))
    q[1:] *= flip[:, None]
    so3 = SO3Spline(torch.as_tensor(q), 0, dt_ns, SPLINE_ORDER)
    pos = RnSpline(torch.as_tensor(p_w_br), 0, dt_ns, SPLINE_ORDER)
    for m in (so3, pos):
        for prm in m.parameters():
            prm.requires_grad_(False)
    return so3, pos


_EVAL_CHUNK = 40_000  # below the library's torch.compile threshold (50k queries): compiling costs minutes


def evaluate_pose(so3: SO3Spline, pos: RnSpline, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_w_br (N,3,3), p_w_br (N,3)) numpy at br-clock times in seconds (float64)."""
    t_all = np.asarray(t_s, dtype=np.float64)
    Rs, ps = [], []
    with torch.no_grad():
        for i in range(0, max(len(t_all), 1), _EVAL_CHUNK):
            t = torch.as_tensor(t_all[i:i + _EVAL_CHUNK])
            Rs.append(so3.rotation(t).numpy())
            ps.append(pos.evaluate(t).numpy())
    return np.concatenate(Rs), np.concatenate(ps)


def sensor_pose(so3: SO3Spline, pos: RnSpline, t_sensor_s: np.ndarray, dt_sensor_to_br: float,
                R_br_sensor: np.ndarray, p_br_sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_w_s, p_w_s) of a sensor at its own clock times (seconds): T_w_br(t + dt) T_br_sensor."""
    R, p = evaluate_pose(so3, pos, np.asarray(t_sensor_s, dtype=np.float64) + dt_sensor_to_br)
    return R @ R_br_sensor, p + R @ p_br_sensor


__all__ = ["TrajectoryDesign", "build_splines", "evaluate_pose", "sensor_pose"]
