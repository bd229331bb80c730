"""Asynchronous visual correspondences (calib.correspondences): sample times, pixels on the time-varying centre,
weights that count one circle once, and the pass-through of detections without velocities."""
import numpy as np
import pytest
import torch

from ekalibr_torch.calib.correspondences import sample_offsets_ns, visual_correspondences
from ekalibr_torch.data import GridDetections
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.sim import default_scenario, simulate


def test_sample_offsets_are_centred_steps_inside_each_span():
    span = np.array([[0, 20_000_000], [100, 103], [1_000, 1_000 + 12_000_000]], dtype=np.int64)
    idx, t = sample_offsets_ns(span, 5_000_000)
    assert idx.tolist() == [0] * 5 + [1] + [2] * 3
    assert t[:5].tolist() == [0, 5e6, 10e6, 15e6, 20e6]
    assert t[5] == 101  # shorter than a step: its middle
    mid = 1_000 + 6_000_000
    assert t[6:].tolist() == [mid - 5_000_000, mid, mid + 5_000_000]
    assert np.all((t >= span[idx, 0]) & (t <= span[idx, 1]))


def _det_with_motion():
    # two observations of a 3-point board moving at known pixel velocities
    t = np.array([1_000_000_000, 1_050_000_000], dtype=np.int64)
    px = np.array([[[10.0, 20.0], [30.0, 40.0], [-1, -1]], [[11.0, 21.0], [31.0, 41.0], [50.0, 60.0]]])
    valid = np.array([[True, True, False], [True, True, True]])
    vel = np.array([[[100.0, -50.0], [0.0, 10.0], [0, 0]], [[-20.0, 0.0], [5.0, 5.0], [1.0, 2.0]]])
    span = np.stack([t - 10_000_000, t + 10_000_000], 1)
    pts = np.array([[0.0, 0, 0], [0.05, 0, 0], [0.1, 0, 0]])
    return GridDetections(t, px, valid, pts, 346, 260, "cam", None, vel, span)


def test_async_samples_follow_the_time_varying_centre_with_unit_weight_per_circle():
    det = _det_with_motion()
    c = visual_correspondences(det, "async", 0.005)
    assert c.effective_count == 5 and c.samples_per_circle == 5.0
    assert c.t_ns.shape == (25,) and c.uv.shape == (25, 2)
    # every sample lies on c(t) = pixels + v (t - t_g) of its circle
    g, p = np.nonzero(det.valid)
    k = np.repeat(np.arange(5), 5)
    tau = (c.t_ns.numpy() - det.t_ns[g][k]) * 1e-9
    expect = det.pixels[g, p][k] + det.center_velocity[g, p][k] * tau[:, None]
    assert np.allclose(c.uv.numpy(), expect)
    assert np.allclose(c.points_w.numpy(), det.board_points[p][k])
    # squared weights of one circle sum to 1: the samples count as one centre
    assert np.allclose(np.bincount(k, weights=c.weight_scale.numpy() ** 2), 1.0)


def test_window_mode_and_detections_without_velocity_keep_the_window_centre():
    det = _det_with_motion()
    w = visual_correspondences(det, "window")
    _, t, _, uv, pts = det.flat()
    assert torch.equal(w.t_ns, t) and torch.equal(w.uv, uv) and torch.all(w.weight_scale == 1)
    plain = GridDetections(det.t_ns, det.pixels, det.valid, det.board_points, 346, 260, "frames")
    a = visual_correspondences(plain, "async")
    assert torch.equal(a.t_ns, t) and a.effective_count == 5
    with pytest.raises(ConfigError, match="correspondences"):
        visual_correspondences(det, "sync")
    with pytest.raises(ConfigError, match="async_step_s"):
        visual_correspondences(det, "async", 0.0)
    from ekalibr_torch.calib.camera_imu import CameraImuConfig

    cfg = CameraImuConfig.from_mapping({"batch": {"correspondences": "async", "async_step_s": 0.01,
                                                  "segment_max_gap_s": 0.0}})
    assert (cfg.correspondences, cfg.async_step_s, cfg.segment_max_gap_s) == ("async", 0.01, 0.0)
    with pytest.raises(ConfigError, match="stages.batch.correspondences"):
        CameraImuConfig.from_mapping({"batch": {"correspondences": "sync"}})


def test_async_samples_match_the_simulator_centres_at_their_own_times():
    """Extrapolating a true detection's centre by its velocity to the next observation's time lands on that
    observation's true centre (to the second-order term): the sample times and pixels are consistent."""
    sc = default_scenario(2.0)
    sc.cameras = sc.cameras[:1]
    sc.detection_noise_px = 0.0
    sim = simulate(sc, seed=0, render=False)
    det = sim.truth.detections["cam_left"]
    both = det.valid[:-1] & det.valid[1:]
    dt = (det.t_ns[1:] - det.t_ns[:-1]) * 1e-9
    assert dt.max() < 0.03
    pred = det.pixels[:-1] + det.center_velocity[:-1] * dt[:, None, None]
    err = np.linalg.norm(pred - det.pixels[1:], axis=-1)[both]
    moved = np.linalg.norm(det.pixels[1:] - det.pixels[:-1], axis=-1)[both]
    assert np.median(err) < 0.1 * np.median(moved)
    # a span of +-10 ms around each window: the async samples reproduce that extrapolation
    span = np.stack([det.t_ns - 10_000_000, det.t_ns + 10_000_000], 1)
    d2 = GridDetections(det.t_ns, det.pixels, det.valid, det.board_points, det.width, det.height, det.name,
                        det.complete, det.center_velocity, span)
    c = visual_correspondences(d2, "async", 0.01)
    assert c.samples_per_circle == 3.0
    first = c.uv.numpy()[0::3]
    _, _, _, uv, _ = d2.flat()
    v = det.center_velocity[np.nonzero(det.valid)]
    assert np.allclose(first, uv.numpy() - 0.01 * v)
