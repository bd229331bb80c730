"""Blinking-board front end: simulated ground truth (sim._blinking) and the real DVS128 recordings."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from ekalibr_torch.data import BoardType, CalibrationBoard, EventStream
from ekalibr_torch.errors import ConfigError, UnobservableError
from ekalibr_torch.events import BlinkingConfig, extract_blinking_views
from ekalibr_torch.events._blinking import blink_period_ns, saddle_contrast
from ekalibr_torch.sim._blinking import BlinkingScenario, simulate_blinking
from ekalibr_torch.sim._config import CameraSpec
from ekalibr_torch.sim._geometry import project_np

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "dvs128-blinking-checkerboard"


@pytest.fixture(scope="module")
def small_sim():
    cam = CameraSpec(name="cam0", width=160, height=120, fx=140.0, fy=139.0, cx=80.7, cy=59.2,
                     dist=(-0.2, 0.05, 0.0, 0.0, 0.0))
    sc = BlinkingScenario(camera=cam, board=CalibrationBoard(BoardType.CHESSBOARD, 7, 5, 0.03), views=6,
                          periods_per_view=2, blink_hz=12.0, distance_m=0.35, max_tilt_deg=30.0)
    return sc, simulate_blinking(sc, seed=3)


def test_sim_blinking_views_match_truth(small_sim):
    sc, res = small_sim
    assert blink_period_ns(res.events.t_ns, BlinkingConfig(), res.events.polarity) == pytest.approx(1e9 / 12.0,
                                                                                                    rel=0.01)
    det, diag = extract_blinking_views(res.events, sc.board, BlinkingConfig(partial_chessboards=False))
    assert len(diag.segments) == sc.views  # one still segment per view, the moving gaps left out
    assert len(det) >= sc.views - 1 and det.complete.all()
    errs = []
    for g in range(len(det)):
        v = int(np.nonzero((res.view_span_ns[:, 0] <= det.t_ns[g]) & (det.t_ns[g] <= res.view_span_ns[:, 1]))[0][0])
        p_c = sc.board.points() @ res.R_c_w[v].T + res.p_c_w[v]
        uv, ok = project_np(res.camera, p_c)
        assert ok.all()
        e = det.pixels[g] - uv
        if np.linalg.norm(e, axis=1).mean() > 5:  # OpenCV may return a symmetric board rotated by 180 deg
            e = det.pixels[g][::-1] - uv
        errs.append(np.linalg.norm(e, axis=1))
    errs = np.concatenate(errs)
    assert np.sqrt(np.mean(errs ** 2)) < 0.35 and errs.max() < 1.2, (np.sqrt(np.mean(errs ** 2)), errs.max())


def test_saddle_contrast_rejects_an_edge_row():
    img = np.zeros((120, 160), np.uint8)
    s = 16
    for r in range(4):
        for c in range(6):
            if (r + c) % 2 == 0:
                img[20 + r * s:20 + (r + 1) * s, 20 + c * s:20 + (c + 1) * s] = 230
    inner = np.stack(np.meshgrid(20 + s * np.arange(1, 6) - 0.5, 20 + s * np.arange(1, 4) - 0.5), -1)  # (3, 5, 2)
    assert (np.abs(saddle_contrast(img, inner)) > 0.7).all()
    edge = np.stack(np.meshgrid(20 + s * np.arange(1, 6) - 0.5, 20 + s * np.arange(2, 5) - 0.5), -1)  # last row on the edge
    c = saddle_contrast(img, edge)
    assert (np.abs(c[:2]) > 0.7).all() and (np.abs(c[2]) < 0.1).all()


def test_blinking_errors():
    with pytest.raises(ConfigError, match="still_correlation"):
        BlinkingConfig(still_correlation=2.0)
    with pytest.raises(ConfigError, match="min_period_ms"):
        BlinkingConfig(min_period_ms=0.5, bin_ms=1.0)
    rng = np.random.default_rng(0)
    n = 20000  # noise without any blinking
    ev = EventStream(rng.integers(0, 64, n).astype(np.int16), rng.integers(0, 64, n).astype(np.int16),
                     np.sort(rng.integers(0, 400_000_000, n)).astype(np.int64), rng.random(n) < 0.5, 64, 64, "cam")
    with pytest.raises(UnobservableError, match="not periodic|no blink period"):
        extract_blinking_views(ev, CalibrationBoard(BoardType.CHESSBOARD, 7, 5, 0.03))


def _real(i: int) -> EventStream:
    f = DATA / f"checkerboard_{i}.aedat"
    if not f.exists():
        pytest.skip(f"shared data file {f} is absent")
    from ekalibr_torch.io.aedat2 import read_aedat2

    return next(iter(read_aedat2(f).events.values()))


def test_real_dvs128_blinking_view_agrees_with_plain_opencv():
    """checkerboard_1: 33 ms blink, one still view; OpenCV's findChessboardCornersSB on the plain accumulation
    of all events (SOURCE.txt's reference procedure) finds the same 45 corners."""
    ev = _real(1)
    board = CalibrationBoard(BoardType.CHESSBOARD, 9, 5, 0.055)
    det, diag = extract_blinking_views(ev, board)
    assert 32.0 < diag.period_ms < 34.5
    assert len(det) == 1 and det.complete[0]
    acc = np.zeros((128, 128))
    np.add.at(acc, (ev.y.astype(int), ev.x.astype(int)), 1)
    img = np.clip(acc / np.percentile(acc, 99) * 255, 0, 255).astype(np.uint8)
    ok, ref = cv2.findChessboardCornersSB(img, (9, 5), flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    assert ok
    ref = ref.reshape(-1, 2).astype(np.float64)
    got = det.pixels[0]
    if np.linalg.norm(got - ref, axis=1).mean() > 3:
        got = got[::-1]
    assert np.median(np.linalg.norm(got - ref, axis=1)) < 0.35
