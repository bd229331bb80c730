"""Determinism, ground-truth detections (true ellipse centres), frames, writers and the CLI."""
import cv2
import numpy as np
import pytest
import torch
import yaml

from ekalibr_torch.data.board import CalibrationBoard
from ekalibr_torch.sim import (CameraSpec, EventSpec, FrameSpec, ImuSpec, Scenario, TrajectorySpec,
                               read_truth_splines, simulate, write_result)
from ekalibr_torch.sim.__main__ import main as cli_main
from ekalibr_torch.sim._cameras import fit_ellipse_centres


def _scenario(duration=0.2, dist=(-0.1, 0.01, 0.0, 0.0, 0.0)) -> Scenario:
    ev = CameraSpec(name="ev", width=120, height=90, fx=110.0, fy=110.0, cx=59.5, cy=44.5, dist=dist,
                    events=EventSpec(background_rate_hz=1.0, hot_pixels=2))
    fr = CameraSpec(name="fr", kind="frame", width=320, height=240, fx=300.0, fy=300.0, cx=160.0, cy=120.0, dist=dist,
                    q_br_cj_wxyz=(0.99996, 0.0, 0.00873, 0.0), p_br_cj=(0.03, 0.0, 0.0), dt_cj_to_br=-0.01,
                    frames=FrameSpec(rate_hz=20.0, exposure_s=0.004))
    return Scenario(name="small", duration_s=duration,
                    imus=[ImuSpec(name="imu0"), ImuSpec(name="imu1", p_br_bi=(0.05, 0, 0), dt_bi_to_br=0.003)],
                    cameras=[ev, fr], trajectory=TrajectorySpec(angular_rate_rms=0.5, distance_m=1.2),
                    detection_rate_hz=20.0)


@pytest.fixture(scope="module")
def small_result():
    return simulate(_scenario(), seed=4)


def _streams(res):
    r = res.rig
    out = {}
    for k, e in r.events.items():
        out.update({f"{k}.x": e.x, f"{k}.y": e.y, f"{k}.t": e.t_ns, f"{k}.p": e.polarity})
    for k, m in r.imus.items():
        out.update({f"{k}.t": m.t_ns, f"{k}.g": m.gyro, f"{k}.a": m.accel})
    for k, f in r.frames.items():
        out.update({f"{k}.t": f.t_ns, f"{k}.img": f.images})
    for k, d in r.detections.items():
        out[f"{k}.det"] = d.pixels
    return out


@pytest.mark.slow
def test_same_seed_is_bit_identical_and_other_seeds_differ(small_result):
    a = _streams(small_result)
    b = _streams(simulate(_scenario(), seed=4))
    c = _streams(simulate(_scenario(), seed=5))
    assert a.keys() == b.keys() == c.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and np.array_equal(a[k], b[k]), k
    for k in ("ev.x", "ev.t", "imu0.g", "imu1.a", "fr.img"):
        assert a[k].shape != c[k].shape or not np.array_equal(a[k], c[k]), k


@pytest.mark.slow
def test_parallel_cameras_give_the_same_output(small_result):
    ser = _streams(simulate(_scenario(duration=0.1), seed=4, workers=1))
    for parallel in ("threads", "processes"):
        par = _streams(simulate(_scenario(duration=0.1), seed=4, workers=2, parallel=parallel))
        for k in ser:
            assert np.array_equal(ser[k], par[k]), (parallel, k)


