"""What the camera-IMU and the multi-camera batches share: the per-camera variable record, the camera record,
1-sigma std devs of the extrinsics, per-group residual statistics and residual series for plots.

Residual groups are matched to their noise sigma by cost *object* (``{cost: group}``), never by the cost's name,
which :class:`ekalibr_torch.optim.Problem` renames when two costs share one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch._device import to_numpy
from ekalibr_torch.data.result import CameraCalibration
from ekalibr_torch.errors import UnobservableError
from ekalibr_torch.optim import residual_statistics
from ekalibr_torch.sensors.models import model_name

DEG = 180.0 / np.pi


@dataclass
class CameraBlock:
    """One camera's batch quantities: values (tensors) or optim variables. R: R_br_cj. p: p_br_cj [m].
    dt: dt_cj_to_br [s] (None for a multi-camera batch's reference camera, whose clock is the splines')."""

    R: object
    p: object
    dt: object

# what a covariance computation raises when the problem does not determine every parameter (a singular or
# indefinite Hessian): reported as "covariance not available", never fatal -- the estimate itself is valid
COVARIANCE_ERRORS = (UnobservableError, np.linalg.LinAlgError, torch.linalg.LinAlgError)


def camera_calibration(model) -> CameraCalibration:
    """The CalibrationResult record of a camera model (size, intrinsics, distortion, model name)."""
    return CameraCalibration(int(model.width), int(model.height), to_numpy(model.intrinsics),
                             to_numpy(model.distortion), model_name(model))


def stddev(cov, var, scale: float = 1.0) -> np.ndarray | None:
    """1-sigma std dev of a free variable (its tangent) times ``scale``; None without a covariance, for a fixed
    (or absent) variable."""
    if cov is None or var is None or var.fixed or var not in cov.offsets:
        return None
    return to_numpy(cov.stddev(var)) * scale


def extrinsic_stddev(cov, R_var, p_var, dt_var) -> tuple:
    """(rotation deg (3,), position mm (3,), time offset ms) std devs of one sensor's extrinsics (None each where
    unknown), the ``std_*`` fields of :class:`ekalibr_torch.data.result.Extrinsic`."""
    s_t = stddev(cov, dt_var, 1e3)
    return stddev(cov, R_var, DEG), stddev(cov, p_var, 1e3), None if s_t is None else float(s_t[0])


def solution_residuals(solution) -> dict:
    """{cost: (N, m) whitened residuals} of every cost at the solution (evaluated once, shared below)."""
    with torch.no_grad():
        return {c: c.residual(solution.values) for c in solution.problem.costs}


def group_statistics(solution, groups: dict, residuals: dict | None = None) -> dict:
    """{group: ResidualStats} of every cost of the solution (``optim.residual_statistics``, from ``residuals``
    of :func:`solution_residuals` where given), named by ``groups`` ({cost: group name}) where the cost is there,
    else by its own name."""
    stats = residual_statistics(solution, residuals)
    return {groups.get(c, c.name): stats[c.name] for c in solution.problem.costs}


def residual_summary(stats: dict, sigmas: dict | None = None, noise_scale: dict | None = None,
                     counts: dict | None = None) -> dict:
    """Per group: count, rms (physical units: rad/s, m/s^2, px, where the group's sigma is known), normalised_rms
    (in units of the *configured* sigma), noise_factor (re-estimation factor, 1 when none), chi2 per dof and the
    largest residual norm (both in units of the final sigma). ``counts``: independent observations of groups
    whose residuals are down-weighted for their correlation (asynchronous samples): their rms is per observation."""
    sigmas, noise_scale, counts = sigmas or {}, noise_scale or {}, counts or {}
    out = {}
    for n, s in stats.items():
        f = noise_scale.get(n, 1.0)
        c = (s.count / counts[n]) ** 0.5 if counts.get(n) else 1.0
        out[n] = {"count": s.count, "rms": c * (s.rms * sigmas[n] if n in sigmas else s.rms),
                  "normalised_rms": c * s.rms * f, "noise_factor": f, "chi2_per_dof": s.chi2_per_dof,
                  "max_norm": s.max_norm}
    return out


def group_residuals(solution, groups: dict, sigmas: dict, residuals: dict | None = None) -> dict:
    """{group: (t (N,) stamps, residuals (N, m) in physical units)} at the solution, for plots; ``groups``
    {cost: group name}, ``sigmas`` {group: sigma}, ``residuals`` as in :func:`group_statistics`."""
    out = {}
    residuals = residuals or {}
    with torch.no_grad():
        for cst in solution.problem.costs:
            g = groups.get(cst)
            if g is not None:
                r = residuals.get(cst)
                r = (cst.residual(solution.values) if r is None else r) * sigmas[g]
                out[g] = (cst.t.cpu().numpy(), r.cpu().numpy())
    return out
