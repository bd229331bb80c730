"""The simulator's Kalibr AprilGrid (sim._aprilgrid_texture): its 36h11 codes against the ``aprilgrid`` package's
table, and rendered frames read by the ``aprilgrid`` detector with the right ids and Kalibr corner numbering at the
projected board points (sub-pixel)."""
import numpy as np
import pytest

from ekalibr_torch.data import BoardType, CalibrationBoard
from ekalibr_torch.sim._aprilgrid_texture import board_points_w, kalibr_tag_bits
from ekalibr_torch.sim._geometry import project_np, to_camera

BOARD = CalibrationBoard(BoardType.APRILGRID, 4, 3, 0.05, tag_spacing=0.3)


def test_tag_codes_are_kalibrs():
    tags = pytest.importorskip("aprilgrid.tag_codes")
    for tid in (0, 1, 17, 200, 586):
        want = np.array([c == "1" for c in np.binary_repr(tags.APRILTAG_CODE_DICT["t36h11"][tid], 36)]).reshape(6, 6)
        assert np.array_equal(kalibr_tag_bits(tid), want), tid


def test_rendered_aprilgrid_is_read_with_kalibr_numbering():
    pytest.importorskip("aprilgrid")
    from ekalibr_torch.frames import detect_points
    from ekalibr_torch.sim import CameraSpec, Scenario, TrajectorySpec, prepare

    cam = CameraSpec(name="cam0", kind="frame", width=960, height=720, fx=840.0, fy=838.0, cx=482.6, cy=357.2,
                     dist=(-0.05, 0.01, 0.0, 0.0, 0.0))
    sc = Scenario(name="aprilgrid_frames", duration_s=2.0, imus=[], cameras=[cam], board=BOARD, board_margin_m=0.03,
                  trajectory=TrajectorySpec(distance_m=0.55, view="full", angular_rate_rms=0.3,
                                            rotation_amplitude_deg=15.0, position_amplitude_m=(0.05, 0.05, 0.05)))
    _, cams, _ = prepare(sc, seed=3)
    rig = cams["cam0"]
    errs = []
    for t in (0.8, 1.7):
        img = rig.render(np.array([t]))[0].numpy().reshape(rig.H, rig.W)
        got = detect_points(np.clip(255 * img, 0, 255).astype(np.uint8), BOARD, min_tags=1)
        assert got is not None, t
        pix, valid = got
        assert valid.sum() == BOARD.num_points, (t, valid.sum())  # every tag, ids and 4 corners each
        R, p = rig.pose(np.array([t]))
        uv = project_np(rig.model, to_camera(R, p, board_points_w(BOARD)))[0][0]
        errs.append(np.linalg.norm(pix - uv, axis=1))  # point k of the detection is board point k
    e = np.concatenate(errs)
    # the detector's own corner error: its 11 x 11 px cornerSubPix window also holds the bits and the gap square
    # next to a corner (measured: median 0.25 px with 38 px tags, 0.085 px with these ~75 px tags, 0.02 px at 110)
    assert np.median(e) < 0.12 and e.max() < 0.25, (np.median(e), e.max())


def test_texture_edges_at_the_board_geometry():
    """Dark coverage 1/2 on the edges of tag 0's border and its gap square, 0 / 1 a footprint away (trilinear
    sample symmetric about the edge), in the simulator's frame w (Kalibr's target turned over)."""
    import torch

    from ekalibr_torch.sim._aprilgrid_texture import AprilGridTexture

    tex = AprilGridTexture(BOARD, 0.03)
    s, gap = BOARD.spacing, BOARD.spacing * BOARD.tag_spacing
    y_w = lambda yb: tex.y_extent - yb  # noqa: E731
    for fp in (2e-4, 1e-3):  # footprints below and above the texel
        inv = torch.full((3,), 1.0 / fp)
        w = max(fp, tex.texel)  # a footprint below the texel: the bilinear ramp is one texel wide
        off = torch.tensor([-1.5 * w, 0.0, 1.5 * w])
        # left edge of tag 0 (x = 0) half-way up its border ring: gap (white) -> border (black)
        d = tex.dark(off, torch.full((3,), y_w(0.5 * s)), inv)
        assert torch.allclose(d, torch.tensor([0.0, 0.5, 1.0]), atol=1e-3), (fp, d)
        # the gap square left of tag 0's origin: x in [-gap, 0], y in [-gap, 0]; its lower edge y = -gap
        d = tex.dark(torch.full((3,), -0.5 * gap), y_w(-gap + off), inv)
        assert torch.allclose(d, torch.tensor([0.0, 0.5, 1.0]), atol=1e-3), (fp, d)


def test_simulated_frame_camera_detections_match_the_truth():
    """simulate() with a frame camera and an AprilGrid: the detector's views of the rendered (motion-blurred)
    frames agree with the simulator's true detections (point k = Kalibr's point k) at the same stamps."""
    pytest.importorskip("aprilgrid")
    from ekalibr_torch.frames import detect_grids
    from ekalibr_torch.sim import CameraSpec, FrameSpec, Scenario, TrajectorySpec, simulate

    cam = CameraSpec(name="cam0", kind="frame", width=346, height=260, fx=300.0, fy=299.5, cx=172.8, cy=129.6,
                     frames=FrameSpec(rate_hz=20.0, exposure_s=0.002))
    sc = Scenario(name="aprilgrid_frame_camera", duration_s=1.0, imus=[], cameras=[cam], detection_rate_hz=20.0,
                  board=CalibrationBoard(BoardType.APRILGRID, 4, 3, 0.13, tag_spacing=0.3), board_margin_m=0.03,
                  trajectory=TrajectorySpec(distance_m=1.0, view="full", angular_rate_rms=0.3))
    res = simulate(sc, seed=1)
    det = detect_grids(res.rig.frames["cam0"], sc.board)
    truth = res.truth.detections["cam0"]
    assert len(det) >= 15
    errs = []
    for g in range(len(det)):
        k = int(np.argmin(np.abs(truth.t_ns - det.t_ns[g])))
        v = det.valid[g] & truth.valid[k]
        if abs(int(truth.t_ns[k]) - int(det.t_ns[g])) < 1_000_000 and v.any():
            errs.append(np.linalg.norm(det.pixels[g][v] - truth.pixels[k][v], axis=1))
    e = np.concatenate(errs)
    assert len(errs) >= 10 and np.median(e) < 0.3 and np.percentile(e, 95) < 0.6, (len(errs), np.median(e))