def test_output_containers(small_result):
    rig, truth = small_result.rig, small_result.truth
    ev = rig.events["ev"]
    assert ev.x.dtype == np.int16 and ev.t_ns.dtype == np.int64 and ev.polarity.dtype == bool
    assert len(ev) > 100 and ev.polarity.any() and (~ev.polarity).any()
    assert truth.t_begin_ns <= ev.t_ns[0] and ev.t_ns[-1] <= truth.t_end_ns
    fr = rig.frames["fr"]
    assert fr.images.dtype == np.uint8 and fr.images.shape[1:] == (240, 320) and len(fr) == 5
    assert np.all(fr.exposure_ns == 4_000_000)
    assert rig.reference_imu == "imu0" and set(rig.imus) == {"imu0", "imu1"}
    assert set(truth.detections) == {"ev", "fr"} and truth.detections["ev"].center_velocity is not None
    # the rig's detections are the true ellipse centres plus noise of the configured size
    d_true, d_obs = truth.detections["fr"], rig.detections["fr"]
    err = (d_obs.pixels - d_true.pixels)[d_true.valid]
    assert d_true.valid.any() and 0.2 < err.std() < 0.4
    # the true poses re-project the board centres onto the stored projections
    pts = small_result.scenario.board.points()
    R, p = truth.sensor_pose("fr", d_true.t_ns)
    uv, _ = truth.cameras["fr"].model.project(torch.as_tensor(np.einsum("nji,nmj->nmi", R, pts[None] - p[:, None])))
    v = d_true.valid
    assert np.abs(uv.numpy()[v] - truth.projected_centers["fr"][v]).max() < 1e-9


def _analytic_ellipse_centre(K, R_c_w, t_c_w, centre, r):
    """Centre of the image conic of a board circle under a pinhole camera (no distortion)."""
    H = K @ np.stack([R_c_w[:, 0], R_c_w[:, 1], t_c_w], 1)
    cx, cy = centre
    Q = np.array([[1, 0, -cx], [0, 1, -cy], [-cx, -cy, cx * cx + cy * cy - r * r]])
    Hi = np.linalg.inv(H)
    C = Hi.T @ Q @ Hi
    return np.linalg.solve(C[:2, :2], -C[:2, 2])


def test_true_ellipse_centres_match_the_analytic_conic_centre():
    sc = _scenario(duration=0.2, dist=(0.0, 0.0, 0.0, 0.0, 0.0))
    sc.cameras = sc.cameras[1:]
    sc.trajectory.distance_m = 0.6
    sc.trajectory.rotation_amplitude_deg = (20.0, 20.0, 20.0)
    res = simulate(sc, seed=2)
    det = res.truth.detections["fr"]
    K = np.array([[300.0, 0, 160.0], [0, 300.0, 120.0], [0, 0, 1]])
    R, p = res.truth.sensor_pose("fr", det.t_ns)
    pts = sc.board.points()
    worst, shift = 0.0, 0.0
    for g in range(len(det)):
        Rcw = R[g].T
        tcw = -Rcw @ p[g]
        for i in np.nonzero(det.valid[g])[0]:
            c = _analytic_ellipse_centre(K, Rcw, tcw, pts[i, :2], sc.board.radius)
            worst = max(worst, np.abs(c - det.pixels[g, i]).max())
            shift = max(shift, np.abs(c - res.truth.projected_centers["fr"][g, i]).max())
    assert worst < 1e-6
    assert shift > 0.01  # perspective: the ellipse centre is not the projected circle centre


def test_ellipse_fit_recovers_a_synthetic_ellipse_centre():
    a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    th = 0.3
    x = 7.0 * np.cos(a) * np.cos(th) - 3.0 * np.sin(a) * np.sin(th) + 100.25
    y = 7.0 * np.cos(a) * np.sin(th) + 3.0 * np.sin(a) * np.cos(th) + 50.5
    c = fit_ellipse_centres(np.stack([x, y], -1)[None])
    assert np.abs(c[0] - [100.25, 50.5]).max() < 1e-9


def test_frames_show_a_detectable_grid_at_mid_exposure(small_result):
    fr = small_result.rig.frames["fr"]
    det = small_result.truth.detections["fr"]
    common = np.intersect1d(fr.t_ns, det.t_ns)
    assert len(common) >= 3
    hits = 0
    for t in common:
        img = fr.images[np.searchsorted(fr.t_ns, t)]
        g = np.searchsorted(det.t_ns, t)
        if not det.complete[g]:
            continue
        ok, centres = cv2.findCirclesGrid(255 - img, (4, 11), flags=cv2.CALIB_CB_ASYMMETRIC_GRID)
        if not ok:
            ok, centres = cv2.findCirclesGrid(img, (4, 11), flags=cv2.CALIB_CB_ASYMMETRIC_GRID)
        if ok:
            c = centres.reshape(-1, 2)
            truth = det.pixels[g]
            err = min(np.abs(c - truth).max(), np.abs(c[::-1] - truth).max())
            assert err < 0.6
            hits += 1
    assert hits >= 2


