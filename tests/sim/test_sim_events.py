"""Event generator: level crossings of a translating straight edge, polarity/timing vs the rendered board,
refractory period, adaptive render step."""
import math

import numpy as np

from ekalibr_torch.sim import CameraSpec, EventGenerator, EventSpec, ImuSpec, Scenario, TrajectorySpec, simulate
from ekalibr_torch.sim._cameras import render_steps
from ekalibr_torch.sim._simulate import prepare

BRIGHT, DARK, EPS = 0.8, 0.1, 1e-3


def _edge_log_intensity(x: np.ndarray, xe: np.ndarray) -> np.ndarray:
    """(K, N) log intensity of pixels x when the dark half-plane x' < xe covers them (box-filter coverage)."""
    cov = np.clip(xe[:, None] - (x[None, :] - 0.5), 0.0, 1.0)
    return np.log(BRIGHT * (1 - cov) + DARK * cov + EPS).astype(np.float32)


def _crossing_time(x: float, level: float, x0: float, v: float) -> float:
    inten = math.exp(level) - EPS
    cov = (BRIGHT - inten) / (BRIGHT - DARK)
    return (cov + x - 0.5 - x0) / v


def test_translating_edge_events_match_analytic_crossing_times():
    width, v, x0 = 24, 40.0, 1.0  # px, px/s, px
    spec = EventSpec(threshold_pos=0.2, threshold_neg=0.2, threshold_sigma=0.0, refractory_s=0.0,
                     background_rate_hz=0.0, random_initial_reference=False)
    step = 0.25 / v  # 0.25 px per render step
    t_fwd = np.arange(1, int(20 / (v * step)) + 1) * step  # the edge moves 20 px to the right ...
    x = np.arange(width, dtype=np.float64)
    pix = np.arange(width)
    L0 = _edge_log_intensity(x, np.array([x0]))[0]
    gen = EventGenerator(width, 1, spec, np.random.default_rng(0), L0, 0.0)
    for k in range(0, len(t_fwd), 7):  # uneven chunks
        tk = t_fwd[k:k + 7]
        gen.feed(tk, pix, _edge_log_intensity(x, x0 + v * tk))
    ex, ey, et, ep = gen.result()
    assert len(et) > 0 and not ep.any(), "an arriving dark edge must give only negative events"
    # each pixel fully swept (x in [2, 20]) fires floor(contrast / C) events at the analytic level crossings
    n_expected = int(np.floor((math.log(BRIGHT + EPS) - math.log(DARK + EPS)) / 0.2))
    for px in range(2, 20):
        sel = ex == px
        assert sel.sum() == n_expected
        times = np.sort(et[sel])
        levels = math.log(BRIGHT + EPS) - 0.2 * np.arange(1, n_expected + 1)
        t_true = np.array([_crossing_time(px, lv, x0, v) for lv in levels])
        assert np.abs(times - t_true).max() <= step
        # the mean event time is the time the edge passes the pixel centre, within one render step
        t_center = (px - x0) / v
        assert abs(np.median(times) - t_center) <= step + 0.5 / v
    # the edge comes back: only positive events, on the swept pixels
    t_back = t_fwd[-1] + t_fwd
    gen.feed(t_back, pix, _edge_log_intensity(x, x0 + 20 - v * (t_back - t_fwd[-1])))
    ex2, _, et2, ep2 = gen.result()
    new = et2 > t_fwd[-1]
    assert new.sum() > 0 and ep2[new].all()


def test_refractory_period_is_respected():
    width = 8
    spec = EventSpec(threshold_pos=0.05, threshold_neg=0.05, threshold_sigma=0.0, refractory_s=5e-3,
                     background_rate_hz=0.0, random_initial_reference=False)
    t = np.arange(1, 200) * 1e-3
    L = np.log(0.5 + 0.4 * np.sin(2 * np.pi * 5 * t))[:, None].repeat(width, 1).astype(np.float32)
    gen = EventGenerator(width, 1, spec, np.random.default_rng(0), np.full(width, math.log(0.5), np.float32), 0.0)
    gen.feed(t, np.arange(width), L)
    ex, _, et, _ = gen.result()
    for px in range(width):
        ts = np.sort(et[ex == px])
        assert len(ts) > 5
        assert np.diff(ts).min() >= 5e-3 - 1e-12


