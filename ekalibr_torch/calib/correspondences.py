"""Visual correspondences of the batch: which (time, pixel, board point) triples the reprojection cost sees.

Two modes (``CameraImuConfig.correspondences``):

* ``"window"``: one correspondence per valid circle per observation, the centre at the observation time t_ns
  (eKalibr's compiled-out SYNC_POINT_BASED).
* ``"async"`` (eKalibr's ASYNC_POINT_BASED, pipeline.md §6.2): for event cameras, whose detections carry the
  time-varying ellipse centre c(t) = pixels + center_velocity (t - t_ns) over span_ns = [first, last event],
  the centre is sampled every ``step_s`` (5 ms) across the span and each sample gets its own time in the
  continuous-time cost. The samples are placed symmetrically about the span's middle (eKalibr starts at the
  first event; the centred grid balances the lever of the velocity). Detections without velocities (frame
  cameras) keep their window centre.

The n samples of one circle in one window are not independent measurements: they are the values of one
fitted line c0 + v tau, so their errors are almost fully correlated. Each sample is therefore weighted by
1/sqrt(n): the n samples then carry the information of the window centre (sum of weights^2 = 1) plus the
velocity's (the spread of the sample times), instead of counting the same centre n times. The expected
sum of squared whitened residuals of a circle is then about 1 per axis whatever n is, so the noise
re-estimation counts circles, not samples (:attr:`Correspondences.effective_count`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.data import GridDetections
from ekalibr_torch.errors import ConfigError

MODES = ("window", "async")


@dataclass
class Correspondences:
    """M correspondences of one camera: t_ns (M,) int64 (camera clock), uv (M, 2) px, points_w (M, 3) m,
    weight_scale (M,) (multiplies 1/sigma_px), effective_count (independent observations, for the noise
    re-estimation), samples_per_circle (mean, 1 for window centres)."""

    t_ns: torch.Tensor
    uv: torch.Tensor
    points_w: torch.Tensor
    weight_scale: torch.Tensor
    effective_count: int
    samples_per_circle: float = 1.0


def sample_offsets_ns(span_ns: np.ndarray, step_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Sample times inside each span: (K,) index of the span, (K,) int64 times; n = floor(len/step) + 1 samples
    per span, centred on it (a span shorter than one step gives its middle)."""
    lo, hi = span_ns[:, 0], span_ns[:, 1]
    length = np.maximum(hi - lo, 0)
    n = length // step_ns + 1
    idx = np.repeat(np.arange(span_ns.shape[0]), n)
    first = np.repeat(np.cumsum(n) - n, n)
    k = np.arange(idx.shape[0]) - first
    start = lo + (length - (n - 1) * step_ns) // 2
    return idx, start[idx] + k * step_ns


def visual_correspondences(det: GridDetections, mode: str = "window", step_s: float = 0.005,
                           dtype=torch.float64) -> Correspondences:
    """The correspondences of one camera's detections in ``mode`` ("window" or "async", module docstring).

    Raises:
        ConfigError: unknown mode or step_s <= 0.
    """
    if mode not in MODES:
        raise ConfigError(f"stages.batch.correspondences: expected one of {list(MODES)}, got {mode!r}")
    _, t_obs, _, uv, pts = det.flat(dtype)
    n_obs = int(t_obs.shape[0])
    if mode == "window" or det.center_velocity is None or det.span_ns is None:
        return Correspondences(t_obs, uv, pts, torch.ones(n_obs, dtype=dtype), n_obs)
    if not (step_s > 0 and np.isfinite(step_s)):
        raise ConfigError(f"stages.batch.async_step_s: expected seconds > 0, got {step_s!r}")
    g, p = np.nonzero(det.valid)
    idx, t_s = sample_offsets_ns(det.span_ns[g], int(round(step_s * 1e9)))
    n = np.bincount(idx, minlength=g.shape[0])
    tau = (t_s - det.t_ns[g][idx]) * 1e-9
    pix = det.pixels[g, p][idx] + det.center_velocity[g, p][idx] * tau[:, None]
    w = 1.0 / np.sqrt(n[idx])
    return Correspondences(torch.as_tensor(t_s), torch.as_tensor(pix, dtype=dtype),
                           torch.as_tensor(det.board_points[p][idx], dtype=dtype), torch.as_tensor(w, dtype=dtype),
                           n_obs, float(idx.shape[0]) / max(1, n_obs))
