"""Optimisation variables: spline knot sets (the banded block) and small calibration parameters (the border).

A variable is an identity-hashed handle that carries its initial value, its manifold (tangent dimension
and retraction) and whether it is held constant; the values of a solve live in a separate
:class:`Values` mapping (variable -> tensor), never inside the variable. Every retraction is a *right*
perturbation, matching the spline knots (``R <- R Exp(delta)``).
"""
from __future__ import annotations

import math

import torch

from ekalibr_torch.errors import InvalidValueError, ShapeError
from ekalibr_torch.lie import matrix_to_quat, quat_exp, quat_multiply, quat_to_matrix, so3_exp

Tensor = torch.Tensor


class Variable:
    """Base class. ``dof``: tangent dimension; ``fixed``: held constant; ``name``: used in reports."""

    dof: int = 0
    kind: str = "variable"

    def __init__(self, value: Tensor, fixed: bool = False, name: str | None = None):
        self.init = value
        self.fixed = bool(fixed)
        self.name = name or f"{type(self).__name__}@{id(self) & 0xFFFF:04x}"

    def retract(self, value: Tensor, delta: Tensor) -> Tensor:
        """value (+) delta (delta has ``dof`` entries)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, dof={self.dof}, fixed={self.fixed})"


def _float(x, like: Tensor | None = None) -> Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x, dtype=torch.float64 if like is None else like.dtype)
    if not x.is_floating_point():
        x = x.to(torch.float64 if like is None else like.dtype)
    return x


# --------------------------------------------------------------------------------------------- knots
class KnotVariable(Variable):
    """A set of spline knots on a uniform grid (t0_ns, dt_ns, order); ``dof_per_knot`` parameters each."""

    dof_per_knot: int = 0

    def __init__(self, value: Tensor, t0_ns: int, dt_ns: int, order: int = 4, fixed: bool = False,
                 name: str | None = None):
        super().__init__(value, fixed, name)
        self.t0_ns, self.dt_ns, self.order = int(t0_ns), int(dt_ns), int(order)
        if value.shape[0] < self.order:
            raise ShapeError(f"{type(self).__name__} {self.name}: need >= order={order} knots, got {value.shape[0]}")

    @property
    def num_knots(self) -> int:
        return int(self.init.shape[0])

    @property
    def dof(self) -> int:  # type: ignore[override]
        return self.num_knots * self.dof_per_knot

    @property
    def dt_s(self) -> float:
        return self.dt_ns * 1e-9

    @property
    def t_min_s(self) -> float:
        return self.t0_ns * 1e-9

    @property
    def t_max_s(self) -> float:
        """Exclusive end of the valid range, seconds."""
        return (self.t0_ns + (self.num_knots - self.order + 1) * self.dt_ns) * 1e-9

    def same_grid(self, other: "KnotVariable") -> bool:
        return (self.t0_ns, self.dt_ns, self.order, self.num_knots) == (
            other.t0_ns, other.dt_ns, other.order, other.num_knots)


class SO3Knots(KnotVariable):
    """Knots of a cumulative SO(3) spline: value (n, 4) unit (w, x, y, z) quaternions of R_w_b."""

    dof_per_knot = 3
    kind = "so3_knots"

    def __init__(self, q_wxyz: Tensor, t0_ns: int, dt_ns: int, order: int = 4, fixed: bool = False,
                 name: str | None = "so3_knots"):
        q = _float(q_wxyz)
        if q.ndim == 3 and q.shape[1:] == (3, 3):
            q = matrix_to_quat(q)
        if q.ndim != 2 or q.shape[1] != 4:
            raise ShapeError(f"SO3Knots: expected (n, 4) wxyz quaternions or (n, 3, 3), got {tuple(q.shape)}")
        super().__init__(q / torch.linalg.vector_norm(q, dim=-1, keepdim=True), t0_ns, dt_ns, order, fixed, name)

    @classmethod
    def from_spline(cls, spline, fixed: bool = False, name: str | None = "so3_knots") -> "SO3Knots":
        return cls(spline.knot_quaternions().detach().clone(), spline.t0_ns, spline.dt_ns, spline.order, fixed, name)

    def to_spline(self, value: Tensor):
        from ekalibr_torch.spline import SO3Spline

        return SO3Spline(value.detach(), self.t0_ns, self.dt_ns, self.order)

    def retract(self, value: Tensor, delta: Tensor) -> Tensor:
        q = quat_multiply(value, quat_exp(delta.reshape(-1, 3)))
        return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


class RnKnots(KnotVariable):
    """Knots (control points) of an R^d B-spline: value (n, d)."""

    kind = "rn_knots"

    def __init__(self, knots: Tensor, t0_ns: int, dt_ns: int, order: int = 4, fixed: bool = False,
                 name: str | None = "rn_knots"):
        knots = _float(knots)
        if knots.ndim != 2:
            raise ShapeError(f"RnKnots: expected (n, d), got {tuple(knots.shape)}")
        super().__init__(knots, t0_ns, dt_ns, order, fixed, name)

    @property
    def dof_per_knot(self) -> int:  # type: ignore[override]
        return int(self.init.shape[1])

    @classmethod
    def from_spline(cls, spline, fixed: bool = False, name: str | None = "rn_knots") -> "RnKnots":
        return cls(spline.knots.detach().clone(), spline.t0_ns, spline.dt_ns, spline.order, fixed, name)

    def to_spline(self, value: Tensor):
        from ekalibr_torch.spline import RnSpline

        return RnSpline(value.detach(), self.t0_ns, self.dt_ns, self.order)

    def retract(self, value: Tensor, delta: Tensor) -> Tensor:
        return value + delta.reshape(value.shape)


# --------------------------------------------------------------------------------------------- border
class SO3Var(Variable):
    """A rotation (3, 3) (e.g. an extrinsic R_br_bi), right perturbation R <- R Exp(delta)."""

    dof = 3
    kind = "so3"

    def __init__(self, value: Tensor | None = None, fixed: bool = False, name: str | None = None):
        value = torch.eye(3, dtype=torch.float64) if value is None else _float(value)
        if value.shape == (4,):
            value = quat_to_matrix(value)
        if value.shape != (3, 3):
            raise ShapeError(f"SO3Var {name}: expected (3, 3) rotation or (4,) wxyz quaternion, "
                             f"got {tuple(value.shape)}")
        super().__init__(value, fixed, name)

    def retract(self, value: Tensor, delta: Tensor) -> Tensor:
        return value @ so3_exp(delta.reshape(3))


class VectorVar(Variable):
    """A Euclidean vector (d,): translations, biases, IMU map coefficients (6,)."""

    kind = "vector"

    def __init__(self, value: Tensor, fixed: bool = False, name: str | None = None):
        value = _float(value)
        if value.ndim != 1:
            raise ShapeError(f"VectorVar {name}: expected shape (d,), got {tuple(value.shape)}")
        super().__init__(value, fixed, name)
        self.dof = int(value.shape[0])

    def retract(self, value: Tensor, delta: Tensor) -> Tensor:
        return value + delta.reshape(value.shape)


def s2_basis(x: Tensor) -> Tensor:
    """(3, 2) orthonormal basis of the plane orthogonal to x (3,)."""
    n = x / torch.linalg.vector_norm(x)
    # the axis least aligned with n gives a well-conditioned first tangent
    axis = torch.zeros_like(n)
    axis[int(torch.argmin(n.abs()))] = 1.0
    b1 = torch.linalg.cross(n, axis)
    b1 = b1 / torch.linalg.vector_norm(b1)
    b2 = torch.linalg.cross(n, b1)
    return torch.stack([b1, b2], dim=-1)


class S2Var(Variable):
    """A vector of fixed norm (gravity, (3,)), 2-DoF tangent: x <- Exp(B delta) x with B = s2_basis(x)."""

    dof = 2
    kind = "s2"

    def __init__(self, value: Tensor, fixed: bool = False, name: str | None = "gravity"):
        value = _float(value)
        if value.shape != (3,):
            raise ShapeError(f"S2Var {name}: expected shape (3,), got {tuple(value.shape)}")
        if not float(torch.linalg.vector_norm(value)) > 0:
            raise InvalidValueError(f"S2Var {name}: the vector must be non-zero")
        super().__init__(value, fixed, name)

    def retract(self, value: Tensor, delta: Tensor) -> Tensor:
        return so3_exp(s2_basis(value) @ delta.reshape(2)) @ value


class TimeOffsetVar(Variable):
    """A time offset in seconds (0-d), box-bounded to [lower, upper] (absolute seconds).

    ``padding``: default half-width of the box around the initial value (eKalibr's TimeOffsetPadding).
    Residuals whose query interval [t + lower, t + upper] leaves a spline are dropped when built.
    """

    dof = 1
    kind = "time_offset"

    def __init__(self, value=0.0, fixed: bool = False, name: str | None = "time_offset",
                 padding: float = 0.01, bounds: tuple[float, float] | None = None):
        value = _float(value).reshape(())
        super().__init__(value, fixed, name)
        v = float(value)
        if fixed:
            self.bounds = (v, v)
        else:
            lo, hi = bounds if bounds is not None else (v - padding, v + padding)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= v <= hi):
                raise InvalidValueError(f"TimeOffsetVar {name}: need finite bounds with lower <= value <= upper, "
                                        f"got {lo} <= {v} <= {hi}")
            self.bounds = (float(lo), float(hi))

    def retract(self, value: Tensor, delta: Tensor) -> Tensor:
        return (value + delta.reshape(())).clamp(self.bounds[0], self.bounds[1])


class NuisanceBlocks(Variable):
    """M independent small blocks (e.g. per-frame poses, per-window velocities), eliminated by Schur
    complement before the knot/border solve (block-diagonal D, solved per block).

    value: (M, d) vectors (``manifold="vector"``) or (M, 4) wxyz quaternions (``manifold="so3"``, right
    perturbation, 3 DoF per block). A residual may touch one block of one NuisanceBlocks variable (and
    any border variables), but no spline knots.
    """

    kind = "nuisance"

    def __init__(self, value: Tensor, manifold: str = "vector", fixed: bool = False, name: str | None = "nuisance"):
        value = _float(value)
        if manifold not in ("vector", "so3"):
            raise InvalidValueError(f"NuisanceBlocks {name}: manifold must be 'vector' or 'so3', got {manifold!r}")
        if value.ndim != 2 or (manifold == "so3" and value.shape[1] != 4):
            raise ShapeError(f"NuisanceBlocks {name}: expected (M, d) (or (M, 4) for so3), got {tuple(value.shape)}")
        if manifold == "so3":
            value = value / torch.linalg.vector_norm(value, dim=-1, keepdim=True)
        super().__init__(value, fixed, name)
        self.manifold = manifold
        self.block_dof = 3 if manifold == "so3" else int(value.shape[1])
        self.num_blocks = int(value.shape[0])
        self.dof = self.num_blocks * self.block_dof

    def retract_rows(self, rows: Tensor, delta: Tensor) -> Tensor:
        """Retract gathered rows (..., p) by tangents (..., block_dof)."""
        if self.manifold == "so3":
            q = quat_multiply(rows, quat_exp(delta))
            return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
        return rows + delta

    def retract(self, value: Tensor, delta: Tensor) -> Tensor:
        return self.retract_rows(value, delta.reshape(self.num_blocks, self.block_dof))


class Values(dict):
    """Mapping variable -> value tensor (identity-keyed). ``values[var]``; ``values.spline(var)``."""

    def spline(self, var: KnotVariable):
        return var.to_spline(self[var])

    def detach(self) -> "Values":
        return Values({k: v.detach() for k, v in self.items()})