def _small_event_scenario(duration=0.25, **ev) -> Scenario:
    cam = CameraSpec(name="ev", width=120, height=90, fx=110.0, fy=110.0, cx=59.5, cy=44.5,
                     dist=(-0.1, 0.01, 0.0, 0.0, 0.0), events=EventSpec(**ev))
    return Scenario(name="small", duration_s=duration, imus=[ImuSpec(name="imu")], cameras=[cam],
                    trajectory=TrajectorySpec(angular_rate_rms=0.8), detection_rate_hz=20.0)


def test_event_polarity_consistent_with_rendered_intensity():
    sc = _small_event_scenario(background_rate_hz=0.0, refractory_s=0.0)
    res = simulate(sc, seed=3)
    ev = res.rig.events["ev"]
    assert len(ev) > 1000
    (so3, pos), cams, _ = prepare(sc, seed=3)
    cam = cams["ev"]
    rng = np.random.default_rng(0)
    idx = rng.choice(len(ev), size=400, replace=False)
    t = ev.t_ns[idx] * 1e-9
    h = 2e-3
    t = np.clip(t, sc.start_s + h, sc.start_s + sc.duration_s - h)
    pix = ev.y[idx].astype(np.int64) * cam.W + ev.x[idx]
    k = np.arange(len(idx))
    before = cam.render(t - h, pix).numpy()[k, k]  # (K poses, N pixels): event k at its own time and pixel
    after = cam.render(t + h, pix).numpy()[k, k]
    moved = np.abs(after - before) > 1e-3
    agree = (after > before) == ev.polarity[idx]
    assert moved.mean() > 0.9  # events are where the rendered intensity changes
    assert agree[moved].mean() > 0.95


def test_adaptive_render_step_bounds_image_motion():
    sc = _small_event_scenario(duration=0.2)
    _, cams, _ = prepare(sc, seed=1)
    cam = cams["ev"]
    times, motion = render_steps(cam, sc.start_s, sc.start_s + sc.duration_s, 0.25, 2e-3)
    assert np.all(np.diff(times) > 0) and np.diff(times).max() <= 2e-3 + 1e-12
    disp = cam.max_motion_px(times)  # measured directly between consecutive render steps
    assert disp.max() <= 0.25
    assert motion.max() <= 0.25


def test_noise_and_hot_pixels():
    sc = _small_event_scenario(duration=0.2, background_rate_hz=2.0, hot_pixels=3, hot_pixel_rate_hz=500.0)
    sc.trajectory.mode = "static"
    res = simulate(sc, seed=0)
    ev = res.rig.events["ev"]
    n_expected = 2.0 * 120 * 90 * 0.2 + 3 * 500 * 0.2
    assert abs(len(ev) - n_expected) < 5 * math.sqrt(n_expected)
    counts = np.bincount(ev.y.astype(np.int64) * 120 + ev.x, minlength=120 * 90)
    assert (counts >= 50).sum() == 3
    assert np.all(np.diff(ev.t_ns) >= 0)


def test_edge_band_rendering_equals_rendering_every_pixel(monkeypatch):
    """Only pixels near an edge are rendered per chunk; the stream must equal the all-pixels rendering."""
    import ekalibr_torch.sim._cameras as cams_mod

    sc = _small_event_scenario(duration=0.2, background_rate_hz=0.0)
    _, cams, _ = prepare(sc, seed=0)
    cam = cams["ev"]
    a, sa = cams_mod.simulate_events(cam, sc, np.random.default_rng(1))
    full = cams_mod.edge_band_circles  # (the circle grid's compiled band; its last argument is the band width)
    monkeypatch.setattr(cams_mod, "edge_band_circles", lambda *args: full(*args[:-1], np.float32(1e9)))
    b, sb = cams_mod.simulate_events(cam, sc, np.random.default_rng(1))
    assert sb["pixel_renders"] > sa["pixel_renders"] and len(a) > 1000
    for f in ("x", "y", "t_ns", "polarity"):
        assert np.array_equal(getattr(a, f), getattr(b, f))
