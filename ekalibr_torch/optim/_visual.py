"""Continuous-time reprojection (eKalibr V factor, pipeline.md §6.1).

r = w (pi(x_c) - uv), with the camera pose interpolated at tau = t + dt_cj_to_br on the splines:
    y   = R_w_br(tau)^T (P_w - p_w_br(tau))      board point in the reference frame br
    x_c = R_br_cj^T (y - p_br_cj)                 board point in the camera frame cj
and pi the camera model (intrinsics held fixed, as in eKalibr's batch stages). Points behind the camera or
outside the model's valid region get zero residual and zero Jacobian (they carry no information).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ekalibr_torch.errors import ShapeError
from ekalibr_torch.lie import _soa as soa
from ekalibr_torch.optim._costs import KnotFactor, Linearization, _SplineCost, _weight, frame_slots
from ekalibr_torch.optim._variables import RnKnots, SO3Knots, SO3Var, TimeOffsetVar, Values, VectorVar
from ekalibr_torch.spline import rn_local_weights
from ekalibr_torch.spline.jacobians import so3_local_soa

Tensor = torch.Tensor


def _projection_jacobian(project, x: Tensor):
    """uv (N, 2), valid (N,), d uv / d x (N, 2, 3): the projector's own ``with_jacobian(x)`` when it has one
    (an analytic form), else by forward mode (the 3 tangents stacked in the batch)."""
    from torch.func import jvp

    with_jacobian = getattr(project, "with_jacobian", None)
    if with_jacobian is not None:
        return with_jacobian(x)

    n = x.shape[0]
    xs = x.repeat(3, 1)
    tangent = torch.eye(3, dtype=x.dtype, device=x.device).repeat_interleave(n, dim=0)
    (uv, valid), (duv, _) = jvp(lambda p: project(p), (xs,), (tangent,))
    return uv[:n], valid[:n], duv.reshape(3, n, 2).permute(1, 2, 0)


@dataclass(eq=False)
class VisualProjectionCost(_SplineCost):
    """eKalibr V: continuous-time reprojection of board points, (N, 2) whitened by ``weight`` (1/sigma_px).

    Args:
        t: (N,) observation stamps on the camera clock (int64 ns or float s).
        uv: (N, 2) observed pixels. points_w: (N, 3) board points in w (metres).
        so3, pos: SO3Knots (R_w_br) and RnKnots (p_w_br) on one grid.
        project: camera projection, p_c (M, 3) -> (uv (M, 2), valid (M,)) (e.g. ``camera.project``).
        R_br_c: SO3Var, p_br_c: VectorVar(3), time_offset: TimeOffsetVar (dt_cj_to_br).
    """

    t: Tensor
    uv: Tensor
    points_w: Tensor
    so3: SO3Knots
    pos: RnKnots
    project: object
    R_br_c: SO3Var
    p_br_c: VectorVar
    time_offset: TimeOffsetVar | None = None
    weight: Tensor | float = 1.25
    loss: object = None
    name: str = "reprojection"
    dim: int = 2
    _input_fields = ("uv", "weight")

    def __post_init__(self):
        dt = self.so3.init.dtype
        self.uv = torch.as_tensor(self.uv, dtype=dt)
        self.points_w = torch.as_tensor(self.points_w, dtype=dt)
        n = self.uv.shape[0]
        if self.uv.ndim != 2 or self.uv.shape[1] != 2 or self.points_w.shape != (n, 3):
            raise ShapeError(f"{self.name}: uv must be (N, 2) and points_w (N, 3), got {tuple(self.uv.shape)} and "
                             f"{tuple(self.points_w.shape)}")
        if not self.pos.same_grid(self.so3):
            raise ShapeError(f"{self.name}: pos must share the knot grid of so3")
        t, keep = self._setup_time(self.t, self.so3, self.time_offset, n)
        self.weight = _weight(self.weight, n, self.uv, self.name)
        if not bool(keep.all()):
            t, self.uv, self.points_w = t[keep], self.uv[keep], self.points_w[keep]
            if self.weight.ndim:
                self.weight = self.weight[keep]
        self.t = t
        # the observations of one frame share one stamp: the spline is evaluated once per distinct stamp and
        # gathered per point (bit-identical to a per-point evaluation, ~50x fewer spline evaluations)
        self._t_frames, self._frame_of = torch.unique(t, return_inverse=True)
        self._frame_slots = frame_slots(self._frame_of, int(self._t_frames.shape[0]))

    @property
    def num_residuals(self) -> int:
        return int(self.uv.shape[0])

    def knot_vars(self):
        return [self.so3, self.pos]

    def border_vars(self):
        return [v for v in (self.R_br_c, self.p_br_c, self.time_offset) if v is not None]

    def so3_request(self):
        return None  # evaluated per frame (``_t_frames``), not shared with other costs

    def linearize(self, values: Values, jacobians: bool = True, cache: dict | None = None) -> Linearization:
        dt_ = self.uv.dtype
        rbc = values[self.R_br_c]
        pbc = values[self.p_br_c]
        off = self._offset(values, self.time_offset)
        to_free = self.time_offset is not None and not self.time_offset.fixed
        k = self.so3.order
        fi = self._frame_of
        # per frame (F stamps): segment, splines and their knot Jacobians
        s_f, u_f = self._segments(self.so3, self._t_frames, off, dt_)
        pl = self._gather(values[self.pos], s_f, k)  # (3, k, F)
        nder = 1 if (jacobians and to_free) else 0
        rot, om, _, jr, _, _ = so3_local_soa(self._gather(values[self.so3], s_f, k), u_f, self.so3.dt_s, nder,
                                             jacobians=jacobians,
                                             pairs=self._pairs(values, self.so3, s_f, jacobians, cache),
                                             need_rotation=True)
        b0_f = rn_local_weights(u_f, k, self.pos.dt_s, 0).T  # (k, F)
        # per point (N): gathered from its frame
        s = s_f[fi]
        rot_f = rot
        rot = rot_f[..., fi]
        b0 = b0_f[:, fi]
        p = (pl * b0_f).sum(1)[:, fi]  # (3, N)
        rt = soa.tr(rot)
        y = soa.mv(rt, self.points_w.T - p)  # (3, N) point in br
        x_c = (rbc.T @ (y - pbc[:, None])).T  # (N, 3)
        if jacobians:
            uv, valid, jp = _projection_jacobian(self.project, x_c)
        else:
            uv, valid = self.project(x_c)
            jp = None
        w = self.weight if self.weight.ndim == 0 else self.weight[:, None]
        mask = valid.to(dt_)[:, None]
        r = w * (uv - self.uv) * mask
        lin = Linearization(r, s)
        if not jacobians:
            return lin
        wj = (self.weight if self.weight.ndim == 0 else self.weight[:, None, None]) * mask[:, :, None]
        jx = wj * jp  # (N, 2, 3) d r / d x_c
        jy = jx @ rbc.T  # d r / d y
        jy_soa = jy.permute(1, 2, 0)  # (2, 3, N)
        if cache is not None and cache.get("factored") and not (self.so3.fixed and self.pos.fixed):
            lin.knot_factor = self._knot_factor(jy_soa, y, jr, soa.tr(rot_f), b0_f, s_f)
        else:
            if not self.so3.fixed:
                # d y = hat(y) J_R delta  (right perturbation of R_w_br)
                dy = soa.mm(soa.hat(y)[:, :, None], jr[..., fi])  # (3, 3, k, N)
                lin.knot_jac_soa[self.so3] = torch.einsum("abn,bckn->ackn", jy_soa, dy)
            if not self.pos.fixed:
                # d y / d P_j = -R^T b_j
                lin.knot_jac_soa[self.pos] = -torch.einsum("abn,bcn,kn->ackn", jy_soa, rt, b0)
        if not self.R_br_c.fixed:
            # row a of jx hat(x_c) is jx_a x x_c (no batched 3x3 matmul)
            lin.border_jac[self.R_br_c] = torch.linalg.cross(jx, x_c[:, None, :].expand_as(jx), dim=-1)
        if not self.p_br_c.fixed:
            lin.border_jac[self.p_br_c] = -jy
        if to_free:
            b1 = rn_local_weights(u_f, k, self.pos.dt_s, 1).T
            vel = (pl * b1).sum(1)[:, fi]
            dydt = -soa.cross(om[:, fi], y) - soa.mv(rt, vel)  # d/dtau of R^T (P - p)
            lin.border_jac[self.time_offset] = (jy * dydt.T[:, None, :]).sum(-1, keepdim=True)
        return lin

    def _knot_factor(self, jy_soa: Tensor, y: Tensor, jr_f: Tensor | None, rt_f: Tensor, b0_f: Tensor,
                     s_f: Tensor) -> KnotFactor:
        """The knot Jacobian of point n as K_n (2, 6) @ M_f(n) (6, k * p): dr/dy [hat(y) | I] times the per-frame
        d [rotation tangent of y; -p_w_br] / d knots (J_R of the frame, -R^T b_j)."""
        jy = jy_soa
        # row a of jy hat(y) is jy_a x y
        k_rot = torch.stack([soa.cross(jy[a], y) for a in range(jy.shape[0])])  # (2, 3, N)
        K = torch.cat([k_rot, jy], dim=1).permute(2, 0, 1)  # (N, 2, 6)
        nf, k = s_f.shape[0], self.so3.order
        M = {}
        if not self.so3.fixed:
            m_r = rt_f.new_zeros(nf, 6, k, 3)
            m_r[:, :3] = jr_f.permute(3, 0, 2, 1)
            M[self.so3] = m_r
        if not self.pos.fixed:
            m_p = rt_f.new_zeros(nf, 6, k, 3)
            m_p[:, 3:] = -(rt_f.permute(2, 0, 1)[:, :, None, :] * b0_f.T[:, None, :, None])
            M[self.pos] = m_p
        return KnotFactor(K, M, s_f, *self._frame_slots)
