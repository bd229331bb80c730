"""The whole event front end on analytic synthetic events with exact disc centres (pipeline.md §2)."""
import numpy as np
import pytest

from ekalibr_torch.data import BoardType, CalibrationBoard, EventStream
from ekalibr_torch.errors import ConfigError, InvalidValueError
from ekalibr_torch.events import FrontEndConfig, WindowStatus, extract_grids
from ekalibr_torch.sim import SyntheticMotion, generate_sequence


def _score(seq, det):
    """(rms px, number of wrongly ordered observations, per-point errors)."""
    true = seq.true_centers(det.t_ns)
    err = np.linalg.norm(det.pixels - true, axis=2)
    e = err[det.valid]
    # a wrongly ordered grid puts some point on a neighbour's centre: >= one pitch away
    pitch = seq.board.spacing * seq.motion.px_per_m * 0.9
    wrong = int(((err > 0.3 * pitch) & det.valid).any(1).sum())
    return float(np.sqrt(np.mean(e ** 2))), wrong, e


@pytest.fixture(scope="module")
def asym_run():
    seq = generate_sequence(duration_s=0.5, seed=1)
    det, diag = extract_grids(seq.events, seq.board, FrontEndConfig(keep_images=True))
    return seq, det, diag


@pytest.mark.slow
def test_grid_rate_accuracy_and_order(asym_run):
    seq, det, diag = asym_run
    # whole board visible and moving in every window of this sequence
    true_all = seq.true_centers(diag.window_t_ns)
    assert ((true_all[..., 0] > 8) & (true_all[..., 0] < 338) & (true_all[..., 1] > 8)
            & (true_all[..., 1] < 252)).all()
    assert diag.num_windows >= 20
    assert diag.num_complete >= 0.9 * diag.num_windows
    assert len(det) >= diag.num_complete
    rms, wrong, _ = _score(seq, det)
    assert rms <= 0.15, rms
    assert wrong == 0
    assert det.complete.sum() == diag.num_complete


def test_velocity_and_span(asym_run):
    seq, det, diag = asym_run
    assert det.center_velocity is not None and det.span_ns is not None
    assert (det.span_ns[:, 0] < det.span_ns[:, 1]).all()
    assert (det.span_ns[:, 1] <= det.t_ns).all()
    assert (det.t_ns - det.span_ns[:, 0] <= 1.5 * 20_000_000).all()
    # the linear centre model gives the mean velocity over the events: compare at the span's middle
    mid = (det.span_ns[:, 0] + det.span_ns[:, 1]) // 2
    tv = seq.true_velocities(mid)
    verr = np.linalg.norm(det.center_velocity - tv, axis=2)[det.valid]
    speed = np.linalg.norm(tv, axis=2)[det.valid]
    assert np.median(verr) < 0.05 * np.median(speed)
    # c(t) = pixels + v (t - t_ns) stays on the true centre along the span
    for frac in (0.0, 0.5):
        tq = (det.span_ns[:, 0] + frac * (det.span_ns[:, 1] - det.span_ns[:, 0])).astype(np.int64)
        c = det.pixels + det.center_velocity * ((tq - det.t_ns) * 1e-9)[:, None, None]
        e = np.linalg.norm(c - seq.true_centers(tq), axis=2)[det.valid]
        assert np.sqrt(np.mean(e ** 2)) < 0.3


def test_intermediate_images(asym_run):
    seq, det, diag = asym_run
    assert diag.images is not None and len(diag.images) == diag.num_windows
    im = diag.images[5]
    assert im.window == 5 and im.t_ns == diag.window_t_ns[5]
    assert im.time_surface.shape == (260, 346) and im.time_surface.dtype == np.uint8
    assert im.flows.shape[1] == 4 and im.flows.shape[0] > 100
    assert im.cluster_labels.max() + 1 == im.cluster_types.shape[0]
    assert im.circles.shape[0] >= seq.board.num_points and im.grid_found
    # a dark disc gives one RUN (leading, negative) and one CHASE (trailing, positive) cluster
    counts = np.bincount(im.cluster_types, minlength=3)
    assert counts[0] >= 0.9 * seq.board.num_points and counts[1] >= 0.9 * seq.board.num_points
    assert diag.num_accepted_events < diag.num_events  # the bursts were suppressed


