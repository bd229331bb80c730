"""Accumulated event frames (events._accumulate): a tiny simulated moving camera with an IMU, against the
simulator's ground truth (board corners projected at the frames' reference times, camera-IMU rotation)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ekalibr_torch.data import BoardType, CalibrationBoard
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.events._accumulate import (AccumulateConfig, GyroRotation, extract_accumulated,
                                             pattern_image, reject_outlier_points)
from ekalibr_torch.sim._geometry import project_np


@pytest.fixture(scope="module")
def tiny_rig():
    from ekalibr_torch.sim import CameraSpec, EventSpec, ImuSpec, Scenario, TrajectorySpec, simulate

    cam = CameraSpec(name="cam0", kind="event", width=160, height=120, fx=150.0, fy=149.6, cx=80.3, cy=59.6,
                     dist=(-0.1, 0.02, 0.0, 0.0, 0.0), q_br_cj_wxyz=tuple(np.r_[1.0, 0.012, -0.017, 0.008]
                                                                          / np.linalg.norm([1.0, 0.012, -0.017, 0.008])),
                     p_br_cj=(0.004, -0.006, 0.012), dt_cj_to_br=0.004,
                     events=EventSpec(threshold_pos=0.3, threshold_neg=0.3, max_pixel_motion=0.25))
    sc = Scenario(name="tiny_accumulate", duration_s=2.0, imus=[ImuSpec(name="imu0")], cameras=[cam],
                  board=CalibrationBoard(BoardType.ASYMMETRIC_GRID, 3, 5, 0.09),
                  trajectory=TrajectorySpec(distance_m=1.0, view="full", angular_rate_rms=0.5,
                                            rotation_amplitude_deg=12.0, position_amplitude_m=(0.15, 0.12, 0.2)))
    return simulate(sc, seed=0, workers=1)


def _truth_pixels(res, t_ns):
    tr = res.truth
    R_br_c, p_br_c, dt = tr.extrinsics("cam0")
    R_w_br, p_w_br = tr.pose_w_br(np.asarray(t_ns) + int(round(dt * 1e9)))
    cam = tr.cameras["cam0"].model
    return np.stack([project_np(cam, (tr.board.points() - p) @ R)[0]
                     for R, p in zip(R_w_br @ R_br_c, p_w_br + R_w_br @ p_br_c)])


def _oracle(res, **kw) -> AccumulateConfig:
    tr = res.truth
    R_br_c, _, dt_c = tr.extrinsics("cam0")
    R_br_i, _, dt_i = tr.extrinsics("imu0")
    x, y, z, w = Rotation.from_matrix(R_br_c.T @ R_br_i).as_quat()
    cam = tr.cameras["cam0"].model
    return AccumulateConfig(q_c_i_wxyz=(w, x, y, z), dt_c_to_i_s=dt_c - dt_i,
                            intrinsics=tuple(cam.intrinsics.detach().numpy().tolist()),
                            dist=tuple(cam.distortion.detach().numpy().tolist()), **kw)


def test_compensated_frames_match_truth_at_reference_time(tiny_rig):
    res = tiny_rig
    ev, imu = res.rig.events["cam0"], res.rig.imus["imu0"]
    from ekalibr_torch.pipeline.frontend_modes import run_event_frontend, split_frontend_config

    cfg = _oracle(res)
    # through the pipeline's mode switch, lists as Hydra gives them
    mode, _, own = split_frontend_config({"mode": "accumulate", "accumulate": {
        "q_c_i_wxyz": list(cfg.q_c_i_wxyz), "dt_c_to_i_s": cfg.dt_c_to_i_s, "intrinsics": list(cfg.intrinsics),
        "dist": list(cfg.dist)}})
    det, summary, _, msgs = run_event_frontend(mode, own, ev, res.truth.board, None, imu=imu)
    plain, _ = extract_accumulated(ev, res.truth.board, AccumulateConfig(compensation="none"), imu)
    assert summary["compensation"] == "gyro" and summary["views"] == len(det) and det.t_ns.dtype == np.int64
    assert "gyro-compensated" in msgs[0]
    assert len(det) >= 10 and len(det) >= len(plain)  # the gyro warp sharpens the frames
    err = np.linalg.norm(det.pixels - _truth_pixels(res, det.t_ns), axis=2)[det.valid]
    # centres refitted to the events without the polarity edge offset (OFF edges deeper in the dark: e > 0;
    # measured here +0.04 px, median error 0.13 px against 0.15 px without the refit)
    assert 0.0 < summary["edge_offset_px"] < 0.3, summary["edge_offset_px"]
    assert np.median(err) < 0.2 and np.percentile(err, 95) < 1.0, (np.median(err), np.percentile(err, 95))


def test_camera_imu_rotation_from_pnp_and_gyro(tiny_rig):
    """estimate_R_c_i (what the uncompensated first pass feeds): PnP rotations of board views (truth corners
    + 0.15 px noise, 20 Hz) aligned with the integrated noisy gyro recover the camera-IMU rotation."""
    from ekalibr_torch.data import GridDetections
    from ekalibr_torch.events._accumulate import estimate_R_c_i

    res = tiny_rig
    t = np.arange(0.6e9, 2.4e9, 5e7).astype(np.int64)
    px = _truth_pixels(res, t) + np.random.default_rng(1).normal(0, 0.15, (len(t), res.truth.board.num_points, 2))
    det = GridDetections(t, px, np.ones(px.shape[:2], bool), res.truth.board.points(), 160, 120, "cam0")
    cfg = _oracle(res)
    K = np.array([[cfg.intrinsics[0], 0, cfg.intrinsics[2]], [0, cfg.intrinsics[1], cfg.intrinsics[3]], [0, 0, 1]])
    dt_i = int(round(cfg.dt_c_to_i_s * 1e9))
    R, rms_deg = estimate_R_c_i(det, K, np.asarray(cfg.dist), GyroRotation(res.rig.imus["imu0"]), dt_i)
    R_true = res.truth.extrinsics("cam0")[0].T @ res.truth.extrinsics("imu0")[0]
    err = np.degrees(Rotation.from_matrix(R @ R_true.T).magnitude())
    # the truth is 2.6 deg from the identity; the PnP rotations of a 3 x 5 grid 60 px tall are good to ~1 deg
    # (the error measured here: 1.0 deg, 0.66 deg with the board at 0.7 m: noise-limited, not biased)
    assert err < 1.5 and rms_deg < 2.0, (err, rms_deg)


def test_gyro_rotation_integrates_a_constant_rate():
    from ekalibr_torch.data import ImuSamples

    t = np.arange(0, 201) * 5_000_000
    w = np.array([0.3, -0.2, 0.5])
    imu = ImuSamples(t, np.tile(w, (len(t), 1)), np.tile([0, 0, 9.81], (len(t), 1)), "imu")
    R = GyroRotation(imu).at(np.array([0, 123_456_789, 1_000_000_000]))
    for Rk, tk in zip(R, (0.0, 0.123456789, 1.0)):
        assert np.allclose(Rk, Rotation.from_rotvec(w * tk).as_matrix(), atol=1e-9)


def test_pattern_image_recolours_a_chessboard_edge_map():
    """Edges of a synthetic chessboard (its gradient magnitude) -> a two-coloured image equal to the board up to
    the global sign (colours of the binarised image), its corners on the squares' corners to 0.05 px (the
    boundary on the ridges' crests, sub-pixel)."""
    import cv2

    img = np.full((120, 160), 200, np.uint8)
    s = 14
    for r in range(5):
        for c in range(7):
            if (r + c) % 2 == 0:
                img[20 + r * s:20 + (r + 1) * s, 25 + c * s:25 + (c + 1) * s] = 30
    f = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    edges = np.hypot(cv2.Sobel(f, cv2.CV_32F, 1, 0), cv2.Sobel(f, cv2.CV_32F, 0, 1))
    pat = pattern_image(edges, AccumulateConfig()).astype(np.float32)
    two = (pat > 127.5).astype(np.float32)
    agree = np.corrcoef(two[15:100, 20:130].ravel(), img[15:100, 20:130].astype(np.float32).ravel())[0, 1]
    assert abs(agree) > 0.95, agree
    board = CalibrationBoard(BoardType.CHESSBOARD, 6, 4, 0.03)
    from ekalibr_torch.frames import detect_points

    got = detect_points(pat.astype(np.uint8), board) or detect_points(255 - pat.astype(np.uint8), board)
    assert got is not None
    truth = np.stack(np.meshgrid(25 + s * np.arange(1, 7) - 0.5, 20 + s * np.arange(1, 5) - 0.5), -1).reshape(-1, 2)
    d = np.linalg.norm(got[0][:, None] - truth[None], axis=2).min(axis=1)
    assert d.max() < 0.05, d.max()


