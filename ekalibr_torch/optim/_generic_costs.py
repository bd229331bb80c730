"""Generic residual groups: knot regularisation, priors on calibration parameters, autodiff user costs."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ekalibr_torch.errors import InvalidValueError, ShapeError
from ekalibr_torch.lie import quat_log, so3_log, so3_right_jacobian_inv
from ekalibr_torch.optim._costs import Cost, Linearization, _wb, _weight
from ekalibr_torch.optim._variables import KnotVariable, NuisanceBlocks, S2Var, SO3Knots, SO3Var, Values, Variable

Tensor = torch.Tensor


# ------------------------------------------------------------------------------------ regularisation
@dataclass(eq=False)
class KnotRegularization(Cost):
    """eKalibr R: r_i = w Log(R_i) (SO3Knots) or r_i = w P_i (RnKnots), one residual per knot."""

    knots: KnotVariable
    weight: Tensor | float = 1e-3
    loss: object = None
    name: str = "knot_regularization"
    _input_fields = ("weight",)

    def __post_init__(self):
        self.dim = self.knots.dof_per_knot
        self.weight = _weight(self.weight, self.knots.num_knots, self.knots.init, self.name)

    @property
    def num_residuals(self) -> int:
        return self.knots.num_knots

    def knot_vars(self):
        return [self.knots]

    def linearize(self, values: Values, jacobians: bool = True, cache: dict | None = None) -> Linearization:
        x = values[self.knots]
        w = _wb(self.weight, 2)
        so3 = isinstance(self.knots, SO3Knots)
        e = quat_log(x) if so3 else x
        s = torch.arange(x.shape[0], device=x.device)
        lin = Linearization(w * e, s)
        if jacobians and not self.knots.fixed:
            wj = _wb(self.weight, 3)
            j = so3_right_jacobian_inv(e) if so3 else torch.eye(self.dim, dtype=x.dtype, device=x.device).expand(
                x.shape[0], self.dim, self.dim)
            lin.knot_jac_soa[self.knots] = (wj * j).permute(1, 2, 0)[:, :, None, :]
        return lin

    def knot_window(self) -> int:
        return 1


# --------------------------------------------------------------------------------------------- priors
@dataclass(eq=False)
class PriorCost(Cost):
    """Prior on one border variable, r = w (x (-) prior): Log(R_prior^T R) for SO3Var, x - prior otherwise.

    (eKalibr's PR / PP / PT priors between two sensors reduce to this when the second sensor is the
    reference; relative priors are a custom cost.)"""

    var: Variable
    prior: Tensor
    weight: Tensor | float = 1.0
    loss: object = None
    name: str = "prior"
    _input_fields = ("prior", "weight")

    def __post_init__(self):
        if isinstance(self.var, (KnotVariable, S2Var)):
            raise InvalidValueError(f"{self.name}: PriorCost supports SO3Var, VectorVar and TimeOffsetVar")
        self.prior = torch.as_tensor(self.prior, dtype=self.var.init.dtype)
        self.dim = self.var.dof
        self.weight = torch.as_tensor(self.weight, dtype=self.var.init.dtype)

    @property
    def num_residuals(self) -> int:
        return 1

    def border_vars(self):
        return [self.var]

    def linearize(self, values: Values, jacobians: bool = True, cache: dict | None = None) -> Linearization:
        x = values[self.var]
        if isinstance(self.var, SO3Var):
            e = so3_log(self.prior.transpose(-1, -2) @ x)
            j = so3_right_jacobian_inv(e)
        else:
            e = (x - self.prior).reshape(-1)
            j = torch.eye(self.dim, dtype=x.dtype, device=x.device)
        lin = Linearization((self.weight * e)[None])
        if jacobians and not self.var.fixed:
            lin.border_jac[self.var] = (self.weight * j)[None]
        return lin


# --------------------------------------------------------------------------------------------- custom
@dataclass(eq=False)
class AutoDiffCost(Cost):
    """A user residual on border variables and (optionally) one set of nuisance blocks, with Jacobians by
    forward-mode autodiff.

    ``fn(*values, **data) -> (N, m)`` receives the current value of each variable in ``variables_`` (in
    order) and the tensors in ``data`` (the differentiable inputs for implicit gradients). For a
    :class:`NuisanceBlocks` variable it receives the (N, p) rows ``value[blocks[var]]`` of each residual's
    block. Border Jacobians come from ``torch.func.jacfwd``; block Jacobians from one ``jvp`` per block
    tangent component over the whole batch. Use it for priors, relative constraints, bundle adjustment
    with per-frame poses (nuisance) and shared intrinsics (border), toy problems.
    """

    fn: object
    variables_: list
    data: dict = field(default_factory=dict)
    blocks: dict = field(default_factory=dict)
    loss: object = None
    name: str = "autodiff"

    def __post_init__(self):
        nuis = [v for v in self.variables_ if isinstance(v, NuisanceBlocks)]
        if len(nuis) > 1 or any(v not in self.blocks for v in nuis):
            raise InvalidValueError(f"{self.name}: at most one NuisanceBlocks variable, with its (N,) block index "
                                    "in ``blocks``")
        r = self.fn(*self._args({v: v.init for v in self.variables_}), **self.data)
        if r.ndim != 2:
            raise ShapeError(f"{self.name}: fn must return (N, m) residuals, got {tuple(r.shape)}")
        self.dim = int(r.shape[1])
        self._n = int(r.shape[0])

    def _args(self, vals: dict) -> list:
        return [vals[v][self.blocks[v]] if isinstance(v, NuisanceBlocks) else vals[v] for v in self.variables_]

    @property
    def num_residuals(self) -> int:
        return self._n

    def border_vars(self):
        return list(self.variables_)

    def inputs(self) -> dict[str, Tensor]:
        return {k: v for k, v in self.data.items() if isinstance(v, torch.Tensor)}

    def with_inputs(self, **new: Tensor) -> "AutoDiffCost":
        c = __import__("copy").copy(self)
        c.data = {**self.data, **new}
        return c

    def linearize(self, values: Values, jacobians: bool = True, cache: dict | None = None) -> Linearization:
        from torch.func import jacfwd, jvp

        vals = {v: values[v] for v in self.variables_}
        args = self._args(vals)
        lin = Linearization(self.fn(*args, **self.data))
        if not jacobians:
            return lin
        for i, var in enumerate(self.variables_):
            if var.fixed:
                continue
            if isinstance(var, NuisanceBlocks):
                rows = args[i]
                n = rows.shape[0]

                def g(d, i=i, var=var, rows=rows):
                    aa = list(args)
                    aa[i] = var.retract_rows(rows, d)
                    return self.fn(*aa, **self.data)

                zero = torch.zeros(n, var.block_dof, dtype=rows.dtype, device=rows.device)
                cols = []
                for c in range(var.block_dof):
                    tan = torch.zeros_like(zero)
                    tan[:, c] = 1.0
                    cols.append(jvp(g, (zero,), (tan,))[1])
                lin.block_jac[var] = torch.stack(cols, dim=-1)
                lin.block_index[var] = self.blocks[var]
                continue

            def f(d, i=i, var=var):
                aa = list(args)
                aa[i] = var.retract(vals[var], d)
                return self.fn(*aa, **self.data)

            zero = torch.zeros(var.dof, dtype=args[i].dtype, device=args[i].device)
            lin.border_jac[var] = jacfwd(f)(zero)
        return lin