def test_keep_images_every_subsamples_windows(asym_run):
    """``keep_images_every=N`` keeps exactly the windows 0, N, 2N, ..., each identical to the images of the same
    window when every window is kept; the detections do not depend on keeping images at all."""
    seq, _, _ = asym_run
    ev = seq.events.slice_time(seq.t0_ns, seq.t0_ns + 300_000_000)
    d0, g0 = extract_grids(ev, seq.board)
    d1, g1 = extract_grids(ev, seq.board, FrontEndConfig(keep_images=True))
    d4, g4 = extract_grids(ev, seq.board, FrontEndConfig(keep_images=True, keep_images_every=4))
    assert g0.images is None
    G = g0.num_windows
    assert G >= 9
    assert [im.window for im in g1.images] == list(range(G))
    assert [im.window for im in g4.images] == list(range(0, G, 4))
    for im in g4.images:
        ref = g1.images[im.window]
        assert im.t_ns == ref.t_ns == g0.window_t_ns[im.window]
        for name in ("time_surface", "polarity", "flows", "cluster_labels", "cluster_types", "circles"):
            np.testing.assert_array_equal(getattr(im, name), getattr(ref, name), err_msg=name)
        assert im.grid_found == ref.grid_found == (g0.window_status[im.window] == WindowStatus.COMPLETE)
        assert im.circles.shape[0] == g0.num_circles[im.window]
    for d, g in ((d1, g1), (d4, g4)):
        assert len(d) == len(d0) > 0
        for name in ("t_ns", "pixels", "valid", "complete", "center_velocity", "span_ns"):
            np.testing.assert_array_equal(getattr(d, name), getattr(d0, name), err_msg=name)
        for name in ("num_flows", "num_clusters", "num_pairs", "num_circles", "window_status"):
            np.testing.assert_array_equal(getattr(g, name), getattr(g0, name), err_msg=name)
    with pytest.raises(ConfigError, match="keep_images_every"):
        FrontEndConfig(keep_images=True, keep_images_every=0)


@pytest.mark.slow
def test_edge_offset_is_estimated_and_removed():
    """A DVS-like lead (leading edge seen 0.1 px outside the disc, trailing edge 0.4 px inside) displaces a single
    fitted ellipse along the motion; the radial model with the estimated edge offset (0.25 px) removes it."""
    seq = generate_sequence(duration_s=0.4, seed=5, edge_lead_px=(0.1, 0.4))
    det, diag = extract_grids(seq.events, seq.board)
    assert abs(diag.edge_offset_px - 0.25) < 0.03
    rms, wrong, _ = _score(seq, det)
    assert rms <= 0.1 and wrong == 0
    det0, diag0 = extract_grids(seq.events, seq.board, FrontEndConfig(edge_offset_px=0.0))
    rms0, _, _ = _score(seq, det0)
    assert diag0.edge_offset_px == 0.0 and rms0 > 0.2


def test_window_batches_match_single_windows(asym_run):
    """Stacking windows for the vectorised stages changes nothing but the RANSAC draws."""
    seq, det, diag = asym_run
    ev = seq.events.slice_time(seq.t0_ns, seq.t0_ns + 300_000_000)
    d1, g1 = extract_grids(ev, seq.board, FrontEndConfig(window_batch=1))
    d16, g16 = extract_grids(ev, seq.board, FrontEndConfig(window_batch=16))
    np.testing.assert_array_equal(g1.window_t_ns, g16.window_t_ns)
    assert abs(g1.num_complete - g16.num_complete) <= 1
    np.testing.assert_allclose(g1.num_flows, g16.num_flows, rtol=0.05)
    common, i1, i16 = np.intersect1d(d1.t_ns, d16.t_ns, return_indices=True)
    assert common.shape[0] >= 0.9 * len(d1)
    ok = d1.valid[i1] & d16.valid[i16]
    assert np.abs(d1.pixels[i1] - d16.pixels[i16])[ok].max() < 0.1


@pytest.mark.slow
def test_partial_board_is_tracked():
    """Board partly outside the image: incomplete grids are tracked from complete neighbours."""
    seq = generate_sequence(motion=SyntheticMotion(center_px=(280.0, 130.0), rot_amp_rad=0.05), duration_s=0.5,
                            seed=2)
    det, diag = extract_grids(seq.events, seq.board)
    assert diag.num_complete >= 5 and diag.num_tracked >= 4
    assert len(det) >= 0.9 * diag.num_windows
    partial = ~det.complete
    assert (det.valid[partial].sum(1) < seq.board.num_points).any()
    assert (det.valid[partial].sum(1) >= max(int(0.4 * seq.board.num_points), 4)).all()
    rms, wrong, _ = _score(seq, det)
    assert rms <= 0.15 and wrong == 0