def test_outlier_point_rejection():
    xy = np.stack(np.meshgrid(np.arange(5.0), np.arange(4.0)), -1).reshape(-1, 2) * 0.05
    pix = 40 + 400 * xy + np.random.default_rng(0).normal(0, 0.1, xy.shape)
    pix[7] += (3.0, -2.0)
    keep = reject_outlier_points(xy, pix, np.ones(len(xy), bool), 1.0)
    assert not keep[7] and keep.sum() == len(xy) - 1


def test_consistent_labelling_undoes_flips():
    from ekalibr_torch.events._accumulate import consistent_labelling

    base = np.stack(np.meshgrid(np.arange(7.0), np.arange(5.0)), -1).reshape(-1, 2) * 12 + 30
    pix = [base + k * np.array([2.0, 1.0]) for k in range(6)]
    val = [np.ones(len(base), bool) for _ in pix]
    flipped = [p[::-1].copy() if k % 2 else p for k, p in enumerate(pix)]
    got, _ = consistent_labelling(flipped, val)
    assert all(np.allclose(g, p) for g, p in zip(got, pix))


def test_accumulate_config_errors():
    from ekalibr_torch.pipeline.frontend_modes import run_event_frontend, split_frontend_config

    with pytest.raises(ConfigError, match="compensation"):
        AccumulateConfig(compensation="imu")
    with pytest.raises(ConfigError, match="events_per_frame"):
        AccumulateConfig(events_per_frame=5)
    mode, _, own = split_frontend_config({"mode": "accumulate", "accumulate": {"window_sec": 0.01}})
    assert mode == "accumulate"
    with pytest.raises(ConfigError, match="window_sec"):
        run_event_frontend(mode, own, None, None, None)
    from ekalibr_torch.data import EventStream

    ev = EventStream(np.zeros(3, np.int16), np.zeros(3, np.int16), np.arange(3, dtype=np.int64), np.ones(3, bool),
                     8, 8, "cam")
    with pytest.raises(ConfigError, match="has no IMU"):
        extract_accumulated(ev, CalibrationBoard(BoardType.CHESSBOARD, 5, 4, 0.03),
                            AccumulateConfig(compensation="gyro"), None)


