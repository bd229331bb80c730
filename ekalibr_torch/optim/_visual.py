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
from ekalibr_torch.lie import hat
from ekalibr_torch.lie import _soa as soa
from ekalibr_torch.optim._costs import Linearization, _SplineCost, _weight
from ekalibr_torch.optim._variables import RnKnots, SO3Knots, SO3Var, TimeOffsetVar, Values, VectorVar
from ekalibr_torch.spline import rn_local_weights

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

    @property
    def num_residuals(self) -> int:
        return int(self.uv.shape[0])

    def knot_vars(self):
        return [self.so3, self.pos]

    def border_vars(self):
        return [v for v in (self.R_br_c, self.p_br_c, self.time_offset) if v is not None]

    def so3_request(self):
        to_free = self.time_offset is not None and not self.time_offset.fixed
        return self._eval_key(), 1 if to_free else 0, True

    def linearize(self, values: Values, jacobians: bool = True, cache: dict | None = None) -> Linearization:
        dt_ = self.uv.dtype
        rbc = values[self.R_br_c]
        pbc = values[self.p_br_c]
        off = self._offset(values, self.time_offset)
        to_free = self.time_offset is not None and not self.time_offset.fixed
        k = self.so3.order
        s, u = self._segments(self.so3, self.t, off, dt_)
        pl = self._gather(values[self.pos], s, k)  # (3, k, N)
        nder = 1 if (jacobians and to_free) else 0
        rot, om, _, jr, _, _ = self._so3_shared(values, cache, s, u, nder, jacobians, True)
        b0 = rn_local_weights(u, k, self.pos.dt_s, 0).T  # (k, N)
        p = (pl * b0).sum(1)  # (3, N)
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
        if not self.so3.fixed:
            # d y = hat(y) J_R delta  (right perturbation of R_w_br)
            dy = soa.mm(soa.hat(y)[:, :, None], jr)  # (3, 3, k, N)
            lin.knot_jac_soa[self.so3] = torch.einsum("abn,bckn->ackn", jy_soa, dy)
        if not self.pos.fixed:
            # d y / d P_j = -R^T b_j
            lin.knot_jac_soa[self.pos] = -torch.einsum("abn,bcn,kn->ackn", jy_soa, rt, b0)
        if not self.R_br_c.fixed:
            lin.border_jac[self.R_br_c] = jx @ hat(x_c)
        if not self.p_br_c.fixed:
            lin.border_jac[self.p_br_c] = -jy
        if to_free:
            b1 = rn_local_weights(u, k, self.pos.dt_s, 1).T
            vel = (pl * b1).sum(1)
            dydt = -soa.cross(om, y) - soa.mv(rt, vel)  # d/dtau of R^T (P - p)
            lin.border_jac[self.time_offset] = (jy @ dydt.T[:, :, None])
        return lin