@pytest.mark.slow
def test_symmetric_grid():
    board = CalibrationBoard(BoardType.SYMMETRIC_GRID, 5, 4, 0.06, 3.0)
    seq = generate_sequence(board=board, motion=SyntheticMotion(px_per_m=400.0, rot_amp_rad=0.1), duration_s=0.4,
                            seed=3)
    det, diag = extract_grids(seq.events, board)
    assert diag.num_complete >= 0.9 * diag.num_windows
    rms, wrong, _ = _score(seq, det)
    assert rms <= 0.15 and wrong == 0
    # without the temporal prior every window goes through cv2.findCirclesGrid (eKalibr's behaviour)
    det2, diag2 = extract_grids(seq.events, board, FrontEndConfig(grid_prior=False))
    assert diag2.num_grids_from_prior == 0 and diag2.num_complete >= 0.9 * diag2.num_windows
    rms2, wrong2, _ = _score(seq, det2)
    assert rms2 <= 0.15 and wrong2 == 0


# ------------------------------------------------------------------------------------------------ bad input
def test_empty_stream():
    ev = EventStream(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), 346, 260)
    det, diag = extract_grids(ev, CalibrationBoard())
    assert len(det) == 0 and det.pixels.shape == (0, 44, 2)
    assert any("empty" in m for m in diag.messages)


def test_too_short_stream():
    seq = generate_sequence(duration_s=0.04, seed=4)
    det, diag = extract_grids(seq.events, seq.board)
    assert len(det) == 0 and diag.num_windows == 0
    assert any("start delay" in m for m in diag.messages)


def test_noise_only_stream():
    rng = np.random.default_rng(0)
    n = 40_000
    ev = EventStream(rng.integers(0, 346, n), rng.integers(0, 260, n), np.sort(rng.integers(0, 400_000_000, n)),
                     rng.random(n) < 0.5, 346, 260, "noise")
    det, diag = extract_grids(ev, CalibrationBoard())
    assert len(det) == 0 and diag.num_windows > 10
    assert diag.messages


def test_wrong_board_size(asym_run):
    seq, _, _ = asym_run
    ev = seq.events.slice_time(seq.t0_ns, seq.t0_ns + 250_000_000)
    for cols, rows in ((5, 11), (4, 9)):  # bigger, and a sub-grid of the real board (OpenCV rejects both)
        det, diag = extract_grids(ev, CalibrationBoard(BoardType.ASYMMETRIC_GRID, cols, rows, 0.05, 2.5))
        assert len(det) == 0
        assert any("wrong board size" in m for m in diag.messages)


def test_chessboard_refused_and_config_checked():
    ev = EventStream(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), 10, 10)
    with pytest.raises(ConfigError):
        extract_grids(ev, CalibrationBoard(BoardType.CHESSBOARD, 9, 6, 0.025))
    for bad in (dict(decay_s=0.0), dict(ransac_inlier_ratio_thd=1.0), dict(cluster_dilate_size=0),
                dict(circle_cluster_pair_dir_thd_deg=95.0), dict(min_radius_px=600.0), dict(ellipse_model="conic"),
                dict(edge_offset_px=float("nan")), dict(ellipse_huber_px=0.0), dict(window_batch=0),
                dict(edge_offset_circles=0), dict(keep_images_every=0), dict(keep_images_every=2.5), dict(threads=0),
                dict(threads=1.5)):
        with pytest.raises(ConfigError):
            FrontEndConfig(**bad)


def test_container_rejects_bad_events():
    with pytest.raises(InvalidValueError):
        EventStream(np.array([400]), np.array([0]), np.array([0]), np.array([True]), 346, 260)
    with pytest.raises(InvalidValueError):
        EventStream(np.array([1, 2]), np.array([0, 0]), np.array([5, 1]), np.array([True, False]), 346, 260)


