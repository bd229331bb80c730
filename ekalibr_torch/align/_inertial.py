"""InertialAlignment: lever arms of N IMUs from their accelerometers and the rotation spline (seed §2).

Per block [tau_k, tau_{k+1}] (uniform, 0.1 s by default as in eKalibr) and IMU i (seed eq. 11-13):

    b^i_k - A^i_k p_br_bi = v_{k+1} - v_k - g (tau_{k+1} - tau_k),     p_br_br = 0 for the reference

with b^i_k = int R R_br_bi a_i and A^i_k = int (hat(alpha_w) + hat(omega_w)^2) R.

Marginalising the velocities (seed eq. 15). The unknowns (v_0..v_M, g) enter only through
u_k = v_{k+1} - v_k - g dt_k, and (v, g) -> u is onto, so eliminating the velocities leaves *no*
information on g: eq. 13 has the exact null space v_k -> v_k + c + d (tau_k - tau_0), g -> g + d (the
equivalence principle: accelerometers alone cannot separate gravity from a common acceleration). The
seed's count (eq. 16) includes g; its condition (eq. 18) is checked as specified, but what the data
determine is the lever arms: per block the u_k are eliminated exactly (Schur complement of a 3x3 block),
which leaves sum_k sum_i w_i |(b^i - A^i p_i) - mean_w(b^j - A^j p_j)|^2 in the lever arms only.

Gravity is then reported under an explicit prior: given ``gravity_prior``, or else the gravity for which
the velocity history has the least energy (v_0, g = argmin sum_k |v_k|^2 along the null space), which is
the mean specific force over the recording; both have the norm fixed to ``gravity_norm``. The visual-
inertial alignment is what actually observes gravity.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import nn

from ekalibr_torch._functorch import is_batched
from ekalibr_torch.align._integrands import ImuIntervalIntegrals
from ekalibr_torch.align._linear import conditioning
from ekalibr_torch.errors import InvalidValueError, UnobservableError

Tensor = torch.Tensor


@dataclass
class InertialAlignmentResult:
    """p_br_bi (N, 3) (reference row 0), gravity (3,) in the spline's world frame, velocities (M+1, 3) of br
    (under the gravity prior), diagnostics (blocks, counts, singular values, predicted std, residual RMS)."""

    p_br_bi: Tensor
    gravity: Tensor
    velocities: Tensor
    diagnostics: dict = field(default_factory=dict)


def min_blocks_eq18(n_imus: int) -> int:
    """Smallest M with 3 M N >= 3 (N + M) + 2 (seed eq. 18); N = 2 gives 3 (eq. 19)."""
    if n_imus < 2:
        return math.inf  # type: ignore[return-value]
    return int(math.ceil((3 * n_imus + 2) / (3 * n_imus - 3)))


class InertialAlignment(nn.Module):
    """Differentiable inertial alignment layer (seed §2; pipeline §5.6 "Inertial alignment").

    Args:
        imu_t_ns: per IMU (N_i,) int64 stamps on its own clock (the reference first unless ``reference``).
        dt_bi_to_br: per IMU time offset [s] (reference: 0).
        t_range_s: (start, end) on the spline clock to split into blocks; default: the common span of all
            IMUs, shrunk by ``pad_s``.
        block_s: block length (eKalibr 0.1 s). reference: index of the reference IMU.
        quadrature: "cubic" (default) or "trapezoid" (eKalibr).
        accel_noise_density: per IMU (or one) sigma_a [m/s^2/sqrt(Hz)]: block weights 1 / (sigma_a^2 dt).
        gravity_norm: |g| for the reported gravity (None: keep the unconstrained estimate).
        max_position_std: a lever arm whose predicted standard deviation exceeds this [m] is reported as
            unobservable. rcond: relative eigenvalue floor of the normal matrix.
        check: raise UnobservableError on failed checks (else only report them in diagnostics).
    Forward:
        forward(spline, accels, R_br_bi, gravity_prior=None) -> InertialAlignmentResult. ``accels``: per IMU
        (N_i, 3) specific force [m/s^2]; ``R_br_bi``: per IMU (3, 3). Differentiable w.r.t. accels, R_br_bi
        and the spline's parameters (dense torch ops only).
    """

    def __init__(self, imu_t_ns: Sequence[Tensor], dt_bi_to_br: Sequence[float], t_range_s: tuple | None = None,
                 block_s: float = 0.1, reference: int = 0, quadrature: str = "cubic",
                 accel_noise_density: float | Sequence[float] = 1.86e-3, gravity_norm: float | None = 9.81,
                 max_position_std: float = 0.02, rcond: float = 1e-10, check: bool = True, pad_s: float = 0.0):
        super().__init__()
        n = len(imu_t_ns)
        if len(dt_bi_to_br) != n:
            raise InvalidValueError(f"InertialAlignment: {n} IMUs but {len(dt_bi_to_br)} time offsets")
        if not 0 <= reference < n:
            raise InvalidValueError(f"InertialAlignment: reference index {reference} not in [0, {n})")
        self.n_imus, self.reference, self.check = n, reference, check
        self.gravity_norm, self.max_position_std, self.rcond = gravity_norm, max_position_std, rcond
        sig = [float(accel_noise_density)] * n if isinstance(accel_noise_density, (int, float)) else list(accel_noise_density)
        spans = [(float(t[0]) * 1e-9 + d, float(t[-1]) * 1e-9 + d) for t, d in zip(imu_t_ns, dt_bi_to_br)]
        if t_range_s is None:
            t_range_s = (max(s[0] for s in spans) + pad_s, min(s[1] for s in spans) - pad_s)
        lo = max([t_range_s[0]] + [s[0] for s in spans])
        hi = min([t_range_s[1]] + [s[1] for s in spans])
        m = int(math.floor((hi - lo) / block_s + 1e-9)) if hi > lo else 0
        self.num_blocks = m
        dev = torch.as_tensor(imu_t_ns[0]).device  # the layer's buffers follow the stamps' device
        self.block_edges = lo + block_s * torch.arange(m + 1, dtype=torch.float64, device=dev)
        self.counting = {"num_imus": n, "num_blocks": m, "unknowns_eq16": 3 * (n + m) + 2,
                         "constraints_eq17": 3 * m * n, "min_blocks_eq18": min_blocks_eq18(n)}
        if n < 2:
            self._fail("InertialAlignment needs >= 2 IMUs: with one IMU there is no lever arm to estimate and the "
                       "block velocities and gravity are not separable (seed eq. 18 cannot hold)", self.counting)
        if m < min_blocks_eq18(n):
            self._fail(f"InertialAlignment: too few blocks: M = {m} blocks of {block_s} s in [{lo:.3f}, {hi:.3f}] s, "
                       f"seed eq. 18 needs 3 M N >= 3 (N + M) + 2, i.e. M >= {min_blocks_eq18(n)} for N = {n} IMUs; "
                       f"record at least {min_blocks_eq18(n) * block_s:.2f} s of common data", self.counting)
        if m == 0:
            raise UnobservableError("InertialAlignment: no block fits in the common time span", self.counting)
        a, b = self.block_edges[:-1], self.block_edges[1:]
        self.integrals = nn.ModuleList(ImuIntervalIntegrals(t, d, a, b, quadrature) for t, d in zip(imu_t_ns, dt_bi_to_br))
        dtk = (b - a)
        self.register_buffer("block_dt", dtk)
        w = torch.stack([1.0 / (s ** 2 * dtk) for s in sig])  # (N, M)
        self.register_buffer("weights", w)

    def _fail(self, msg: str, diag: dict):
        if self.check:
            raise UnobservableError(msg, diag)

    def forward(self, spline, accels: Sequence[Tensor], R_br_bi: Sequence[Tensor],
                gravity_prior: Tensor | None = None) -> InertialAlignmentResult:
        n, ref = self.n_imus, self.reference
        others = [i for i in range(n) if i != ref]
        bs, As = [], []
        for i in range(n):
            b, A, _, _, _, _ = self.integrals[i](spline, accels[i], R_br_bi[i])
            bs.append(b)
            As.append(A)
        bmat = torch.stack(bs)  # (N, M, 3)
        w = self.weights  # (N, M)
        omega = w / w.sum(0, keepdim=True)  # (N, M) weights of the per-block mean
        np_ = len(others)
        # residual of IMU i in block k: r_i = c_i + sum_j J_ij p_j,  c_i = b_i - sum_j omega_j b_j,
        # J_ij = -(delta_ij - omega_j) A_j  (only non-reference j carry a lever arm)
        c = bmat - (omega[..., None] * bmat).sum(0, keepdim=True)
        eye = torch.eye(n, dtype=bmat.dtype, device=bmat.device)
        jac_blocks = []
        for j in others:
            coef = eye[:, j][:, None] - omega[j][None, :]  # (N, M)
            jac_blocks.append(-coef[..., None, None] * As[j][None])  # (N, M, 3, 3)
        jac = torch.cat(jac_blocks, dim=-1)  # (N, M, 3, 3 np)
        sw = w[..., None, None]
        s = torch.einsum("nkai,nkaj->ij", jac * sw, jac)
        g = torch.einsum("nkai,nka->i", jac * sw, c)
        s = 0.5 * (s + s.T)
        diag = dict(self.counting)
        diag["block_edges_s"] = [float(self.block_edges[0]), float(self.block_edges[-1])]
        if is_batched(s):  # vmapped over the spline: no Python numbers (checks and figures skipped)
            diag["batched"] = True
        else:
            cond = conditioning(s)
            diag["singular_values"] = cond["singular_values"]
            diag["condition_number"] = cond["condition_number"]
            diag["p_std_m"] = cond["std"]
            self._observability(s, cond, As, diag, others)
        p = -torch.linalg.solve(s, g)
        p_all = torch.cat([p.reshape(np_, 3)[others.index(i)][None] if i != ref else
                           torch.zeros(1, 3, dtype=p.dtype, device=p.device) for i in range(n)])
        # eliminated per-block increments u_k = weighted mean of b_i - A_i p_i
        pred = torch.stack([bmat[i] - (As[i] @ p_all[i]) if i != ref else bmat[i] for i in range(n)])
        u = (omega[..., None] * pred).sum(0)  # (M, 3)
        res = pred - u[None]
        if is_batched(res):
            diag["batched"] = True
        else:
            diag["residual_rms_m_s"] = {int(i): float(res[i].detach().pow(2).sum(-1).mean().sqrt()) for i in range(n)}
        grav, vel = self._gravity(u, gravity_prior)
        diag["gravity_observable"] = False
        diag["gravity_source"] = "prior" if gravity_prior is not None else "minimum velocity energy"
        return InertialAlignmentResult(p_all, grav, vel, diag)

    def _observability(self, s, cond, As, diag, others):
        lam = torch.tensor(cond["eigenvalues"], device="cpu")  # host diagnostics (Python numbers)
        std = torch.tensor(cond["std"], device="cpu")
        worst = float(std.max()) if std.numel() else 0.0
        bad_rank = float(lam[0]) <= self.rcond * max(float(lam[-1]), 1e-300)
        if not (bad_rank or worst > self.max_position_std):
            return
        with torch.no_grad():
            amag = torch.stack([a.detach().flatten(1).norm(dim=-1) for a in As]).mean()
        j = int(std.argmax()) // 3 if std.numel() else 0
        if bad_rank or not math.isfinite(worst):
            need = "rotate the rig (about all three axes): without angular velocity/acceleration the IMU lever " \
                   "arms do not enter the accelerometer differences at all"
        else:
            k = (worst / self.max_position_std) ** 2
            need = (f"about {k:.1f}x more blocks of this motion (M >= {int(math.ceil(k * self.num_blocks))}), or "
                    f"~{math.sqrt(k):.1f}x stronger rotation (angular rates / accelerations)")
        diag["unobservable_direction"] = cond["weakest_direction"]
        self._fail(f"InertialAlignment: the lever arm of IMU {others[j]} is unobservable (predicted std "
                   f"{worst:.4f} m > {self.max_position_std} m, eigenvalues {[f'{v:.3g}' for v in lam.tolist()]}, "
                   f"mean |A_k| {float(amag):.3g} m/s per m): need {need}", diag)

    def _gravity(self, u: Tensor, gravity_prior: Tensor | None):
        dt = self.block_dt
        s = torch.cat([torch.zeros(1, dtype=dt.dtype, device=dt.device), torch.cumsum(dt, 0)])
        cum_u = torch.cat([torch.zeros(1, 3, dtype=u.dtype, device=u.device), torch.cumsum(u, 0)])
        if gravity_prior is not None:
            g = torch.as_tensor(gravity_prior, dtype=u.dtype, device=u.device)
        else:
            sc = s - s.mean()
            g = -(sc[:, None] * (cum_u - cum_u.mean(0))).sum(0) / (sc * sc).sum()
        if self.gravity_norm is not None:
            g = self.gravity_norm * g / g.norm()
        v = cum_u + g[None] * s[:, None]
        v = v - v.mean(0, keepdim=True)  # v_0 minimising the velocity energy
        return g, v
