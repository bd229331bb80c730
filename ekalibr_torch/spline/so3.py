"""SO3Spline: cumulative uniform B-spline on SO(3), R_w_b(t) = R_s prod_j Exp(B~_j(u) Log(R_{s+j-1}^-1 R_{s+j})).

Knot parameterisation (why: a gradient step must stay on the group). Each knot rotation is stored as a
fixed reference quaternion ``q_ref_i`` (buffer) and a tangent Parameter ``delta_i`` (3,), with
``R_i = R(q_ref_i) Exp(delta_i)`` (a right, body-side perturbation). Any optimiser step on ``delta`` keeps
every knot a rotation; :meth:`SO3Spline.retract_` folds ``delta`` into ``q_ref`` and zeroes it (do this
between optimiser steps for Gauss-Newton, or never for plain SGD -- both are valid).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from ekalibr_torch._functorch import is_batched
from ekalibr_torch.errors import InvalidValueError, ShapeError
from ekalibr_torch.lie import matrix_to_quat, quat_exp, quat_log, quat_multiply, quat_conjugate, quat_to_matrix
from ekalibr_torch.spline._kernels import run_so3
from ekalibr_torch.spline._time import UniformGrid, check_segments, prepare_query, segment_and_u
from ekalibr_torch.spline.rn import _check_time_base, n_knots_for_range


class SO3Eval(NamedTuple):
    """Result of :meth:`SO3Spline.evaluate` for N queries.

    R: (N, 3, 3) R_w_b(t). omega_b: (N, 3) body angular velocity (R^T dR/dt = hat(omega_b)), rad/s, or None.
    alpha_b: (N, 3) d omega_b / dt, rad/s^2, or None. first_index: (N,) int64 first active knot.
    q: (N, 4) the same rotation as a (w, x, y, z) quaternion.
    """

    R: torch.Tensor
    omega_b: torch.Tensor | None
    alpha_b: torch.Tensor | None
    first_index: torch.Tensor
    q: torch.Tensor


class SO3Spline(UniformGrid, nn.Module):
    """Uniform cumulative B-spline of rotations R_w_b(t) (same time layout as :class:`RnSpline`).

    Args:
        knots: (n, 3, 3) rotation matrices or (n, 4) (w, x, y, z) quaternions, n >= order.
        t0_ns, dt_ns: start of the valid range and knot spacing (int ns).
        order: k >= 2.
    """

    def __init__(self, knots: torch.Tensor, t0_ns: int, dt_ns: int, order: int = 4):
        super().__init__()
        t0_ns, dt_ns, order = _check_time_base("SO3Spline", t0_ns, dt_ns, order)
        knots = torch.as_tensor(knots)
        if not knots.is_floating_point():
            knots = knots.to(torch.float64)
        if knots.ndim == 3 and knots.shape[1:] == (3, 3):
            q = matrix_to_quat(knots)
        elif knots.ndim == 2 and knots.shape[1] == 4:
            q = knots / torch.linalg.vector_norm(knots, dim=-1, keepdim=True)
        else:
            raise ShapeError(f"SO3Spline.knots: expected (n, 3, 3) rotations or (n, 4) wxyz quaternions, "
                             f"got {tuple(knots.shape)}")
        if q.shape[0] < order:
            raise ShapeError(f"SO3Spline.knots: need at least order={order} knots, got {q.shape[0]}")
        if not is_batched(q) and not bool(torch.isfinite(q).all()):  # under vmap: knots built per problem
            raise InvalidValueError("SO3Spline.knots: contains NaN/Inf (or a zero quaternion)")
        self.t0_ns, self.dt_ns, self.order = t0_ns, dt_ns, order
        self.register_buffer("q_ref", q.detach().clone())
        self.delta = nn.Parameter(torch.zeros(q.shape[0], 3, dtype=q.dtype, device=q.device))

    @classmethod
    def from_range(cls, t_start_ns: int, t_end_ns: int, dt_ns: int, order: int = 4,
                   dtype: torch.dtype = torch.float64, device=None) -> "SO3Spline":
        """Identity knots covering [t_start_ns, t_end_ns] (t_end inclusive)."""
        _check_time_base("SO3Spline.from_range", t_start_ns, dt_ns, order)
        n = n_knots_for_range(t_start_ns, t_end_ns, dt_ns, order)
        q = torch.zeros(n, 4, dtype=dtype, device=device)
        q[:, 0] = 1.0
        return cls(q, t_start_ns, dt_ns, order)

    # ----------------------------------------------------------------------------------------------- #
    @property
    def num_knots(self) -> int:
        return int(self.q_ref.shape[0])

    def knot_quaternions(self) -> torch.Tensor:
        """(n, 4) current knot quaternions (w, x, y, z), differentiable w.r.t. ``delta``."""
        return quat_multiply(self.q_ref, quat_exp(self.delta))

    def knot_rotations(self) -> torch.Tensor:
        """(n, 3, 3) current knot rotations R_w_b at the knots."""
        return quat_to_matrix(self.knot_quaternions())

    @torch.no_grad()
    def set_knots(self, knots: torch.Tensor) -> None:
        """Replace every knot ((n, 3, 3) or (n, 4) wxyz) and zero ``delta``."""
        knots = torch.as_tensor(knots, dtype=self.q_ref.dtype, device=self.q_ref.device)
        q = matrix_to_quat(knots) if knots.ndim == 3 else knots / knots.norm(dim=-1, keepdim=True)
        if q.shape != self.q_ref.shape:
            raise ShapeError(f"SO3Spline.set_knots: expected {self.num_knots} knots, got {q.shape[0]}")
        self.q_ref.copy_(q)
        self.delta.zero_()

    @torch.no_grad()
    def retract_(self) -> None:
        """Fold ``delta`` into ``q_ref`` (R_i <- R_i Exp(delta_i)) and zero ``delta``; the spline is unchanged."""
        q = self.knot_quaternions()
        self.q_ref.copy_(q / q.norm(dim=-1, keepdim=True))
        self.delta.zero_()

    # ----------------------------------------------------------------------------------------------- #
    def segment(self, t, offset_s=None, check: bool = True):
        return segment_and_u(t, offset_s, self.t0_ns, self.dt_ns, self.num_segments, self.q_ref.dtype,
                             "SO3Spline", self.num_knots, check, self.q_ref.device)

    def _deltas(self, q: torch.Tensor) -> torch.Tensor:
        """(n-1, 3) Log(R_{i-1}^-1 R_i) of consecutive knots."""
        return quat_log(quat_multiply(quat_conjugate(q[:-1]), q[1:]))

    def evaluate(self, t, offset_s=None, derivatives: int = 1) -> SO3Eval:
        """Rotation and (derivatives >= 1) body angular velocity, (derivatives >= 2) angular acceleration.

        Args:
            t: (N,) int64 ns or floating seconds on the spline clock.
            offset_s: seconds added to every query (float or tensor broadcastable to (N,)), differentiable.
            derivatives: 0, 1 or 2.
        """
        if derivatives not in (0, 1, 2):
            raise InvalidValueError(f"SO3Spline.evaluate: derivatives must be 0, 1 or 2, got {derivatives}")
        t, off = prepare_query(t, offset_s, self.q_ref.dtype, self.q_ref.device, "SO3Spline")
        q = self.knot_quaternions()
        d = self._deltas(q)  # (n-1, 3); delta_j of a query in segment s is d[s + j - 1]
        t0 = torch.tensor(self.t0_ns, dtype=torch.int64, device=t.device)
        s, rot, qq, omega, alpha = run_so3(q, d, t, t0, off, self.order, derivatives, self.dt_ns)
        check_segments(s, t, off, self.t0_ns, self.dt_ns, self.num_segments, "SO3Spline", self.num_knots)
        return SO3Eval(rot, omega, alpha, s, qq)

    def rotation(self, t, offset_s=None) -> torch.Tensor:
        """R_w_b(t), (N, 3, 3)."""
        return self.evaluate(t, offset_s, derivatives=0).R

    def forward(self, t, offset_s=None) -> torch.Tensor:
        return self.rotation(t, offset_s)

    def extra_repr(self) -> str:
        return (f"order={self.order}, knots={self.num_knots}, t0={self.t0_ns * 1e-9:.6f}s, dt={self.dt_s}s, "
                f"range=[{self.t_min_ns * 1e-9:.6f}, {self.t_max_ns * 1e-9:.6f})s")
