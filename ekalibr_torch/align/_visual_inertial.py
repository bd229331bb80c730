"""VisualInertialAlignment: camera and IMU lever arms and gravity from board poses (seed §3, eq. 20-36).

World frame = board frame w (the spline must already be rotated into w, pipeline §5.5). For camera j, a
pose pair (s, e) = (i, i + step) at spline times tau = t + dt_cj_to_br, and IMU i (seed eq. 29, 36):

    velocity: (b - A p_bi) - [v_e - v_s - (C_e - C_s) p_cj - g dt]                         = 0
    position: (c - B p_bi) - [D - E p_cj - (v_s - C_s p_cj) dt - 1/2 g dt^2]                 = 0

with b, A (c, B) the single (double) integrals of eq. 23 (30) over [tau_s, tau_e], C = hat(omega_w) R,
D = p_w_cj(e) - p_w_cj(s) (PnP translations), E = R(tau_e) - R(tau_s), and v the velocities of camera j
in w at its poses. Everything is linear in (v, p_cj, p_bi, accelerometer biases, g) except |g| = const.

Solve: the velocities of camera j form ``step`` chains (i, i + step, i + 2 step, ...), each coupled only
to its neighbours, so they are eliminated by a block-tridiagonal Schur complement; the reduced system in
the few global unknowns is solved with |g| fixed (tangent-space iterations). Rows are whitened: velocity
rows by sigma_a sqrt(dt), position rows by sqrt(2 sigma_cam^2 + sigma_a^2 dt^3 / 3).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import nn

from ekalibr_torch._functorch import is_batched
from ekalibr_torch.align._camera import make_pairs
from ekalibr_torch.align._integrands import ImuIntervalIntegrals
from ekalibr_torch.align._linear import conditioning, schur_reduce, solve_with_gravity_norm
from ekalibr_torch.errors import InvalidValueError, UnobservableError
from ekalibr_torch.lie import hat

Tensor = torch.Tensor


@dataclass
class VisualInertialAlignmentResult:
    """p_br_cj (C, 3), p_br_bi (N, 3) (reference row 0), gravity (3,) in w, accel_bias (N, 3) (zeros unless
    estimated), velocities: per camera (P_j, 3) camera velocities in w (NaN where unconstrained),
    diagnostics (pairs, singular values, condition number, predicted std, residual RMS per sensor)."""

    p_br_cj: Tensor
    p_br_bi: Tensor
    gravity: Tensor
    accel_bias: Tensor
    velocities: list
    diagnostics: dict = field(default_factory=dict)


def _place(blocks: dict, q: int, nx: int, dtype, device=None) -> Tensor:
    """(q, 3, nx) rows with the (q, 3, 3) blocks at their column slices (zeros elsewhere; autograd-safe)."""
    cols = []
    at = 0
    for start, stop in sorted(blocks):
        if start > at:
            cols.append(torch.zeros(q, 3, start - at, dtype=dtype, device=device))
        cols.append(blocks[(start, stop)].expand(q, 3, 3))
        at = stop
    if at < nx:
        cols.append(torch.zeros(q, 3, nx - at, dtype=dtype, device=device))
    return torch.cat(cols, dim=-1)


class VisualInertialAlignment(nn.Module):
    """Differentiable visual-inertial alignment layer (seed §3; pipeline §5.6).

    Args:
        imu_t_ns, dt_bi_to_br: per IMU stamps (N_i,) int64 (own clock) and time offsets [s].
        cam_t_ns, dt_cj_to_br: per camera pose stamps (P_j,) int64 (own clock) and time offsets [s].
        spline_range_s: (t_min, t_max) of the spline [s]; pairs must lie inside, shrunk by pad_s.
        reference: index of the reference IMU (lever arm 0).
        pair_step: per camera pose step of the pairs (default: ~pair_dt_s apart, eKalibr 5 poses = 0.1 s).
        min_pair_dt_s, max_pair_dt_s: eKalibr's [1 ms, 0.5 s] pair-length window.
        quadrature: "cubic" (default) or "trapezoid". accel_noise_density: sigma_a per IMU (or one).
        camera_position_sigma: PnP position noise [m] used to weight the position rows.
        gravity_norm: |g| (the constraint; None: unconstrained). estimate_accel_bias: add one constant
            accelerometer bias per IMU (linear unknowns; off in eKalibr).
        max_position_std: lever arms with a larger predicted std [m] are reported unobservable.
        check: raise UnobservableError on failed checks.
    Forward:
        forward(spline, accels, R_br_bi, p_w_cj) -> VisualInertialAlignmentResult. ``p_w_cj``: per camera
        (P_j, 3) positions of the camera centre in w at the stamps given here. Differentiable w.r.t. the
        accelerometer samples, R_br_bi, the camera positions and the spline parameters.
    """

    def __init__(self, imu_t_ns: Sequence[Tensor], dt_bi_to_br: Sequence[float], cam_t_ns: Sequence[Tensor],
                 dt_cj_to_br: Sequence[float], spline_range_s: tuple, reference: int = 0,
                 pair_step: Sequence[int] | None = None, pair_dt_s: float = 0.1, min_pair_dt_s: float = 1e-3,
                 max_pair_dt_s: float = 0.5, quadrature: str = "cubic",
                 accel_noise_density: float | Sequence[float] = 1.86e-3, camera_position_sigma: float = 2e-3,
                 gravity_norm: float | None = 9.81, estimate_accel_bias: bool = False,
                 max_position_std: float = 0.02, rcond: float = 1e-12, check: bool = True, pad_s: float = 0.1):
        super().__init__()
        n, nc = len(imu_t_ns), len(cam_t_ns)
        if n < 1 or nc < 1:
            raise InvalidValueError(f"VisualInertialAlignment: needs >= 1 IMU and >= 1 camera, got {n}, {nc}")
        if len(dt_bi_to_br) != n or len(dt_cj_to_br) != nc:
            raise InvalidValueError("VisualInertialAlignment: one time offset per IMU and per camera is required")
        self.n_imus, self.n_cams, self.reference = n, nc, reference
        self.gravity_norm, self.estimate_accel_bias = gravity_norm, estimate_accel_bias
        self.max_position_std, self.rcond, self.check = max_position_std, rcond, check
        sig = [float(accel_noise_density)] * n if isinstance(accel_noise_density, (int, float)) else list(accel_noise_density)
        lo = spline_range_s[0] + pad_s
        hi = spline_range_s[1] - pad_s
        for t, d in zip(imu_t_ns, dt_bi_to_br):  # every pair must be covered by every IMU's samples
            lo = max(lo, float(t[0]) * 1e-9 + d + 0.02)
            hi = min(hi, float(t[-1]) * 1e-9 + d - 0.02)
        self.others = [i for i in range(n) if i != reference]
        # unknown layout: [p_c (3 nc), p_i non-ref (3 (n-1)), bias (3 n if estimated), g (3)]
        self.nx = 3 * nc + 3 * len(self.others) + (3 * n if estimate_accel_bias else 0) + 3
        self.cams = []
        chain_offset = 0
        max_len = 1
        pair_info = []
        for j in range(nc):
            t_ns = torch.as_tensor(cam_t_ns[j])
            if pair_step is not None:
                step = int(pair_step[j])
            else:
                med = float((t_ns[1:] - t_ns[:-1]).double().median()) * 1e-9 if t_ns.shape[0] > 1 else 1.0
                step = max(1, int(round(pair_dt_s / med)))
            pairs = make_pairs(t_ns, step, min_pair_dt_s, max_pair_dt_s)
            tau = t_ns.double() * 1e-9 + float(dt_cj_to_br[j])
            ok = ((tau[pairs[:, 0]] >= lo) & (tau[pairs[:, 1]] <= hi) if pairs.numel()
                  else torch.zeros(0, dtype=torch.bool, device=t_ns.device))
            pairs = pairs[ok]
            chain = pairs[:, 0] % step
            pos = pairs[:, 0] // step
            n_chain_len = int(math.ceil(t_ns.shape[0] / step))
            max_len = max(max_len, n_chain_len)
            a, b = tau[pairs[:, 0]], tau[pairs[:, 1]]
            integ = nn.ModuleList(ImuIntervalIntegrals(ti, di, a, b, quadrature) for ti, di in zip(imu_t_ns, dt_bi_to_br))
            used = torch.unique(pairs.reshape(-1))  # only these poses are evaluated (all inside the window)
            local = torch.zeros(t_ns.shape[0], dtype=torch.int64, device=t_ns.device)
            local[used] = torch.arange(used.shape[0], device=t_ns.device)
            self.cams.append({"step": step, "pairs": pairs, "local_pairs": local[pairs], "chain": chain + chain_offset,
                              "pos": pos, "tau_used": tau[used], "dt": b - a, "num_poses": int(t_ns.shape[0])})
            self.add_module(f"integrals_{j}", integ)
            pair_info.append({"step": step, "num_pairs": int(pairs.shape[0])})
            chain_offset += step
        self.num_chains, self.chain_len = chain_offset, max_len
        self.sigma_a, self.sigma_cam = sig, float(camera_position_sigma)
        self.pair_info = pair_info
        total = sum(p["num_pairs"] for p in pair_info)
        if total == 0:
            raise UnobservableError("VisualInertialAlignment: no pose pair lies inside the spline and IMU spans",
                                    {"pairs": pair_info, "window_s": (lo, hi)})

    # ------------------------------------------------------------------------------------------- #
    def _rows(self, spline, accels, R_br_bi, p_w_cj):
        """Whitened per-pair rows: lists of (chain, pos, J_vs (Q,R,3), J_ve, J_x (Q,R,nx), k (Q,R), tags)."""
        n, nc, nx = self.n_imus, self.n_cams, self.nx
        dtype, dev = accels[0].dtype, accels[0].device
        out = []
        col_pc = lambda j: (3 * j, 3 * j + 3)  # noqa: E731  (column ranges as (start, stop))
        col_pi = {i: (3 * nc + 3 * k, 3 * nc + 3 * k + 3) for k, i in enumerate(self.others)}
        bias0 = 3 * nc + 3 * len(self.others)
        eye = torch.eye(3, dtype=dtype, device=dev)
        for j in range(nc):
            cam = self._cam_on(j, dev)
            pr = cam["pairs"]
            if pr.shape[0] == 0:
                continue
            ev = spline.evaluate(cam["tau_used"], derivatives=1)
            R_all, C_all = ev.R, ev.R @ hat(ev.omega_b)
            lp = cam["local_pairs"]
            Rs, Re = R_all[lp[:, 0]], R_all[lp[:, 1]]
            Cs, Ce = C_all[lp[:, 0]], C_all[lp[:, 1]]
            D = p_w_cj[j][pr[:, 1]] - p_w_cj[j][pr[:, 0]]
            E = Re - Rs
            dt = cam["dt"].to(dtype)
            q = pr.shape[0]
            integ = getattr(self, f"integrals_{j}")
            for i in range(n):
                b, A, c, B, R0, R1 = integ[i](spline, accels[i], R_br_bi[i], self.estimate_accel_bias)
                blocks_v = {col_pc(j): Ce - Cs}
                blocks_p = {col_pc(j): E - Cs * dt[:, None, None]}
                if i in col_pi:
                    blocks_v[col_pi[i]] = -A
                    blocks_p[col_pi[i]] = -B
                if self.estimate_accel_bias:
                    sl = (bias0 + 3 * i, bias0 + 3 * i + 3)
                    blocks_v[sl] = -R0  # b = int R R_br_bi (f - bias) = b_meas - R0 bias
                    blocks_p[sl] = -R1
                blocks_v[(nx - 3, nx)] = dt[:, None, None] * eye
                blocks_p[(nx - 3, nx)] = 0.5 * (dt ** 2)[:, None, None] * eye
                jx = torch.cat([_place(blocks_v, q, nx, dtype, dev), _place(blocks_p, q, nx, dtype, dev)], dim=1)
                zeros = torch.zeros(q, 3, 3, dtype=dtype, device=dev)
                j_vs = torch.cat([eye.expand(q, 3, 3), dt[:, None, None] * eye], dim=1)
                j_ve = torch.cat([-eye.expand(q, 3, 3), zeros], dim=1)
                k = torch.cat([b, c - D], dim=1)
                sv = 1.0 / (self.sigma_a[i] * dt.sqrt())
                sp = 1.0 / torch.sqrt(2 * self.sigma_cam ** 2 + self.sigma_a[i] ** 2 * dt ** 3 / 3.0)
                wrow = torch.cat([sv[:, None].expand(q, 3), sp[:, None].expand(q, 3)], dim=1)  # (q, 6)
                out.append((cam["chain"], cam["pos"], j_vs * wrow[..., None], j_ve * wrow[..., None],
                            jx * wrow[..., None], k * wrow, (j, i)))
        return out

    def _cam_on(self, j: int, device) -> dict:
        """Camera j's pair layout with its tensors on ``device`` (the inputs' device; a no-op on CPU)."""
        return {k: v.to(device) if isinstance(v, Tensor) else v for k, v in self.cams[j].items()}

    def forward(self, spline, accels: Sequence[Tensor], R_br_bi: Sequence[Tensor], p_w_cj: Sequence[Tensor]):
        """See the class docstring. Runs on the device of ``accels`` (the spline and the other inputs must be
        there too). Under ``torch.func.vmap`` (batched inputs) the observability checks and the number-valued
        diagnostics are skipped (``diagnostics["batched"] = True``); the estimate is the same."""
        nx, n_ch, n_l = self.nx, self.num_chains, self.chain_len
        dtype, dev = accels[0].dtype, accels[0].device
        rows = self._rows(spline, accels, R_br_bi, p_w_cj)
        flat = n_ch * n_l
        d = torch.zeros(flat, 3, 3, dtype=dtype, device=dev)
        u = torch.zeros(flat, 3, 3, dtype=dtype, device=dev)
        hvx = torch.zeros(flat, 3, nx, dtype=dtype, device=dev)
        gv = torch.zeros(flat, 3, dtype=dtype, device=dev)
        hxx = torch.zeros(nx, nx, dtype=dtype, device=dev)
        gx = torch.zeros(nx, dtype=dtype, device=dev)
        used = torch.zeros(flat, dtype=dtype, device=dev)
        for chain, pos, js, je, jx, k, _ in rows:
            i_s = chain * n_l + pos
            i_e = i_s + 1
            d = d.index_add(0, i_s, js.transpose(1, 2) @ js).index_add(0, i_e, je.transpose(1, 2) @ je)
            u = u.index_add(0, i_s, js.transpose(1, 2) @ je)
            hvx = hvx.index_add(0, i_s, js.transpose(1, 2) @ jx).index_add(0, i_e, je.transpose(1, 2) @ jx)
            gv = gv.index_add(0, i_s, (js.transpose(1, 2) @ k[..., None])[..., 0])
            gv = gv.index_add(0, i_e, (je.transpose(1, 2) @ k[..., None])[..., 0])
            hxx = hxx + torch.einsum("qri,qrj->ij", jx, jx)
            gx = gx + torch.einsum("qri,qr->i", jx, k)
            used = used.index_add(0, i_s, torch.ones_like(i_s, dtype=dtype)).index_add(0, i_e, torch.ones_like(i_e, dtype=dtype))
        free = (used == 0).to(dtype)
        d = d + free[:, None, None] * torch.eye(3, dtype=dtype, device=dev)
        shape = (n_ch, n_l)
        s, rhs, z = schur_reduce(d.reshape(*shape, 3, 3), u.reshape(*shape, 3, 3)[:, :-1],
                                 hvx.reshape(*shape, 3, nx), gv.reshape(*shape, 3), hxx, gx)
        diag = {"pairs": self.pair_info, "num_unknowns": nx, "num_velocity_unknowns": int((used > 0).sum()) * 3}
        batched = is_batched(s, rhs)
        if batched:
            diag["batched"] = True
        else:
            self._observability(conditioning(s), diag)  # before solving: a rank-deficient S would not factor
        if self.gravity_norm is not None:
            x, s_t = solve_with_gravity_norm(s, rhs, self.gravity_norm)
        else:
            x, s_t = torch.linalg.solve(s, rhs), s
        if not batched:
            cond = conditioning(s_t)
            diag.update({"singular_values": cond["singular_values"], "condition_number": cond["condition_number"],
                         "std": cond["std"]})
            self._observability(cond, diag)
        zf = z.reshape(flat, 3, nx + 1)
        v = -(zf[..., nx] + (zf[..., :nx] @ x))  # (flat, 3)
        # residual RMS per (camera, IMU) in whitened units and per row type
        if not batched:
            rms = {}
            for chain, pos, js, je, jx, k, (j, i) in rows:
                i_s = chain * n_l + pos
                r = (js @ v[i_s][..., None])[..., 0] + (je @ v[i_s + 1][..., None])[..., 0] + jx @ x + k
                rms[f"cam{j}/imu{i}"] = float(r.detach().pow(2).mean().sqrt())
            diag["residual_rms_whitened"] = rms
        nc = self.n_cams
        p_c = x[: 3 * nc].reshape(nc, 3)
        p_o = x[3 * nc: 3 * nc + 3 * len(self.others)].reshape(-1, 3)
        zero = torch.zeros(1, 3, dtype=x.dtype, device=dev)
        p_i = torch.cat([p_o[self.others.index(i)][None] if i in self.others else zero for i in range(self.n_imus)])
        if self.estimate_accel_bias:
            b0 = 3 * nc + 3 * len(self.others)
            bias = x[b0: b0 + 3 * self.n_imus].reshape(self.n_imus, 3)
        else:
            bias = torch.zeros(self.n_imus, 3, dtype=dtype, device=dev)
        vels = []
        vv = v.reshape(n_ch, n_l, 3)
        off = 0
        for cam in self.cams:
            idx = torch.arange(cam["num_poses"], device=dev)
            vj = vv[off + idx % cam["step"], idx // cam["step"]]
            used_j = used.reshape(n_ch, n_l)[off + idx % cam["step"], idx // cam["step"]] > 0
            vels.append(torch.where(used_j[:, None], vj, torch.full_like(vj, float("nan"))))
            off += cam["step"]
        return VisualInertialAlignmentResult(p_c, p_i, x[nx - 3:], bias, vels, diag)

    def _observability(self, cond: dict, diag: dict):
        nc = self.n_cams
        std = cond["std"]
        names = [f"p_br_c{j}" for j in range(nc) for _ in range(3)] + \
                [f"p_br_b{i}" for i in self.others for _ in range(3)]
        lam = cond["eigenvalues"]
        bad_rank = lam[0] <= self.rcond * max(lam[-1], 1e-300)
        worst = max(std[: len(names)]) if names else 0.0
        if not bad_rank and worst <= self.max_position_std:
            return
        k = int(max(range(len(names)), key=lambda q: std[q])) if names else 0
        msg = (f"VisualInertialAlignment: {names[k] if names else 'gravity'} is unobservable (predicted std "
               f"{worst:.4g} m > {self.max_position_std} m; condition number {cond['condition_number']:.3g}). "
               "Lever arms need rotation about all three axes (E = R(t_e) - R(t_s) and the angular velocity "
               "must not vanish); ")
        if math.isfinite(worst) and not bad_rank:
            f = (worst / self.max_position_std) ** 2
            msg += f"this motion needs about {f:.1f}x more pose pairs, or ~{math.sqrt(f):.1f}x larger rotations."
        else:
            msg += "the normal matrix is rank deficient: there is no rotation to observe them with."
        diag["unobservable"] = names[k] if names else "gravity"
        diag.update({"singular_values": cond["singular_values"], "condition_number": cond["condition_number"],
                     "std": cond["std"]})
        if self.check:
            raise UnobservableError(msg, diag)
