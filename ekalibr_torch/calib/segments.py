"""Timeline segments of the camera-IMU batch (eKalibr ``BreakTimelineToSegments``, pipeline.md §5.7).

Where the board is not tracked for longer than ``max_gap_s`` (0.5 s), the recording splits into segments:
each camera's observation stamps (shifted by dt_cj_to_br onto the reference clock) are cut at such gaps,
segments with >= 2 observations and longer than ``min_length_s`` (1.0 s) are kept, and the cameras' segments
are merged (closer than ``max_gap_s``). The batch then uses observations and IMU factors only inside the
segments, so every segment has a trajectory of its own, tied to the others only through the calibration
parameters and gravity (the board frame is common).

eKalibr creates one spline pair per segment. The solver here holds one knot grid, so the segments are
disjoint knot ranges of one spline pair: a gap of 0.5 s at 0.05 s knots leaves >= 6 knots that no factor
touches, more than a cubic spline's 4-knot support, so no knot carries data of two segments. The knots in a
gap are tied to their neighbours by the weak knot-difference chain of the multi-camera batch
(``calib.multi_camera._GapBridge``), which keeps the normal equations regular without pulling the segments'
data (its stiffness is ~w^2 / gap knots against the data's ~1e6). Its w -> 0 limit is eKalibr's one spline
pair per segment; ``scripts/bench_segments.py --bridge-weights 1 0.01`` measures the calibration moving by
< 1e-5 sigma between the two weights (docs/pipeline.md, "Timeline segments").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ekalibr_torch.calib.multi_camera import _GapBridge, _gap_pairs, continuous_segments, merge_segments

GAP_BRIDGE_WEIGHT = 1.0


@dataclass
class Timeline:
    """segments: [(start_ns, end_ns)] on the reference-IMU clock, time order; gaps: [(start_s, length_s)]."""

    segments: list
    gaps: list

    def inside(self, t_ns) -> np.ndarray:
        """(N,) bool: the reference-clock stamps inside a segment."""
        t = np.asarray(t_ns, dtype=np.int64)
        ok = np.zeros(t.shape, dtype=bool)
        for a, b in self.segments:
            ok |= (t >= a) & (t <= b)
        return ok

    def covered_fraction(self, t_first_ns: int, t_last_ns: int) -> float:
        span = max(1, int(t_last_ns) - int(t_first_ns))
        return float(sum(b - a for a, b in self.segments)) / span

    def as_dict(self) -> dict:
        return {"segments_s": [[round(a * 1e-9, 4), round(b * 1e-9, 4)] for a, b in self.segments],
                "gaps_s": [[round(a, 4), round(n, 4)] for a, n in self.gaps]}


def break_timeline(detections: dict, dt_cj_to_br: dict, max_gap_s: float = 0.5,
                   min_length_s: float = 1.0) -> Timeline:
    """The segments of board tracking (module docstring).

    Args:
        detections: camera name -> GridDetections (camera clocks). dt_cj_to_br: camera name -> offset [s].
        max_gap_s: a gap this long or longer splits a segment. min_length_s: shorter segments are dropped.
    """
    segs = []
    for c, det in detections.items():
        t = np.asarray(det.t_ns, dtype=np.int64) + np.int64(round(float(dt_cj_to_br.get(c, 0.0)) * 1e9))
        segs += continuous_segments(t, max_gap_s, min_length_s)
    segs = merge_segments(segs, max_gap_s)
    gaps = [(b0 * 1e-9, (a1 - b0) * 1e-9) for (_, b0), (a1, _) in zip(segs[:-1], segs[1:])]
    return Timeline(segs, gaps)


def gap_bridges(knot_vars, factor_t_ns, weight: float | None = None) -> list:
    """Knot-difference chains over the knots of ``knot_vars`` (SO3Knots / RnKnots on one grid) that the
    factors at ``factor_t_ns`` (reference-clock stamps) leave (almost) untouched; [] when there are none.
    weight: per rad / m of knot difference; None: ``GAP_BRIDGE_WEIGHT`` (read at the call, so that
    scripts/bench_segments.py can show that the estimates do not depend on it)."""
    weight = GAP_BRIDGE_WEIGHT if weight is None else float(weight)
    k0 = knot_vars[0]
    pairs = _gap_pairs(torch.as_tensor(np.asarray(factor_t_ns, dtype=np.int64)), (k0.t0_ns, k0.dt_ns, k0.num_knots),
                       k0.order)
    if pairs.numel() == 0:
        return []
    return [_GapBridge(k, pairs, weight, f"{k.name} gap bridge") for k in knot_vars]


def restrict_to_segments(timeline: Timeline, imu_data: dict, imu_dt_s: dict, obs: dict, cam_dt_s: dict) -> np.ndarray:
    """Keep the IMU samples and visual correspondences inside the segments (in place: ``imu_data`` {name: (t,
    gyro, accel)} tensors on the IMU clock, ``obs`` {camera: Correspondences}); returns every kept factor's
    reference-clock stamp (for :func:`gap_bridges`)."""
    import dataclasses

    stamps = []
    for n, (t, g, a) in imu_data.items():
        t_br = t.cpu().numpy() + np.int64(round(float(imu_dt_s[n]) * 1e9))
        keep = torch.as_tensor(timeline.inside(t_br), device=t.device)
        imu_data[n] = (t[keep], g[keep], a[keep])
        stamps.append(t_br[keep.cpu().numpy()])
    for c, o in obs.items():
        t_br = o.t_ns.cpu().numpy() + np.int64(round(float(cam_dt_s[c]) * 1e9))
        keep = timeline.inside(t_br)
        k = torch.as_tensor(keep)
        obs[c] = dataclasses.replace(o, t_ns=o.t_ns[k], uv=o.uv[k], points_w=o.points_w[k],
                                     weight_scale=o.weight_scale[k],
                                     effective_count=int(round(o.effective_count * keep.mean())) if keep.size else 0)
        stamps.append(t_br[keep])
    return np.concatenate(stamps) if stamps else np.zeros(0, np.int64)


def segment_batch_inputs(detections: dict, extrinsics: dict, imu_data: dict, obs: dict, max_gap_s: float,
                         min_length_s: float):
    """The batch's timeline step: (Timeline, kept factor stamps) when board tracking has gaps (>= 2 segments),
    after restricting ``imu_data`` and ``obs`` to the segments in place; (Timeline, None) when it has none (the
    inputs stay as they are: a recording without gaps is calibrated exactly as before); (None, None) when
    ``max_gap_s`` <= 0 (segmentation off) or there is no camera. ``extrinsics``: {sensor: Extrinsic} (offsets)."""
    if max_gap_s <= 0 or not detections:
        return None, None
    dt = {n: e.dt_sensor_to_br for n, e in extrinsics.items()}
    tl = break_timeline(detections, dt, max_gap_s, min_length_s)
    if len(tl.segments) < 2:
        return tl, None
    return tl, restrict_to_segments(tl, imu_data, dt, obs, dt)
