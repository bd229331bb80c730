"""Problem structure and assembly of the sparse normal equations from per-residual Jacobian blocks.

Unknown ordering: all free knot variables interleaved knot by knot (knot i: [so3 dofs, position dofs,
...], P parameters per knot) -- so the knot block is banded with bandwidth order * P -- then the free
border variables in order of first appearance.

Assembly (no dense Jacobian, no Python loop over residuals): a cost's residuals are grouped by their
first active knot s; the per-residual blocks of one segment are stacked (padded to the largest count)
so that the segment Hessians J_s^T J_s are one batched matmul, then scattered into the band with
``index_add_`` over precomputed flat indices.
"""
from __future__ import annotations

import torch

from ekalibr_torch.errors import InvalidValueError, ShapeError
from ekalibr_torch.optim._costs import Cost, Linearization
from ekalibr_torch.optim._linear import NormalEquations
from ekalibr_torch.optim._robust import irls_weights
from ekalibr_torch.optim._variables import KnotVariable, NuisanceBlocks, Values, Variable

Tensor = torch.Tensor


class Problem:
    """A nonlinear least-squares problem: 0.5 sum_groups sum_n rho(|r_n|^2).

    Args:
        costs: residual groups (GyroCost, AccelCost, SO3Cost, PositionCost, KnotRegularization, PriorCost,
            AutoDiffCost, ...). Variables are collected from them; every free knot variable must share
            one knot grid (t0, dt, order, number of knots).
    """

    def __init__(self, costs: list[Cost]):
        if len(costs) == 0:
            raise InvalidValueError("Problem: needs at least one cost")
        names = [c.name for c in costs]
        if len(set(names)) != len(names):
            # keep names unique: they label the residual statistics and errors
            seen: dict[str, int] = {}
            for c in costs:
                i = seen.get(c.name, 0)
                seen[c.name] = i + 1
                if i:
                    c.name = f"{c.name}#{i}"
        self.costs = list(costs)
        knot_vars: list[KnotVariable] = []
        border_vars: list[Variable] = []
        for c in costs:
            for v in c.knot_vars():
                if v not in knot_vars:
                    knot_vars.append(v)
            for v in c.border_vars():
                if v not in border_vars and v not in knot_vars:
                    border_vars.append(v)
        self.all_vars = knot_vars + border_vars
        self.knot_vars = [v for v in knot_vars if not v.fixed]
        self.nuisance_vars = [v for v in border_vars if isinstance(v, NuisanceBlocks) and not v.fixed]
        self.border_vars = [v for v in border_vars if not v.fixed and not isinstance(v, NuisanceBlocks)]
        for c in costs:
            if any(isinstance(v, NuisanceBlocks) for v in c.border_vars()) and any(
                    not v.fixed for v in c.knot_vars()):
                raise InvalidValueError(f"Problem: cost {c.name!r} couples nuisance blocks with spline knots "
                                        "(nuisance blocks may only couple with border variables)")
        if self.knot_vars:
            g0 = self.knot_vars[0]
            for v in self.knot_vars[1:]:
                if not v.same_grid(g0):
                    raise ShapeError(f"Problem: knot variables {g0.name} and {v.name} must share one knot grid "
                                     "(t0, dt, order, number of knots)")
            self.n_knots = g0.num_knots
        else:
            self.n_knots = 0
        self.P = sum(v.dof_per_knot for v in self.knot_vars)
        self.knot_offset = {}
        o = 0
        for v in self.knot_vars:
            self.knot_offset[v] = o
            o += v.dof_per_knot
        self.nk = self.n_knots * self.P
        self.border_offset = {}
        o = 0
        for v in self.border_vars:
            self.border_offset[v] = o
            o += v.dof
        self.nb = o
        self.nuisance_offset = {}
        o = self.nk + self.nb
        for v in self.nuisance_vars:
            self.nuisance_offset[v] = o
            o += v.dof
        self.nd = o - self.nk - self.nb
        self.windows = {}
        bw = 1
        for c in costs:
            kv = [v for v in c.knot_vars() if not v.fixed]
            if kv:
                win = c.knot_window() if hasattr(c, "knot_window") else kv[0].order
                self.windows[c] = win
                bw = max(bw, win * self.P)
        self.bw = bw if self.nk else 1
        self._pattern_cache: dict = {}
        # shared SO(3) evaluations: merge the requests of costs with the same knots, times and offset
        self._so3_requests: dict = {}
        for c in costs:
            req = c.so3_request()
            if req is None:
                continue
            key, der, rot = req
            old = self._so3_requests.get(key, (0, False))
            self._so3_requests[key] = (max(old[0], der), old[1] or rot)
        ref = self.all_vars[0].init
        self.dtype, self.device = ref.dtype, ref.device

    # ------------------------------------------------------------------------------------------ values
    @property
    def num_parameters(self) -> int:
        return self.nk + self.nb + self.nd

    @property
    def num_residuals(self) -> int:
        return sum(c.num_residuals * c.dim for c in self.costs)

    def initial_values(self) -> Values:
        return Values({v: v.init.detach().clone() for v in self.all_vars})

    def retract(self, values: Values, dx: Tensor) -> Values:
        out = Values(values)
        if self.nk:
            xk = dx[: self.nk].reshape(self.n_knots, self.P)
            for v in self.knot_vars:
                o = self.knot_offset[v]
                out[v] = v.retract(values[v], xk[:, o: o + v.dof_per_knot].reshape(-1))
        for v in self.border_vars:
            o = self.nk + self.border_offset[v]
            out[v] = v.retract(values[v], dx[o: o + v.dof])
        for v in self.nuisance_vars:
            o = self.nuisance_offset[v]
            out[v] = v.retract(values[v], dx[o: o + v.dof])
        return out

    def parameter_norm(self, values: Values) -> float:
        free = self.knot_vars + self.border_vars + self.nuisance_vars
        return float(sum(float((values[v].double() ** 2).sum()) for v in free)) ** 0.5

    def bound_mask(self, values: Values, g: Tensor) -> Tensor:
        """True for parameters at an active box bound (the gradient points out of the box)."""
        mask = torch.zeros(self.num_parameters, dtype=torch.bool, device=g.device)
        for v in self.border_vars:
            if hasattr(v, "bounds"):
                i = self.nk + self.border_offset[v]
                x = float(values[v])
                lo, hi = v.bounds
                if (x <= lo and g[i] > 0) or (x >= hi and g[i] < 0):
                    mask[i] = True
        return mask

    # -------------------------------------------------------------------------------------------- cost
    def evaluate(self, values: Values, check: bool = False) -> tuple[float, dict[str, float]]:
        """Total cost 0.5 sum rho and the cost per group (non-finite residuals give inf, or raise if check)."""
        total = 0.0
        per = {}
        cache = {"requests": self._so3_requests}
        for c in self.costs:
            r = c.residual(values, cache)
            rho, _ = irls_weights(c.loss, r)
            val = 0.5 * float(rho.sum())
            if check:
                _check_finite(c, r)
            per[c.name] = val
            total += val
        return total, per

    def dense_jacobian(self, values: Values) -> tuple[Tensor, Tensor]:
        """(r (M,), J (M, n)) of all whitened residuals (no robust weights), densely -- tests / tiny problems."""
        rows_r, rows_j = [], []
        for c in self.costs:
            lin = c.linearize(values)
            n, m = lin.residual.shape
            j = torch.zeros(n, m, self.num_parameters, dtype=self.dtype, device=self.device)
            for var, jb in lin.knot_jac.items():
                if var.fixed:
                    continue
                win = jb.shape[2]
                o = self.knot_offset[var]
                for wi in range(win):
                    for pi in range(var.dof_per_knot):
                        col = (lin.first_knot + wi) * self.P + o + pi
                        j[torch.arange(n, device=j.device), :, col] += jb[:, :, wi, pi]
            for var, jb in lin.border_jac.items():
                if var.fixed:
                    continue
                o = self.nk + self.border_offset[var]
                j[:, :, o: o + var.dof] += jb
            for var, jb in lin.block_jac.items():
                if var.fixed:
                    continue
                d = var.block_dof
                for ci in range(d):
                    col = self.nuisance_offset[var] + lin.block_index[var] * d + ci
                    j[torch.arange(n, device=j.device), :, col] += jb[:, :, ci]
            rows_r.append(lin.residual.reshape(-1))
            rows_j.append(j.reshape(n * m, self.num_parameters))
        return torch.cat(rows_r), torch.cat(rows_j)

    # ------------------------------------------------------------------------------------ linearisation
    def linearize(self, values: Values, check: bool = False,
                  keep: dict | None = None) -> tuple[NormalEquations, float, dict]:
        """Normal equations (IRLS-weighted J^T J, J^T r) and the cost at ``values``. ``keep``: a dict that
        receives every cost's Linearization ({cost: lin}, e.g. for the covariance's scores)."""
        dt, dev = self.dtype, self.device
        nk, nb = self.nk, self.nb
        ab = torch.zeros(self.bw, max(nk, 0), dtype=dt, device=dev)
        bmat = torch.zeros(nk, nb, dtype=dt, device=dev)
        cmat = torch.zeros(nb, nb, dtype=dt, device=dev)
        g_k = torch.zeros(nk, dtype=dt, device=dev)
        g_b = torch.zeros(nb, dtype=dt, device=dev)
        nuis = {v: (torch.zeros(v.num_blocks, v.block_dof, v.block_dof, dtype=dt, device=dev),
                    torch.zeros(v.num_blocks, v.block_dof, dtype=dt, device=dev),
                    torch.zeros(nb, v.num_blocks, v.block_dof, dtype=dt, device=dev)) for v in self.nuisance_vars}
        total = 0.0
        per = {}
        # "factored": costs may hand their knot Jacobians as a KnotFactor (reduced per group below)
        cache = {"requests": self._so3_requests, "factored": True}
        for c in self.costs:
            lin = c.linearize(values, cache=cache)
            if keep is not None:
                keep[c] = lin
            r = lin.residual
            if check:
                _check_finite(c, r)
            rho, sw = irls_weights(c.loss, r)
            val = 0.5 * float(rho.sum())
            per[c.name] = val
            total += val
            if r.shape[0] == 0:  # e.g. a camera without observations in this block: no rows, nothing to add
                continue
            if c.loss is not None:
                r = r * sw[:, None]
            jk, base = self._knot_jacobian(c, lin)
            jb, bcols = self._border_jacobian(c, lin)
            if c.loss is not None:
                jk = None if jk is None else jk * sw  # SoA: N is the last dim
                jb = None if jb is None else jb * sw[:, None, None]
            n, m = r.shape
            if jb is not None:
                jbf = jb.reshape(n * m, -1)
                cmat[bcols[:, None], bcols[None, :]] += jbf.T @ jbf
                g_b[bcols] += jbf.T @ r.reshape(-1)
            for var, jd in lin.block_jac.items():
                if var.fixed:
                    continue
                if c.loss is not None:
                    jd = jd * sw[:, None, None]
                idx = lin.block_index[var]
                dmat, gd, emat = nuis[var]
                dmat.index_add_(0, idx, torch.einsum("nmi,nmj->nij", jd, jd))
                gd.index_add_(0, idx, torch.einsum("nmi,nm->ni", jd, r))
                if jb is not None:
                    loc = torch.zeros(var.num_blocks, jb.shape[-1], var.block_dof, dtype=dt, device=dev)
                    loc.index_add_(0, idx, torch.einsum("nmb,nmd->nbd", jb, jd))
                    emat[bcols] += loc.transpose(0, 1)
            if lin.knot_factor is not None:
                self._scatter_factor(c, lin.knot_factor, sw if c.loss is not None else None, r, jb, bcols, ab, g_k,
                                     bmat)
                continue
            if jk is None:
                continue
            self._scatter_knots(c, lin.first_knot, jk, r, jb, bcols, base, ab, g_k, bmat)
        return NormalEquations(ab, bmat, cmat, g_k, g_b, [nuis[v] for v in self.nuisance_vars]), total, per

    def _knot_jacobian(self, c: Cost, lin: Linearization):
        """(J (m, P_c, W, N) structure-of-arrays, base (W * P_c,) local -> global column offsets)."""
        kv = [v for v in c.knot_vars() if not v.fixed]
        if not kv or lin.knot_factor is not None:
            return None, None
        kv.sort(key=lambda v: self.knot_offset[v])
        blocks = [lin.knot_jac_soa[v] for v in kv]  # each (m, p, W, N)
        j = blocks[0] if len(blocks) == 1 else torch.cat(blocks, dim=1)
        return j, self._knot_base(c, kv)

    def _knot_base(self, c: Cost, kv: list):
        """(W * P_c,) local -> global column offsets of the free knot variables ``kv`` (sorted) of cost ``c``."""
        key = (id(c), "base")
        base = self._pattern_cache.get(key)
        if base is None:
            offs = torch.cat([torch.arange(v.dof_per_knot, device=self.device) + self.knot_offset[v] for v in kv])
            base = (torch.arange(self.windows[c], device=self.device)[:, None] * self.P + offs[None, :]).reshape(-1)
            self._pattern_cache[key] = base
        return base

    def _band_pattern(self, c: Cost, base: Tensor, L: int):
        """(lower-triangle entries of an L x L block, their flat offsets in the band at segment 0)."""
        key = (id(c), "tri", L)
        tri = self._pattern_cache.get(key)
        if tri is None:
            li, lj = torch.tril_indices(L, L, device=self.device)
            flat0 = (base[li] - base[lj]) * self.nk + base[lj]
            tri = (li * L + lj, flat0)
            self._pattern_cache[key] = tri
        return tri

    def _scatter_factor(self, c, kf, sw, r, jb, bcols, ab, g_k, bmat):
        """Band, gradient and knot-border blocks of a cost with factored knot Jacobians (``KnotFactor``):
        per group g, J_g^T J_g = M_g^T (sum_n K_n^T K_n) M_g and J_g^T [J_b | r] = M_g^T sum_n K_n^T [J_b | r]."""
        kv = [v for v in c.knot_vars() if not v.fixed]
        kv.sort(key=lambda v: self.knot_offset[v])
        base = self._knot_base(c, kv)
        K = kf.K if sw is None else kf.K * sw[:, None, None]
        n, m, q = K.shape
        if n == 0:
            return
        mats = [kf.M[v] for v in kv]  # each (G, q, W, p)
        M = (mats[0] if len(mats) == 1 else torch.cat(mats, dim=3))
        g = M.shape[0]
        M = M.reshape(g, q, -1)  # (G, q, L), w-major columns
        L = M.shape[-1]
        nbc = 0 if jb is None else jb.shape[-1]
        d = q + nbc + 1
        z = K.new_zeros(g * kf.group_size, m, d)  # the groups' [K | J_b | r] rows, zero-padded to group_size
        z[kf.slots, :, :q] = K
        if jb is not None:
            z[kf.slots, :, q: q + nbc] = jb
        z[kf.slots, :, -1] = r
        z = z.reshape(g, -1, d)
        zz = z.transpose(1, 2) @ z  # (G, d, d)
        mt = M.transpose(1, 2)
        h = mt @ zz[:, :q, :q] @ M  # (G, L, L)
        gt = mt @ zz[:, :q, q:]  # (G, L, nb_c + 1)
        tri_flat, flat0 = self._band_pattern(c, base, L)
        rows = kf.first_knot * self.P
        ab.view(-1).index_add_(0, (flat0[None, :] + rows[:, None]).reshape(-1),
                               torch.index_select(h.reshape(g, L * L), 1, tri_flat).reshape(-1))
        gidx = (rows[:, None] + base[None, :]).reshape(-1)
        g_k.index_add_(0, gidx, gt[:, :, -1].reshape(-1))
        if jb is not None:
            loc = torch.zeros(self.nk, jb.shape[-1], dtype=bmat.dtype, device=bmat.device)
            loc.index_add_(0, gidx, gt[:, :, :-1].reshape(-1, jb.shape[-1]))
            bmat[:, bcols] += loc

    def _border_jacobian(self, c: Cost, lin: Linearization):
        bv = [v for v in c.border_vars() if not v.fixed]
        if not bv:
            return None, None
        cols = []
        blocks = []
        for v in bv:
            jb = lin.border_jac.get(v)
            if jb is None:
                continue
            o = self.border_offset[v]
            cols.append(torch.arange(o, o + v.dof, device=self.device))
            blocks.append(jb)
        if not blocks:
            return None, None
        return torch.cat(blocks, dim=-1), torch.cat(cols)

    def _scatter_knots(self, c, s, jsoa, r, jb, bcols, base, ab, g_k, bmat):
        m, pc, win, n = jsoa.shape
        L = pc * win
        nseg = self.n_knots - self.windows[c] + 1
        counts = torch.bincount(s, minlength=nseg)
        cmax = int(counts.max())
        sorted_ = n <= 1 or bool((s[1:] >= s[:-1]).all())
        s0, s1 = (int(s[0]), int(s[-1])) if sorted_ and n else (0, -1)
        uniform = sorted_ and n == (s1 - s0 + 1) * cmax and bool((counts[s0: s1 + 1] == cmax).all())
        if not uniform:
            jk = jsoa.permute(3, 0, 2, 1).reshape(n, m, L)  # (N, m, W * P_c), w-major columns
        if uniform:
            # the common case (uniform sampling): every used segment has cmax residuals. One transposing
            # copy (m, P_c, W, seg, c) -> (seg, W, P_c, m, c) gives the stacked segment Jacobians J_s^T.
            used = s1 - s0 + 1
            jst = jsoa.reshape(m, pc, win, used, cmax).permute(3, 2, 1, 0, 4).reshape(used, L, m * cmax)
            js = jst.transpose(1, 2)
            h_seg = jst @ js
            rs = r.reshape(used, cmax, m).transpose(1, 2).reshape(used, m * cmax, 1)
            g_seg = (jst @ rs)[..., 0]
            b_seg = None
            if jb is not None:
                nb_c = jb.shape[-1]
                b_seg = jst @ jb.reshape(used, cmax, m, nb_c).transpose(1, 2).reshape(used, m * cmax, nb_c)
            seg_rows = torch.arange(s0, s1 + 1, device=s.device)
            use_pattern = (s0, used)
        elif cmax * nseg > 4 * n + 64:
            # very uneven: per-residual products
            h_seg = torch.einsum("nmi,nmj->nij", jk, jk)
            seg_rows = s
            g_seg = torch.einsum("nmi,nm->ni", jk, r)
            b_seg = torch.einsum("nmi,nmj->nij", jk, jb) if jb is not None else None
            use_pattern = None
        else:
            order = None if sorted_ else torch.argsort(s, stable=True)
            ss = s if order is None else s[order]
            starts = torch.cumsum(counts, 0) - counts
            pos = torch.arange(n, device=s.device) - starts[ss]
            idx = torch.full((nseg, cmax), n, dtype=torch.long, device=s.device)
            rows = torch.arange(n, device=s.device) if order is None else order
            idx[ss, pos] = rows
            jpad = torch.cat([jk, jk.new_zeros(1, m, L)], 0)
            rpad = torch.cat([r, r.new_zeros(1, m)], 0)
            js = jpad[idx].reshape(nseg, cmax * m, L)
            jst = js.transpose(1, 2)
            h_seg = jst @ js
            g_seg = (jst @ rpad[idx].reshape(nseg, cmax * m, 1))[..., 0]
            b_seg = None
            if jb is not None:
                jbpad = torch.cat([jb, jb.new_zeros(1, m, jb.shape[-1])], 0)
                b_seg = jst @ jbpad[idx].reshape(nseg, cmax * m, -1)
            seg_rows = torch.arange(nseg, device=s.device)
            use_pattern = (0, nseg)
        tri_flat, flat0 = self._band_pattern(c, base, L)
        if use_pattern is not None:
            key2 = (id(c), "flat", use_pattern, L)
            flat = self._pattern_cache.get(key2)
            if flat is None:
                flat = (flat0[None, :] + (seg_rows * self.P)[:, None]).reshape(-1)
                self._pattern_cache[key2] = flat
        else:
            flat = (flat0[None, :] + (seg_rows * self.P)[:, None]).reshape(-1)
        ab.view(-1).index_add_(0, flat, torch.index_select(h_seg.reshape(-1, L * L), 1, tri_flat).reshape(-1))
        gidx = ((seg_rows * self.P)[:, None] + base[None, :]).reshape(-1)
        g_k.index_add_(0, gidx, g_seg.reshape(-1))
        if b_seg is not None:
            loc = torch.zeros(self.nk, b_seg.shape[-1], dtype=bmat.dtype, device=bmat.device)
            loc.index_add_(0, gidx, b_seg.reshape(-1, b_seg.shape[-1]))
            bmat[:, bcols] += loc


def _check_finite(c: Cost, r: Tensor) -> None:
    bad = ~torch.isfinite(r).all(-1)
    if bool(bad.any()):
        i = int(torch.nonzero(bad)[0, 0])
        raise InvalidValueError(f"residual group '{c.name}': {int(bad.sum())} of {r.shape[0]} residuals are "
                                f"NaN/Inf (first at index {i}); check its measurements, weights and initial values")
