"""Uniform cumulative B-splines of any order k >= 2 on R^d and SO(3), as nn.Modules.

Time base: int64 ns (``t0_ns``, ``dt_ns``); queries are int64 ns or floating seconds on the same clock,
plus an optional differentiable float offset in seconds.
"""
from ekalibr_torch.spline._kernels import get_backend, set_backend
from ekalibr_torch.spline._time import map_time
from ekalibr_torch.spline.basis import blending_matrix, cumulative_blending_matrix
from ekalibr_torch.spline.jacobians import SO3LocalJacobians, so3_local_jacobians
from ekalibr_torch.spline.fit import fit_rn_spline, fit_so3_spline, solve_banded_normal_equations
from ekalibr_torch.spline.local import rn_local_weights, so3_local_evaluate
from ekalibr_torch.spline.rn import RnSpline
from ekalibr_torch.spline.so3 import SO3Eval, SO3Spline

__all__ = [
    "RnSpline", "SO3Spline", "SO3Eval", "fit_rn_spline", "fit_so3_spline", "solve_banded_normal_equations",
    "so3_local_evaluate", "rn_local_weights", "blending_matrix", "cumulative_blending_matrix", "set_backend",
    "get_backend", "map_time", "SO3LocalJacobians", "so3_local_jacobians",
]
