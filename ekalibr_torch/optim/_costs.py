"""Residual groups ("costs"): batched residuals with analytic Jacobian blocks.

Each cost holds N measurements and the variables it depends on. ``residual(values)`` returns the whitened
residuals (N, m); ``linearize(values)`` also returns the Jacobian blocks: w.r.t. the k (= spline order)
active knots of every knot variable, (N, m, k, p), plus the first active knot of every residual, and
w.r.t. each free border variable, (N, m, dof). Nothing is ever assembled densely.

Time offsets ("exact" knot windows): a residual with a time-offset variable is evaluated at
tau = t + dt; its active knots are recomputed from the *current* dt at every linearisation, so the window
is always exactly the k knots that the residual touches (no padding needed for correctness; cubic splines
are C2, so the Jacobian w.r.t. dt is continuous across knot boundaries). Residuals whose interval
[t + lower, t + upper] (the offset's box bounds) leaves the spline are dropped at construction, as eKalibr
drops factors whose padded interval leaves the spline.

Residual definitions follow ekalibr_torch.sensors.imu (eKalibr factors G and A, pipeline.md §6.1).
"""
from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass, field

import torch

from ekalibr_torch.errors import InvalidValueError, ShapeError
from ekalibr_torch.lie import _soa as soa
from ekalibr_torch.lie import hat, so3_log
from ekalibr_torch.optim._variables import (KnotVariable, RnKnots, SO3Knots, SO3Var, TimeOffsetVar, Values, Variable,
                                            VectorVar, s2_basis)
from ekalibr_torch.spline import map_time, rn_local_weights
from ekalibr_torch.spline.jacobians import gather_pairs, so3_alpha_rate_soa, so3_local_soa, so3_pair_table
from ekalibr_torch.sensors.imu import upper_triangular

Tensor = torch.Tensor


@dataclass
class Linearization:
    """Residuals and Jacobian blocks of one cost at one point.

    residual: (N, m) whitened. first_knot: (N,) int64 first active knot (None without knot variables).
    knot_jac_soa: {knot var: (m, p, W, N)} Jacobian w.r.t. the W (= order) active knots, structure-of-arrays
    (``knot_jac`` gives the same as (N, m, W, p) views). border_jac: {var: (N, m, dof)}.
    """

    residual: Tensor
    first_knot: Tensor | None = None
    knot_jac_soa: dict = field(default_factory=dict)
    border_jac: dict = field(default_factory=dict)
    block_jac: dict = field(default_factory=dict)  # {NuisanceBlocks: (N, m, block_dof)}
    block_index: dict = field(default_factory=dict)  # {NuisanceBlocks: (N,) block of each residual}
    knot_factor: "KnotFactor | None" = None  # instead of knot_jac_soa, when the Problem asked for it

    @property
    def knot_jac(self) -> dict:
        """{knot var: (N, m, W, p)} (views of ``knot_jac_soa``)."""
        return {v: j.permute(3, 0, 2, 1) for v, j in self.knot_jac_soa.items()}


@dataclass
class KnotFactor:
    """Knot Jacobians in factored form, for residuals whose knot dependence goes through a few per-group
    quantities (the points of one camera frame share one pose): d r_n / d knots = K_n @ M_g(n).

    K: (N, m, q) per residual. M: {knot var: (G, q, W, p)} per group. first_knot: (G,) first active knot of
    each group. slots: (N,) place of each residual in the zero-padded (G, group_size) stack of its group
    (:func:`frame_slots`). The Problem reduces
    sum_n K_n^T K_n per group before multiplying by M (q x q instead of (W p) x (W p) per residual).
    """

    K: Tensor
    M: dict
    first_knot: Tensor
    slots: Tensor
    group_size: int