def _flood_reference(elev, markers):
    """Plain-Python priority flood (4-neighbours, FIFO among equal priorities): the reference of watershed_crest."""
    import heapq

    H, W = markers.shape
    lab = markers.copy()
    heap, order = [], 0
    nb = ((-1, 0), (1, 0), (0, -1), (0, 1))
    for y in range(H):
        for x in range(W):
            if lab[y, x] > 0:
                for dy, dx in nb:
                    if 0 <= y + dy < H and 0 <= x + dx < W and lab[y + dy, x + dx] == 0:
                        heapq.heappush(heap, (elev[y + dy, x + dx], order, (y + dy) * W + x + dx))
                        order += 1
    while heap:
        _, _, i = heapq.heappop(heap)
        y, x = divmod(i, W)
        if lab[y, x] > 0:
            continue
        cand = [(elev[y + dy, x + dx], lab[y + dy, x + dx]) for dy, dx in nb
                if 0 <= y + dy < H and 0 <= x + dx < W and lab[y + dy, x + dx] > 0]
        lab[y, x] = min(cand, key=lambda c: c[0])[1]
        for dy, dx in nb:
            if 0 <= y + dy < H and 0 <= x + dx < W and lab[y + dy, x + dx] == 0:
                heapq.heappush(heap, (max(elev[y + dy, x + dx], elev[y, x]), order, (y + dy) * W + x + dx))
                order += 1
    return lab


def test_watershed_kernel_matches_reference_and_splits_at_the_crest():
    from ekalibr_torch.events._accumulate import watershed_crest

    rng = np.random.default_rng(0)
    elev = rng.random((12, 15)).astype(np.float32)
    markers = np.zeros((12, 15), np.int64)
    markers[1, 1], markers[10, 13], markers[6, 7] = 1, 2, 3
    np.testing.assert_array_equal(watershed_crest(elev, markers), _flood_reference(elev, markers))
    # a ridge whose crest is at column 9 (not the middle of the unlabelled band 3..12): the labels split there
    x = np.arange(16)
    elev = np.tile(np.exp(-0.5 * ((x - 9.2) / 2.0) ** 2), (6, 1)).astype(np.float32)
    markers = np.zeros((6, 16), np.int64)
    markers[:, :3], markers[:, 13:] = 1, 2
    lab = watershed_crest(elev, markers)
    assert (lab[:, :9] == 1).all() and (lab[:, 10:] == 2).all()
