"""Timeline segments of the camera-IMU batch (calib.segments): where the timeline breaks, what is kept, and
which knots the gap chain ties."""
import numpy as np
import torch

from ekalibr_torch.calib.correspondences import visual_correspondences
from ekalibr_torch.data.result import Extrinsic
from ekalibr_torch.calib.segments import break_timeline, gap_bridges, segment_batch_inputs
from ekalibr_torch.data import GridDetections
from ekalibr_torch.optim import RnKnots

S = 1_000_000_000


def _det(t_s, name="cam"):
    t = np.round(np.asarray(t_s) * S).astype(np.int64)
    g = t.shape[0]
    px = np.full((g, 2, 2), 100.0)
    return GridDetections(t, px, np.ones((g, 2), bool), np.array([[0.0, 0, 0], [0.05, 0, 0]]), 346, 260, name)


def test_gaps_of_half_a_second_split_and_short_segments_are_dropped():
    # 20 Hz tracking 0-3 s, gap 2 s, 5-8 s, gap 0.3 s (kept together), 8.3-9 s, gap 1 s, an 0.5 s stub
    t = np.concatenate([np.arange(0, 3.001, 0.05), np.arange(5, 8.001, 0.05), np.arange(8.3, 9.001, 0.05),
                        np.arange(10, 10.501, 0.05)])
    tl = break_timeline({"cam": _det(t)}, {"cam": 0.0}, 0.5, 1.0)
    seg = [(a / S, b / S) for a, b in tl.segments]
    # the 0.3 s gap does not split 5-9 s; the 0.5 s stub after the 1 s gap is too short
    assert np.allclose(seg, [(0, 3), (5, 9)], atol=1e-6)
    assert np.allclose(tl.gaps, [(3.0, 2.0)], atol=1e-6)
    # the camera's offset moves the segments onto the reference clock; a second camera fills the gap
    tl2 = break_timeline({"cam": _det(t), "cam2": _det(np.arange(2.8, 5.2, 0.05), "cam2")},
                         {"cam": 0.01, "cam2": 0.0}, 0.5, 1.0)
    assert len(tl2.segments) == 1 and abs(tl2.segments[0][0] / S - 0.01) < 1e-6


def test_batch_inputs_are_restricted_to_the_segments_only_when_there_are_gaps():
    t_cam = np.concatenate([np.arange(0, 3.001, 0.05), np.arange(5, 8.001, 0.05)])
    det = _det(t_cam)
    t_imu = torch.arange(0, 8 * S + 1, 5_000_000, dtype=torch.int64)
    data = {"imu0": (t_imu, torch.zeros(t_imu.shape[0], 3), torch.zeros(t_imu.shape[0], 3))}
    obs = {"cam": visual_correspondences(det)}
    ex = {"imu0": Extrinsic(), "cam": Extrinsic(dt_sensor_to_br=0.0)}
    tl, stamps = segment_batch_inputs({"cam": det}, ex, data, obs, 0.5, 1.0)
    t_kept = data["imu0"][0].numpy() * 1e-9
    assert len(tl.segments) == 2 and not np.any((t_kept > 3.0 + 1e-9) & (t_kept < 5.0 - 1e-9))
    assert t_kept.shape[0] == 601 + 601 - 0  # 0-3 s and 5-8 s at 200 Hz, both ends included
    assert obs["cam"].t_ns.shape[0] == 2 * t_cam.shape[0] and stamps.shape[0] == t_kept.shape[0] + 2 * t_cam.shape[0]
    # knots inside the gap (plus the edge knots whose support barely meets data) are chained
    knots = RnKnots(torch.zeros(170, 3, dtype=torch.float64), -S // 10, 50_000_000, 4, name="pos")
    (bridge,) = gap_bridges([knots], stamps)
    first = bridge.first.numpy()
    k_gap = (np.arange(170) * 0.05 - 0.1)  # knot times
    inner = k_gap[first][(k_gap[first] > 0.5) & (k_gap[first] < 7.5)]  # the grid's ends are weak too
    assert np.all((inner > 2.8) & (inner < 5.1)), inner
    assert inner.shape[0] >= int(2.0 / 0.05) - 3
    # without gaps nothing changes
    data2 = {"imu0": (t_imu, torch.zeros(t_imu.shape[0], 3), torch.zeros(t_imu.shape[0], 3))}
    det2 = _det(np.arange(0, 8.001, 0.05))
    obs2 = {"cam": visual_correspondences(det2)}
    tl2, stamps2 = segment_batch_inputs({"cam": det2}, ex, data2, obs2, 0.5, 1.0)
    assert len(tl2.segments) == 1 and stamps2 is None and data2["imu0"][0] is t_imu


def test_gap_chain_tends_to_one_spline_per_segment():
    """eKalibr fits one spline pair per segment; we chain the data-free knots of one grid. The segments share no
    data, so the chain over the gap is their only coupling: its pull on them falls with the weight w and its
    w -> 0 limit is the separate splines' fit (pose samples on 0-2 s and 4-6 s, 1 mm / 1 mrad noise, 0.05 s
    knots; the separate fits chain their own weak grid ends with the same w, so that only the gap differs)."""
    from ekalibr_torch.calib.multi_camera import fit_pose_splines
    from ekalibr_torch.lie import quat_exp, quat_to_matrix

    ms = 1_000_000
    rng = np.random.default_rng(0)
    t = np.concatenate([np.arange(0, 2000, 20), np.arange(4000, 6000, 20)]) * ms
    ts = t * 1e-9
    rv = np.stack([0.5 * np.sin(ts), 0.3 * np.cos(0.7 * ts), 0.2 * np.sin(1.3 * ts + 1)], 1)
    p = np.stack([np.sin(0.9 * ts), 0.5 * ts, np.cos(ts)], 1) + rng.normal(0, 1e-3, (len(t), 3))
    R = quat_to_matrix(quat_exp(torch.as_tensor(rv + rng.normal(0, 1e-3, rv.shape))))
    tt, P = torch.as_tensor(t), torch.as_tensor(p)
    halves = (slice(0, len(t) // 2), slice(len(t) // 2, None))

    def fit(sel, grid, w):
        return fit_pose_splines(tt[sel], R[sel], P[sel], grid, 10.0, 1e-3, 4, gap_bridge=w)[1]

    def pull_m(w):
        # the joint grid's knots 0-42 and 80-122 are those of the separate grids (same phase); 43-79 touch no data
        separate = [fit(halves[0], (0, 50 * ms, 43), w), fit(halves[1], (4000 * ms, 50 * ms, 43), w)]
        pos = fit(slice(None), (0, 50 * ms, 123), w)
        return max(float((pos.evaluate(tt[s]) - sp.evaluate(tt[s])).abs().max()) for s, sp in zip(halves, separate))

    pulls = [pull_m(w) for w in (1.0, 0.1, 0.01)]
    # w = 1 against a pose weight of 10 per m (the rough fit's): about one noise sigma, at the samples next to
    # the gap only; in the camera-IMU batch < 1e-5 sigma of the calibration (scripts/bench_segments.py)
    assert pulls[0] < 2e-3 and pulls[1] < 0.3 * pulls[0] and pulls[2] < 0.1 * pulls[1], pulls
    assert pulls[2] < 2e-5, pulls