def frame_slots(group: Tensor, num_groups: int) -> tuple[Tensor, int]:
    """((N,) slot g * cmax + i of residual n, the i-th of its group g; cmax the largest group) of a (N,) group
    index: the layout of the padded per-group stacks (G, cmax, ...)."""
    n = group.shape[0]
    counts = torch.bincount(group, minlength=num_groups)
    cmax = int(counts.max()) if n else 0
    order = torch.argsort(group, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    slots = torch.empty(n, dtype=torch.long, device=group.device)
    slots[order] = group[order] * cmax + torch.arange(n, device=group.device) - starts[group[order]]
    return slots, cmax


def _seconds(t: Tensor) -> Tensor:
    return t.double() * 1e-9 if t.dtype == torch.int64 else t.double()


def _as_time(t, n: int | None, what: str) -> Tensor:
    t = torch.as_tensor(t)
    if t.ndim != 1 or (n is not None and t.shape[0] != n):
        raise ShapeError(f"{what}: times must have shape ({n if n is not None else 'N'},), got {tuple(t.shape)}")
    if not (t.dtype == torch.int64 or t.is_floating_point()):
        raise ShapeError(f"{what}: times must be int64 ns or floating seconds, got {t.dtype}")
    return t


def _map_derivative(x: Tensor) -> Tensor:
    """d (upper_triangular(v) x) / d v, (N, 3, 6) for x (N, 3)."""
    z = torch.zeros_like(x[:, 0])
    x0, x1, x2 = x.unbind(-1)
    return torch.stack([torch.stack([x0, z, z, x1, x2, z], -1),
                        torch.stack([z, x1, z, z, z, x2], -1),
                        torch.stack([z, z, x2, z, z, z], -1)], dim=1)


def _wb(w: Tensor, ndim: int) -> Tensor:
    """A scalar or (N,) weight shaped to broadcast against (N, ...) tensors of ``ndim`` dims."""
    return w if w.ndim == 0 else w.reshape((-1,) + (1,) * (ndim - 1))


def _check_bias_weights(bias_weights, bias, n: int, like: Tensor, what: str):
    """Validate a (N, K) bias interpolation matrix against a VectorVar(3K) bias (time-varying biases)."""
    if bias_weights is None:
        return None
    w = torch.as_tensor(bias_weights, dtype=like.dtype, device=like.device)
    if bias is None:
        raise ShapeError(f"{what}: bias_weights given without a bias variable")
    if w.ndim != 2 or w.shape[0] != n or 3 * w.shape[1] != bias.dof:
        raise ShapeError(f"{what}: bias_weights must be (N={n}, K) with the bias a VectorVar(3K={bias.dof}), "
                         f"got {tuple(w.shape)}")
    return w


def _bias_per_sample(values: Values, bias, bias_weights, like: Tensor) -> Tensor:
    """(3, N) bias at every sample ((3, 1) for a constant bias; zeros without a bias variable)."""
    if bias is None:
        return torch.zeros(3, 1, dtype=like.dtype, device=like.device)
    b = values[bias]
    if bias_weights is None:
        return b[:, None]
    return (bias_weights @ b.reshape(-1, 3)).T


def _bias_jacobian(wj: Tensor, bias_weights, n: int, like: Tensor) -> Tensor:
    """(N, 3, dof) whitened Jacobian of the residual by the bias (constant, or K interpolated knots)."""
    eye = torch.eye(3, dtype=like.dtype, device=like.device)
    if bias_weights is None:
        return (wj * eye).expand(n, 3, 3)
    k = bias_weights.shape[1]
    j = (bias_weights[:, None, :, None] * eye[None, :, None, :]).reshape(n, 3, 3 * k)
    return wj * j


class Cost:
    """Base class of a residual group. Subclasses set ``name``, ``loss``, ``dim`` and the methods below."""

    name: str = "cost"
    loss = None
    dim: int = 0
    _input_fields: tuple[str, ...] = ()

    def knot_vars(self) -> list[KnotVariable]:
        return []

    def border_vars(self) -> list[Variable]:
        return []

    def variables(self) -> list[Variable]:
        return [*self.knot_vars(), *self.border_vars()]

    @property
    def num_residuals(self) -> int:
        raise NotImplementedError

    def residual(self, values: Values, cache: dict | None = None) -> Tensor:
        return self.linearize(values, jacobians=False, cache=cache).residual

    def so3_request(self):
        """(key, derivatives, need_rotation) of the SO(3) spline evaluation this cost needs, or None.

        Costs that evaluate the same SO(3) knots at the same times with the same offset share one
        evaluation per linearisation (the Problem merges their requests)."""
        return None

    def linearize(self, values: Values, jacobians: bool = True, cache: dict | None = None) -> Linearization:
        raise NotImplementedError

    # differentiable inputs (measurements, weights) for implicit differentiation
    def inputs(self) -> dict[str, Tensor]:
        return {k: getattr(self, k) for k in self._input_fields if isinstance(getattr(self, k), torch.Tensor)}

    def with_inputs(self, **new: Tensor) -> "Cost":
        c = dataclasses.replace(self) if dataclasses.is_dataclass(self) else __import__("copy").copy(self)
        for k, v in new.items():
            object.__setattr__(c, k, v)
        return c


def _weight(w, n: int, like: Tensor, what: str) -> Tensor:
    w = torch.as_tensor(w, dtype=like.dtype, device=like.device)
    if w.ndim == 0:
        return w
    if w.shape != (n,):
        raise ShapeError(f"{what}.weight: expected a scalar or shape ({n},), got {tuple(w.shape)}")
    return w


_KEPT_TIMES: dict = {}  # id(t) -> (weakref to t, {(t_min_s, t_max_s, id(offset var)): (var ref, keep, t[keep])})


def _kept_times(t: Tensor, keep: Tensor, key: tuple) -> Tensor:
    """t[keep], one tensor object for every cost built from the same stamps ``t`` with the same grid span and
    time-offset variable (``key``): the gyro and accelerometer costs of one IMU then share their SO(3) spline
    evaluation (``_SplineCost._so3_shared`` matches queries by the identity of ``t``)."""
    entry = _KEPT_TIMES.get(id(t))
    if entry is None or entry[0]() is not t:
        tid = id(t)
        entry = (weakref.ref(t, lambda _r: _KEPT_TIMES.pop(tid, None)), {})
        _KEPT_TIMES[tid] = entry
    per_t = entry[1]
    k = (key[0], key[1], id(key[2]))
    hit = per_t.get(k)
    if hit is not None and hit[0]() is key[2] and torch.equal(hit[1], keep):
        return hit[2]
    kept = t[keep]
    per_t[k] = (weakref.ref(key[2]) if key[2] is not None else (lambda: None), keep, kept)
    return kept


class _SplineCost(Cost):
    """Shared machinery: time mapping onto a knot grid, validity filtering by the offset bounds."""

    def _setup_time(self, t, grid: KnotVariable, time_offset: TimeOffsetVar | None, n: int):
        t = _as_time(t, n, self.name)
        lo, hi = (time_offset.bounds if time_offset is not None else (0.0, 0.0))
        ts = _seconds(t)
        keep = (ts + lo >= grid.t_min_s) & (ts + hi < grid.t_max_s)
        self.num_dropped = int((~keep).sum())
        return t, keep

    def _setup_imu_samples(self, field: str) -> None:
        """Validate the (N, 3) IMU samples in ``field``, its weight and bias weights; drop the samples outside
        the knot grid (allowing for the offset bounds) from all of them, and set ``self.t``."""
        meas = getattr(self, field)
        n = meas.shape[0]
        self.bias_weights = _check_bias_weights(self.bias_weights, self.bias, n, meas, self.name)
        t, keep = self._setup_time(self.t, self.so3, self.time_offset, n)
        self.weight = _weight(self.weight, n, meas, self.name)
        if not bool(keep.all()):
            t = _kept_times(t, keep, (self.so3.t_min_s, self.so3.t_max_s, self.time_offset))
            setattr(self, field, meas[keep])
            if self.weight.ndim:
                self.weight = self.weight[keep]
            if self.bias_weights is not None:
                self.bias_weights = self.bias_weights[keep]
        self.t = t

    def _offset(self, values: Values, var: TimeOffsetVar | None):
        return None if var is None else values[var]

    def _segments(self, grid: KnotVariable, t: Tensor, offset, dtype):
        s, u = map_time(t, grid.t0_ns, offset, grid.dt_ns, dtype)
        return s.clamp(0, grid.num_knots - grid.order), u

    @staticmethod
    def _gather(knots: Tensor, s: Tensor, k: int) -> Tensor:
        """(c, k, N) structure-of-arrays gather of the k active knots (n, c) of every residual."""
        return knots.T[:, s[None, :] + torch.arange(k, device=s.device)[:, None]]

    def _eval_key(self):
        return (id(self.so3), id(self.t), id(self.time_offset))

    def _so3_shared(self, values, cache, s, u, derivatives: int, jacobians: bool, need_rotation: bool):
        """so3_local_soa at this cost's queries, shared with other costs through ``cache``."""
        key = None
        if cache is not None:
            key = (self._eval_key(), jacobians)
            hit = cache.get(key)
            if hit is not None and hit[0] is self.t and hit[1] >= derivatives and (hit[2] or not need_rotation):
                return hit[3]
            req = cache.get("requests", {}).get(self._eval_key())
            if req is not None:
                derivatives, need_rotation = max(derivatives, req[0]), need_rotation or req[1]
        ql = self._gather(values[self.so3], s, self.so3.order)
        out = so3_local_soa(ql, u, self.so3.dt_s, derivatives, jacobians=jacobians,
                            pairs=self._pairs(values, self.so3, s, jacobians, cache), need_rotation=need_rotation)
        if key is not None:
            cache[key] = (self.t, derivatives, need_rotation, out)
        return out

    @staticmethod
    def _pairs(values: Values, var: SO3Knots, s: Tensor, jacobians: bool, cache: dict | None = None):
        if not jacobians:
            return None
        key = ("pairs", id(var))
        table = cache.get(key) if cache is not None else None
        if table is None:
            table = so3_pair_table(values[var])
            if cache is not None:
                cache[key] = table
        return gather_pairs(table, s, var.order)


# ------------------------------------------------------------------------------------------------ gyro
@dataclass(eq=False)
class GyroCost(_SplineCost):
    """eKalibr G: r = w (M_g R_g_a R_br_bi^T omega_br(t + dt) + b_g - gyro), (N, 3), whitened by ``weight``.

    Args:
        t: (N,) IMU stamps (int64 ns or float s on the spline clock before the offset).
        gyro: (N, 3) rad/s. so3: SO3Knots of R_w_br. weight: scalar or (N,) (e.g. 1/sigma).
        bias, gyro_map, R_g_a, R_br_bi, time_offset: optional variables (VectorVar(3), VectorVar(6),
            SO3Var, SO3Var, TimeOffsetVar); omitted ones are zero / identity.
        bias_weights: optional (N, K) interpolation matrix for a time-varying bias: the bias is then a
            VectorVar(3K) of K knots (row-major (K, 3)) and sample n sees sum_k W[n, k] b_k (e.g. piecewise
            linear in time, see :func:`ekalibr_torch.optim.bias_interpolation`).
    """

    t: Tensor
    gyro: Tensor
    so3: SO3Knots
    weight: Tensor | float = 1.0
    bias: VectorVar | None = None
    gyro_map: VectorVar | None = None
    R_g_a: SO3Var | None = None
    R_br_bi: SO3Var | None = None
    time_offset: TimeOffsetVar | None = None
    bias_weights: Tensor | None = None
    loss: object = None
    name: str = "gyro"
    dim: int = 3
    _input_fields = ("gyro", "weight")

    def __post_init__(self):
        self.gyro = torch.as_tensor(self.gyro, dtype=self.so3.init.dtype)
        if self.gyro.ndim != 2 or self.gyro.shape[1] != 3:
            raise ShapeError(f"{self.name}: gyro must be (N, 3), got {tuple(self.gyro.shape)}")
        self._setup_imu_samples("gyro")

    @property
    def num_residuals(self) -> int:
        return int(self.gyro.shape[0])

    def knot_vars(self):
        return [self.so3]

    def border_vars(self):
        return [v for v in (self.bias, self.gyro_map, self.R_g_a, self.R_br_bi, self.time_offset) if v is not None]

    def so3_request(self):
        to_free = self.time_offset is not None and not self.time_offset.fixed
        return self._eval_key(), 2 if to_free else 1, False

    def _params(self, values):
        dt, dev = self.gyro.dtype, self.gyro.device
        eye = torch.eye(3, dtype=dt, device=dev)
        b = _bias_per_sample(values, self.bias, self.bias_weights, self.gyro)
        ident = torch.tensor([1.0, 1, 1, 0, 0, 0], dtype=dt, device=dev)
        v = values[self.gyro_map] if self.gyro_map is not None else ident
        rga = values[self.R_g_a] if self.R_g_a is not None else eye
        rbi = values[self.R_br_bi] if self.R_br_bi is not None else eye
        return b, v, rga, rbi

    def linearize(self, values: Values, jacobians: bool = True, cache: dict | None = None) -> Linearization:
        b, v, rga, rbi = self._params(values)
        off = self._offset(values, self.time_offset)
        m_g = upper_triangular(v)
        c = m_g @ rga @ rbi.T
        w = _wb(self.weight, 2)
        need_alpha = jacobians and self.time_offset is not None and not self.time_offset.fixed
        s, u = self._segments(self.so3, self.t, off, self.gyro.dtype)
        _, om, al, _, jw, _ = self._so3_shared(values, cache, s, u, 2 if need_alpha else 1, jacobians, False)
        r = w * ((soa.const_mm(c, om) + b).T - self.gyro)
        lin = Linearization(r, s)
        if not jacobians:
            return lin
        wj = _wb(self.weight, 3)
        if not self.so3.fixed:
            lin.knot_jac_soa[self.so3] = self.weight * soa.const_mm(c, jw)
        n = r.shape[0]
        if self.bias is not None and not self.bias.fixed:
            lin.border_jac[self.bias] = _bias_jacobian(wj, self.bias_weights, n, r)
        x = om.T @ rbi  # (R_br_bi^T omega)^T, (N, 3)
        if self.gyro_map is not None and not self.gyro_map.fixed:
            lin.border_jac[self.gyro_map] = wj * _map_derivative(x @ rga.T)
        if self.R_g_a is not None and not self.R_g_a.fixed:
            lin.border_jac[self.R_g_a] = -wj * ((m_g @ rga) @ hat(x))
        if self.R_br_bi is not None and not self.R_br_bi.fixed:
            lin.border_jac[self.R_br_bi] = wj * ((m_g @ rga) @ hat(x))
        if need_alpha:
            lin.border_jac[self.time_offset] = (w * soa.const_mm(c, al).T)[..., None]
        return lin


# ----------------------------------------------------------------------------------------------- accel
@dataclass(eq=False)
class AccelCost(_SplineCost):
    """eKalibr A: r = w (M_a R_br_bi^T f_br(t + dt) + b_a - accel), (N, 3), whitened by ``weight``.

    f_br = R_w_br^T (a_w - g_w) + alpha_b x p + omega_b x (omega_b x p) (p = p_br_bi), exactly
    :func:`ekalibr_torch.sensors.imu.predict_accel`.

    Args:
        t: (N,) stamps. accel: (N, 3) m/s^2. so3, pos: SO3Knots of R_w_br and RnKnots (d=3) of p_w_br on the
            same grid. gravity: S2Var (free, norm kept) or VectorVar / tensor (3,) (fixed).
        bias, accel_map, R_br_bi, p_br_bi, time_offset: optional variables.
        bias_weights: optional (N, K) interpolation matrix of a time-varying bias (as in :class:`GyroCost`).
    """

    t: Tensor
    accel: Tensor
    so3: SO3Knots
    pos: RnKnots
    gravity: Variable | Tensor
    weight: Tensor | float = 1.0
    bias: VectorVar | None = None
    accel_map: VectorVar | None = None
    R_br_bi: SO3Var | None = None
    p_br_bi: VectorVar | None = None
    time_offset: TimeOffsetVar | None = None
    bias_weights: Tensor | None = None
    loss: object = None
    name: str = "accel"
    dim: int = 3
    _input_fields = ("accel", "weight")

    def __post_init__(self):
        self.accel = torch.as_tensor(self.accel, dtype=self.so3.init.dtype)
        if self.accel.ndim != 2 or self.accel.shape[1] != 3:
            raise ShapeError(f"{self.name}: accel must be (N, 3), got {tuple(self.accel.shape)}")
        if not self.pos.same_grid(self.so3) or self.pos.dof_per_knot != 3:
            raise ShapeError(f"{self.name}: pos must be a 3-D RnKnots on the same knot grid as so3")
        if not isinstance(self.gravity, Variable):
            self.gravity = torch.as_tensor(self.gravity, dtype=self.accel.dtype)
        self._setup_imu_samples("accel")

    @property
    def num_residuals(self) -> int:
        return int(self.accel.shape[0])

    def knot_vars(self):
        return [self.so3, self.pos]

    def border_vars(self):
        g = [self.gravity] if isinstance(self.gravity, Variable) else []
        return g + [v for v in (self.bias, self.accel_map, self.R_br_bi, self.p_br_bi, self.time_offset)
                    if v is not None]

    def so3_request(self):
        to_free = self.time_offset is not None and not self.time_offset.fixed
        return self._eval_key(), 2 if self.p_br_bi is not None else (1 if to_free else 0), True

    def linearize(self, values: Values, jacobians: bool = True, cache: dict | None = None) -> Linearization:
        dt_, dev = self.accel.dtype, self.accel.device
        eye = torch.eye(3, dtype=dt_, device=dev)
        g = values[self.gravity] if isinstance(self.gravity, Variable) else self.gravity
        b = _bias_per_sample(values, self.bias, self.bias_weights, self.accel)
        ident = torch.tensor([1.0, 1, 1, 0, 0, 0], dtype=dt_, device=dev)
        v = values[self.accel_map] if self.accel_map is not None else ident
        rbi = values[self.R_br_bi] if self.R_br_bi is not None else eye
        p = values[self.p_br_bi] if self.p_br_bi is not None else None
        lever_on = p is not None and (not self.p_br_bi.fixed or bool((p != 0).any()))
        off = self._offset(values, self.time_offset)
        m_a = upper_triangular(v)
        c = m_a @ rbi.T
        w = _wb(self.weight, 2)
        to_free = self.time_offset is not None and not self.time_offset.fixed
        k = self.so3.order
        s, u = self._segments(self.so3, self.t, off, dt_)
        ql = self._gather(values[self.so3], s, k)
        pl = self._gather(values[self.pos], s, k)  # (3, k, N)
        nder = 2 if lever_on else (1 if (jacobians and to_free) else 0)
        rot, om, al, jr, jw, ja = self._so3_shared(values, cache, s, u, nder, jacobians, True)
        b2 = rn_local_weights(u, k, self.pos.dt_s, 2).T  # (k, N)
        acc = (pl * b2).sum(1)  # (3, N)
        rt = soa.tr(rot)
        y = soa.mv(rt, acc - g[:, None])  # R^T (a - g)
        f = y
        if lever_on:
            pe = p[:, None].expand_as(y)
            wxp = soa.cross(om, pe)
            f = y + soa.cross(al, pe) + soa.cross(om, wxp)
        r = w * ((soa.const_mm(c, f) + b).T - self.accel)
        lin = Linearization(r, s)
        if not jacobians:
            return lin
        wj = _wb(self.weight, 3)
        wt = self.weight  # broadcasts against trailing N
        n = r.shape[0]
        if not self.so3.fixed:
            jt = soa.mm(soa.hat(y)[:, :, None], jr)  # (3, 3, k, N)
            if lever_on:
                hp = hat(p)
                mw = soa.hat(wxp) + soa.mm(soa.hat(om), hp[:, :, None])
                jt = jt - soa.const_mm(hp, ja) - soa.mm(mw[:, :, None], jw)
            lin.knot_jac_soa[self.so3] = wt * soa.const_mm(c, jt)
        if not self.pos.fixed:
            crt = soa.const_mm(c, rt)  # (3, 3, N)
            lin.knot_jac_soa[self.pos] = (wt * crt)[:, :, None] * b2
        if isinstance(self.gravity, Variable) and not self.gravity.fixed:
            if self.gravity.dof == 2:
                dg = hat(g) @ s2_basis(g)  # d g / d theta = -hat(g) B; r has -R^T g
            else:
                dg = -torch.eye(3, dtype=dt_, device=dev)
            jg = soa.const_mm(c, torch.einsum("lin,lj->ijn", rot, dg))  # (3, dof, N)
            lin.border_jac[self.gravity] = (wt * jg).permute(2, 0, 1)
        if self.bias is not None and not self.bias.fixed:
            lin.border_jac[self.bias] = _bias_jacobian(wj, self.bias_weights, n, r)
        fi = f.T @ rbi  # (R_br_bi^T f)^T
        if self.accel_map is not None and not self.accel_map.fixed:
            lin.border_jac[self.accel_map] = wj * _map_derivative(fi)
        if self.R_br_bi is not None and not self.R_br_bi.fixed:
            lin.border_jac[self.R_br_bi] = wj * (m_a @ hat(fi))
        if self.p_br_bi is not None and not self.p_br_bi.fixed:
            hw = soa.hat(om)
            lin.border_jac[self.p_br_bi] = (wt * soa.const_mm(c, soa.hat(al) + soa.mm(hw, hw))).permute(2, 0, 1)
        if to_free:
            b3 = rn_local_weights(u, k, self.pos.dt_s, 3).T
            jerk = (pl * b3).sum(1)
            dfdt = -soa.cross(om, y) + soa.mv(rt, jerk)
            if lever_on:
                dal = self._alpha_rate(ql, u)
                dfdt = dfdt + soa.cross(dal, pe) + soa.cross(al, wxp) + soa.cross(om, soa.cross(al, pe))
            lin.border_jac[self.time_offset] = (w * soa.const_mm(c, dfdt).T)[..., None]
        return lin

    def _alpha_rate(self, ql, u):
        """d alpha_b / d t (3, N), analytic (spline.jacobians.so3_alpha_rate_soa)."""
        return so3_alpha_rate_soa(ql, u, self.so3.dt_s)


# ---------------------------------------------------------------------------------------------- poses
@dataclass(eq=False)
class SO3Cost(_SplineCost):
    """Rotation constraint, r = w Log(R_meas^-1 R(t + dt)) (eKalibr S, ``form="meas_inv_spline"``)
    or r = w Log(R(t + dt) R_meas^-1) (CTraj / the benchmark, ``form="spline_meas_inv"``). Both have the same
    cost |r|^2; the residual vectors differ by the rotation R_meas.

    Args: t (N,), R_meas (N, 3, 3) R_w_b samples, so3: SO3Knots, weight, time_offset.
    """

    t: Tensor
    R_meas: Tensor
    so3: SO3Knots
    weight: Tensor | float = 1.0
    time_offset: TimeOffsetVar | None = None
    form: str = "meas_inv_spline"
    loss: object = None
    name: str = "so3"
    dim: int = 3
    _input_fields = ("R_meas", "weight")

    def __post_init__(self):
        self.R_meas = torch.as_tensor(self.R_meas, dtype=self.so3.init.dtype)
        if self.R_meas.ndim != 3 or self.R_meas.shape[1:] != (3, 3):
            raise ShapeError(f"{self.name}: R_meas must be (N, 3, 3), got {tuple(self.R_meas.shape)}")
        if self.form not in ("meas_inv_spline", "spline_meas_inv"):
            raise InvalidValueError(f"{self.name}: form must be 'meas_inv_spline' or 'spline_meas_inv', "
                                    f"got {self.form!r}")
        t, keep = self._setup_time(self.t, self.so3, self.time_offset, self.R_meas.shape[0])
        self.weight = _weight(self.weight, self.R_meas.shape[0], self.R_meas, self.name)
        if not bool(keep.all()):
            t, self.R_meas = t[keep], self.R_meas[keep]
            if self.weight.ndim:
                self.weight = self.weight[keep]
        self.t = t

    @property
    def num_residuals(self) -> int:
        return int(self.R_meas.shape[0])

    def knot_vars(self):
        return [self.so3]

    def border_vars(self):
        return [self.time_offset] if self.time_offset is not None else []

    def so3_request(self):
        to_free = self.time_offset is not None and not self.time_offset.fixed
        return self._eval_key(), 1 if to_free else 0, True

    def _err_rot(self, rot):
        rm = self.R_meas
        return rm.transpose(-1, -2) @ rot if self.form == "meas_inv_spline" else rot @ rm.transpose(-1, -2)

    def linearize(self, values: Values, jacobians: bool = True, cache: dict | None = None) -> Linearization:
        off = self._offset(values, self.time_offset)
        w = _wb(self.weight, 2)
        to_free = jacobians and self.time_offset is not None and not self.time_offset.fixed
        s, u = self._segments(self.so3, self.t, off, self.R_meas.dtype)
        rot, om, _, jr, _, _ = self._so3_shared(values, cache, s, u, 1 if to_free else 0, jacobians, True)
        e = so3_log(self._err_rot(rot.permute(2, 0, 1)))
        r = w * e
        lin = Linearization(r, s)
        if not jacobians:
            return lin
        a = soa.right_jacobian_inv(e.T)  # (3, 3, N)
        if self.form == "spline_meas_inv":
            a = soa.mm(a, self.R_meas.permute(1, 2, 0))
        if not self.so3.fixed:
            lin.knot_jac_soa[self.so3] = self.weight * soa.mm(a[:, :, None], jr)
        if to_free:
            lin.border_jac[self.time_offset] = (w * soa.mv(a, om).T)[..., None]
        return lin


@dataclass(eq=False)
class PositionCost(_SplineCost):
    """Position constraint r = w (p(t + dt) - p_meas) on an RnKnots spline (eKalibr P with derivative 0).

    ``derivative`` > 0 constrains a time derivative instead (velocity, acceleration)."""

    t: Tensor
    p_meas: Tensor
    pos: RnKnots
    weight: Tensor | float = 1.0
    time_offset: TimeOffsetVar | None = None
    derivative: int = 0
    loss: object = None
    name: str = "position"
    _input_fields = ("p_meas", "weight")

    def __post_init__(self):
        self.p_meas = torch.as_tensor(self.p_meas, dtype=self.pos.init.dtype)
        if self.p_meas.ndim != 2 or self.p_meas.shape[1] != self.pos.dof_per_knot:
            raise ShapeError(f"{self.name}: p_meas must be (N, {self.pos.dof_per_knot}), "
                             f"got {tuple(self.p_meas.shape)}")
        self.dim = self.pos.dof_per_knot
        t, keep = self._setup_time(self.t, self.pos, self.time_offset, self.p_meas.shape[0])
        self.weight = _weight(self.weight, self.p_meas.shape[0], self.p_meas, self.name)
        if not bool(keep.all()):
            t, self.p_meas = t[keep], self.p_meas[keep]
            if self.weight.ndim:
                self.weight = self.weight[keep]
        self.t = t

    @property
    def num_residuals(self) -> int:
        return int(self.p_meas.shape[0])

    def knot_vars(self):
        return [self.pos]

    def border_vars(self):
        return [self.time_offset] if self.time_offset is not None else []

    def linearize(self, values: Values, jacobians: bool = True, cache: dict | None = None) -> Linearization:
        off = self._offset(values, self.time_offset)
        w = _wb(self.weight, 2)
        k = self.pos.order
        s, u = self._segments(self.pos, self.t, off, self.p_meas.dtype)
        pl = self._gather(values[self.pos], s, k)  # (d, k, N)
        bw = rn_local_weights(u, k, self.pos.dt_s, self.derivative)  # (N, k)
        r = w * ((pl * bw.T).sum(1).T - self.p_meas)
        lin = Linearization(r, s)
        if not jacobians:
            return lin
        d = self.dim
        eye = torch.eye(d, dtype=r.dtype, device=r.device)
        if not self.pos.fixed:
            lin.knot_jac_soa[self.pos] = (self.weight * bw.T)[None, None] * eye[:, :, None, None]
        if self.time_offset is not None and not self.time_offset.fixed:
            b1 = rn_local_weights(u, k, self.pos.dt_s, self.derivative + 1)
            lin.border_jac[self.time_offset] = (w * (pl * b1.T).sum(1).T)[..., None]
        return lin
