"""Per-sample integrands of the alignments (seed eq. 11, 23, 30) on the spline clock.

For IMU i with samples f_i(t_n) (specific force, frame bi) at spline times tau_n = t_n + dt_bi_to_br:

    f_w(tau_n)  = R(tau_n) R_br_bi f_i(t_n)                               -> b, c  (eq. 11, 30)
    A(tau_n)    = (hat(alpha_w) + hat(omega_w)^2) R = R (hat(alpha_b) + hat(omega_b)^2)   -> A, B
    R_bi(tau_n) = R(tau_n) R_br_bi                                         (accelerometer-bias columns)

The quadrature of ``_quadrature`` turns them into b, A (single integral) and c, B (double integral).
"""
from __future__ import annotations

import torch

from ekalibr_torch.align._quadrature import quadrature_weights
from ekalibr_torch.lie import hat

Tensor = torch.Tensor


class ImuIntervalIntegrals(torch.nn.Module):
    """Precomputed quadrature of one IMU's samples over K intervals [a_k, b_k] of the spline clock.

    Args:
        t_ns: (N,) int64 IMU stamps (its own clock). dt_bi_to_br: float, seconds.
        a, b: (K,) interval ends on the spline clock [s]. method: "cubic" or "trapezoid".
    The samples whose weights are non-zero are the only ones evaluated (``sel``).
    """

    def __init__(self, t_ns: Tensor, dt_bi_to_br: float, a: Tensor, b: Tensor, method: str = "cubic"):
        super().__init__()
        tau = torch.as_tensor(t_ns).double() * 1e-9 + float(dt_bi_to_br)
        idx, w0, w1 = quadrature_weights(tau, a, b, method)
        used = torch.unique(idx[(w0 != 0) | (w1 != 0)])
        remap = torch.full((tau.shape[0],), 0, dtype=torch.int64, device=tau.device)
        remap[used] = torch.arange(used.shape[0], device=tau.device)
        self.register_buffer("sel", used)
        self.register_buffer("tau", tau[used])
        self.register_buffer("idx", remap[idx])
        self.register_buffer("w0", w0)
        self.register_buffer("w1", w1)

    def forward(self, spline, accel: Tensor, R_br_bi: Tensor, need_bias: bool = False):
        """(b (K,3), A (K,3,3), c (K,3), B (K,3,3), R0 (K,3,3) | None, R1 (K,3,3) | None).

        accel: (N, 3) all samples of this IMU (only ``sel`` are used). R_br_bi: (3, 3).
        """
        ev = spline.evaluate(self.tau, derivatives=2)
        r = ev.R
        a_sel = accel[self.sel]
        r_bi = r @ R_br_bi
        f_w = (r_bi @ a_sel[..., None])[..., 0]
        hw = hat(ev.omega_b)
        amat = r @ (hat(ev.alpha_b) + hw @ hw)
        g_f = f_w[self.idx]  # (K, L, 3)
        g_a = amat[self.idx]  # (K, L, 3, 3)
        b = torch.einsum("kl,kli->ki", self.w0, g_f)
        c = torch.einsum("kl,kli->ki", self.w1, g_f)
        A = torch.einsum("kl,klij->kij", self.w0, g_a)
        B = torch.einsum("kl,klij->kij", self.w1, g_a)
        R0 = R1 = None
        if need_bias:
            g_r = r_bi[self.idx]
            R0 = torch.einsum("kl,klij->kij", self.w0, g_r)
            R1 = torch.einsum("kl,klij->kij", self.w1, g_r)
        return b, A, c, B, R0, R1