@pytest.mark.slow
def test_chessboard_and_symmetric_grid_render(tmp_path):
    for board in (CalibrationBoard("chessboard", 7, 5, 0.04), CalibrationBoard("symmetric_grid", 5, 4, 0.05, 3.0)):
        sc = _scenario(duration=0.05)
        sc.board = board
        sc.cameras = sc.cameras[1:]
        res = simulate(sc, seed=1)
        img = res.rig.frames["fr"].images[1]
        det = res.truth.detections["fr"]
        assert det.valid.any()
        if board.type.value == "chessboard":
            ok, corners = cv2.findChessboardCorners(img, (7, 5))
            assert ok
            c = corners.reshape(-1, 2)
            g = np.searchsorted(det.t_ns, res.rig.frames["fr"].t_ns[1])
            truth = det.pixels[g]
            assert min(np.abs(c - truth).max(), np.abs(c[::-1] - truth).max()) < 0.5
        else:
            assert img.min() < 60 and img.max() > 150


def test_writers_npz_and_ground_truth(tmp_path, small_result):
    from ekalibr_torch.io import read_npz

    out = tmp_path / "run"
    write_result(small_result, out, "npz")
    rig = read_npz(out / "recording.npz")
    assert len(rig.events["ev"]) == len(small_result.rig.events["ev"])
    assert np.array_equal(rig.imus["imu1"].gyro, small_result.rig.imus["imu1"].gyro)
    gt = yaml.safe_load((out / "ground_truth.yaml").read_text())
    assert gt["reference_imu"] == "imu0" and gt["imus"]["imu1"]["dt_bi_to_br"] == 0.003
    assert gt["cameras"]["fr"]["dt_cj_to_br"] == -0.01 and len(gt["cameras"]["fr"]["R_br_cj"]) == 3
    so3, pos = read_truth_splines(out / "ground_truth.npz")
    t = torch.tensor([int(0.6e9)])
    assert torch.allclose(so3.rotation(t), small_result.truth.so3_spline.rotation(t), atol=1e-12)
    with pytest.raises(FileExistsError):
        write_result(small_result, out, "npz")


def test_rosbag_writer_message_counts_and_time_spans(tmp_path, small_result):
    from rosbags.highlevel import AnyReader

    out = tmp_path / "bag"
    write_result(small_result, out, "bag")
    rig = small_result.rig
    with AnyReader([out / "recording.bag"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts["/imu0"] == len(rig.imus["imu0"]) and counts["/imu1"] == len(rig.imus["imu1"])
        assert counts["/fr"] == len(rig.frames["fr"]) and counts["/ev"] >= 1
        stamps = {}
        for conn, t, _ in reader.messages():
            stamps.setdefault(conn.topic, []).append(t)
    assert stamps["/imu1"][0] == rig.imus["imu1"].t_ns[0] and stamps["/imu1"][-1] == rig.imus["imu1"].t_ns[-1]
    assert stamps["/fr"][0] == rig.frames["fr"].t_ns[0]
    assert max(stamps["/ev"]) == rig.events["ev"].t_ns[-1]
    assert (out / "detections.npz").exists()


@pytest.mark.slow
def test_cli_writes_a_folder_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "cli"
    cfg = tmp_path / "sc.yaml"
    from ekalibr_torch.sim import scenario_to_dict

    cfg.write_text(yaml.safe_dump(scenario_to_dict(_scenario(duration=0.1))))
    assert cli_main(["--out", str(out), "--config", str(cfg), "--seed", "3"]) == 0
    assert (out / "recording.npz").exists() and (out / "ground_truth.yaml").exists()
    assert cli_main(["--out", str(out), "--config", str(cfg)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