# ------------------------------------------------------------------------------------------ project simulator
@pytest.mark.slow
def test_on_project_simulator_events():
    """Events of the project simulator (DVS threshold model, distortion, perspective, board edges)."""
    sim = pytest.importorskip("ekalibr_torch.sim")
    if not (hasattr(sim, "simulate") and hasattr(sim, "default_scenario")):
        pytest.skip("ekalibr_torch.sim does not expose simulate/default_scenario yet")
    import dataclasses

    sc = sim.default_scenario(duration_s=0.6)
    sc = dataclasses.replace(sc, cameras=[sc.cameras[0]], imus=[])
    res = sim.simulate(sc, seed=1)
    name = sc.cameras[0].name
    det, diag = extract_grids(res.rig.events[name], sc.board)
    assert len(det) >= 5, diag.messages
    truth = res.truth.detections[name]  # true ellipse centres (+ velocity) at 50 Hz
    j = np.clip(np.searchsorted(truth.t_ns, det.t_ns), 1, len(truth) - 1)
    j = np.where(np.abs(truth.t_ns[j - 1] - det.t_ns) < np.abs(truth.t_ns[j] - det.t_ns), j - 1, j)
    dt = (det.t_ns - truth.t_ns[j]) * 1e-9
    ref = truth.pixels[j] + truth.center_velocity[j] * dt[:, None, None]
    ok = det.valid & truth.valid[j]
    err = np.linalg.norm(det.pixels - ref, axis=2)
    # the DVS threshold model shifts edges along the motion (a physical bias no front end removes): 0.5 px
    assert np.sqrt(np.mean(err[ok] ** 2)) < 0.5
    assert not (np.where(ok, err, 0.0) > 3.0).any()  # no wrongly ordered grid


@pytest.mark.parametrize("w,h,n", [(1, 1, 50), (4, 3, 2000), (40, 30, 20000)])
def test_degenerate_streams_do_not_crash(w, h, n):
    rng = np.random.default_rng(w)
    t = np.sort(rng.integers(0, 300_000_000, n))
    t[n // 2:n // 2 + 50] = t[n // 2]  # identical stamps
    ev = EventStream(rng.integers(0, w, n), rng.integers(0, h, n), t, rng.random(n) < 0.5, w, h, "tiny")
    det, diag = extract_grids(ev, CalibrationBoard(), FrontEndConfig(keep_images=True))
    assert len(det) == 0 and diag.messages


# ------------------------------------------------------------------------------- observation timing (issue 14)
def _timing_regression(seq, det):
    """Least squares d = tau v + kappa q over the valid points: d the centre error against the exact centres,
    v / q the true image velocity / acceleration at the stamp. Returns (tau s, kappa s^2, rms of d px)."""
    h = 2_000_000
    v = seq.true_velocities(det.t_ns)
    q = (seq.true_velocities(det.t_ns + h) - seq.true_velocities(det.t_ns - h)) / (2 * h * 1e-9)
    d = (det.pixels - seq.true_centers(det.t_ns))[det.valid]
    A = np.stack([v[det.valid].reshape(-1), q[det.valid].reshape(-1)], 1)
    tau, kappa = np.linalg.lstsq(A, d.reshape(-1), rcond=None)[0]
    return float(tau), float(kappa), float(np.sqrt((d ** 2).sum(1).mean()))


def test_observation_is_where_the_board_was_at_its_stamp(asym_run):
    """The observation's centres are the board's at the observation stamp: no time shift along the velocity,
    and no error along the acceleration (a straight line fitted over a 20 ms window and read at its end misses
    a curved trajectory by -q T^2 / 12; the curvature correction removes it). This sequence's circular
    translation (40 px radius, 1 Hz) has |q| ~ 1600 px/s^2, i.e. a 0.05 px error without the correction."""
    seq, det, diag = asym_run
    T = FrontEndConfig().decay_s
    tau, kappa, rms = _timing_regression(seq, det)
    assert abs(tau) < 2.5e-5, tau  # 0.025 ms (0.006 px at 250 px/s); the batch's time offsets: <= 0.02 ms
    assert abs(kappa) < 0.2 * T * T / 12, (kappa, -T * T / 12)
    det0, _ = extract_grids(seq.events, seq.board, FrontEndConfig(curvature_correction=False))
    tau0, kappa0, rms0 = _timing_regression(seq, det0)
    assert -1.3 * T * T / 12 < kappa0 < -0.7 * T * T / 12, (kappa0, -T * T / 12)
    assert rms < rms0
