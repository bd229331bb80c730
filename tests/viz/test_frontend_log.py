"""The front end's intermediate images in the rerun recording: written, then read back from the .rrd
(``rerun.chunk.RrdReader``) and compared with the ``WindowImages`` and ``GridDetections`` they came from."""
from collections import defaultdict

import numpy as np
import pytest

from ekalibr_torch.data import BoardType, CalibrationBoard, GridDetections
from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic
from ekalibr_torch.events import FrontEndConfig, WindowImages, extract_grids
from ekalibr_torch.events._synthetic import generate_sequence
from ekalibr_torch.viz import log_calibration, log_frontend
from ekalibr_torch.viz.frontend_log import time_surface_rgb

rr = pytest.importorskip("rerun")
chunk = pytest.importorskip("rerun.chunk")
if not hasattr(chunk, "RrdReader"):
    pytest.skip("this rerun version cannot read .rrd files back (no rerun.chunk.RrdReader)", allow_module_level=True)


# ------------------------------------------------------------------------------------------------ read back
def _load(path):
    """entity path -> rows sorted by ``time`` (dict: "time" -> int ns, component -> arrow scalar), and
    entity path -> static components (component -> arrow scalar)."""
    import pyarrow as pa

    temporal, static = defaultdict(list), defaultdict(dict)
    for ch in chunk.RrdReader(str(path)).stream():
        rb = ch.to_record_batch()
        comps = [n for n in rb.schema.names if ":" in n]
        if ch.is_static:
            for n in comps:
                static[ch.entity_path][n] = rb.column(n)[rb.num_rows - 1]
            continue
        if "time" not in rb.schema.names:
            continue
        t = rb.column("time").cast(pa.int64()).to_numpy()
        for i in range(rb.num_rows):
            temporal[ch.entity_path].append({"time": int(t[i]), **{n: rb.column(n)[i] for n in comps}})
    return {e: sorted(r, key=lambda row: row["time"]) for e, r in temporal.items()}, static


def _arr(scalar, width=None) -> np.ndarray:
    """Values of one row of a (list of) list / fixed-size-list column as numpy, (n, width) if width."""
    v = scalar.values
    while hasattr(v, "flatten"):  # list<list<uint8>>, list<fixed_size_list<float, 2>>: down to the numbers
        v = v.flatten()
    v = np.asarray(v.to_numpy(zero_copy_only=False))
    return v.reshape(-1, width) if width else v


def _strips(scalar) -> list[np.ndarray]:
    return [np.asarray(s.values.flatten().to_numpy(zero_copy_only=False)).reshape(-1, 2) for s in scalar.values]


def _rgba(scalar) -> np.ndarray:
    """(n, 4) uint8 RGBA of a Color row (rerun stores 0xRRGGBBAA as uint32)."""
    c = _arr(scalar).astype(np.uint32)
    return np.stack([(c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255, c & 255], 1).astype(np.uint8)


# ------------------------------------------------------------------------------------ front end -> .rrd
EVERY = 3


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    seq = generate_sequence(duration_s=0.25, seed=1)
    det, diag = extract_grids(seq.events, seq.board, FrontEndConfig(keep_images=True, keep_images_every=EVERY))
    res = CalibrationResult("dvs0", {"dvs0": Extrinsic()},
                            {"dvs0": CameraCalibration(346, 260, [300, 300, 173, 130], [0, 0, 0, 0, 0])})
    path = log_calibration(tmp_path_factory.mktemp("rrd") / "frontend.rrd", res, board_points=seq.board.points(),
                           detections={"dvs0": det}, frontend={"dvs0": diag.images})
    rows, static = _load(path)
    return seq, det, diag, rows, static


@pytest.mark.slow
def test_entities_and_one_row_per_kept_window(recorded):
    seq, det, diag, rows, static = recorded
    assert diag.num_windows == 10 and len(det) >= 8
    assert [im.window for im in diag.images] == [0, 3, 6, 9]
    base = "/cams/dvs0/frontend/"
    t_kept = [int(diag.window_t_ns[k]) for k in range(0, diag.num_windows, EVERY)]
    for name in ("time_surface", "clusters", "normal_flow", "circles", "grid/points", "grid/rows"):
        assert base + name in rows, name
        assert [r["time"] for r in rows[base + name]] == t_kept, name  # exact ns stamps on the `time` timeline
    # the detections live in the same 2-D space, shifted onto rerun's pixel centres
    drows = rows["/cams/dvs0/detections"]
    assert [r["time"] for r in drows] == det.t_ns.tolist()
    np.testing.assert_allclose(_arr(drows[0]["Points2D:positions"], 2), det.pixels[0][det.valid[0]] + 0.5,
                               atol=1e-4)


def test_time_surface_pixels(recorded):
    _, _, diag, rows, _ = recorded
    for im, row in zip(diag.images, rows["/cams/dvs0/frontend/time_surface"]):
        fmt = row["Image:format"].values[0].as_py()
        assert (fmt["width"], fmt["height"]) == (346, 260)
        img = _arr(row["Image:buffer"]).reshape(260, 346, 3)
        np.testing.assert_array_equal(img, time_surface_rgb(im))
        # the colour mapping keeps the decayed surface in the polarity's channel (R positive, B negative)
        ts, pol = im.time_surface, im.polarity
        assert (ts > 0).sum() > 1000 and (pol & (ts > 0)).any() and (~pol & (ts > 0)).any()
        np.testing.assert_array_equal(np.where(pol, img[..., 0], img[..., 2]), ts)
        assert (img[pol & (ts > 20), 0] > img[pol & (ts > 20), 2]).all()
        assert (img[~pol & (ts > 20), 2] > img[~pol & (ts > 20), 0]).all()
        assert (img[ts == 0] == 0).all()


def test_normal_flow_arrows(recorded):
    _, _, diag, rows, _ = recorded
    for im, row in zip(diag.images, rows["/cams/dvs0/frontend/normal_flow"]):
        origins, vectors = _arr(row["Arrows2D:origins"], 2), _arr(row["Arrows2D:vectors"], 2)
        assert origins.shape[0] == vectors.shape[0] == im.flows.shape[0] > 100
        np.testing.assert_allclose(origins, im.flows[:, 0:2] + 0.5, atol=1e-4)
        np.testing.assert_allclose(vectors, im.flows[:, 2:4] * 0.01, rtol=1e-5, atol=1e-5)
        assert _rgba(row["Arrows2D:colors"]).shape[0] == im.flows.shape[0]


def test_cluster_segmentation(recorded):
    seq, _, diag, rows, static = recorded
    ctx = static["/cams/dvs0/frontend/clusters"]["AnnotationContext:context"].as_py()[0]
    labels = {c["class_id"]: c["class_description"]["info"]["label"] for c in ctx}
    assert labels == {0: "none", 1: "RUN", 2: "CHASE", 3: "OTHER"}
    alpha = {c["class_id"]: c["class_description"]["info"]["color"] & 255 for c in ctx}
    assert alpha == {0: 0, 1: 255, 2: 255, 3: 255}  # no cluster: transparent over the time surface
    for im, row in zip(diag.images, rows["/cams/dvs0/frontend/clusters"]):
        seg = _arr(row["SegmentationImage:buffer"]).reshape(260, 346)
        assert ((seg > 0) == (im.cluster_labels >= 0)).all()
        on = im.cluster_labels >= 0
        np.testing.assert_array_equal(seg[on], im.cluster_types[im.cluster_labels[on]] + 1)
        # every cluster is painted with its own type; the discs' RUN and CHASE clusters are all there
        K = im.cluster_types.shape[0]
        assert set(np.unique(im.cluster_labels[on])) == set(range(K))
        counts = np.bincount(seg[on], minlength=4)
        assert (counts[1:3] > 10 * seq.board.num_points).all()


def test_circles_and_grid(recorded):
    seq, det, diag, rows, _ = recorded
    rows_of_board = seq.board.rows
    for im, crow, prow, lrow in zip(diag.images, rows["/cams/dvs0/frontend/circles"],
                                    rows["/cams/dvs0/frontend/grid/points"], rows["/cams/dvs0/frontend/grid/rows"]):
        centers, half = _arr(crow["Ellipses2D:centers"], 2), _arr(crow["Ellipses2D:half_sizes"], 2)
        assert centers.shape[0] == im.circles.shape[0] >= seq.board.num_points
        np.testing.assert_allclose(centers, im.circles[:, 0:2] + 0.5, atol=1e-4)
        np.testing.assert_allclose(half, im.circles[:, [2, 2]], rtol=1e-6)
        assert im.grid_found
        assert (_rgba(crow["Ellipses2D:colors"])[:, :3] == (0, 220, 0)).all()
        # the grid of the observation at the window's time: every board point, one strip per board row
        g = int(np.nonzero(det.t_ns == im.t_ns)[0][0])
        np.testing.assert_allclose(_arr(prow["Points2D:positions"], 2), det.pixels[g] + 0.5, atol=1e-4)
        strips = _strips(lrow["LineStrips2D:strips"])
        assert len(strips) == rows_of_board and all(s.shape == (seq.board.cols, 2) for s in strips)
        np.testing.assert_allclose(np.concatenate(strips), det.pixels[g] + 0.5, atol=1e-4)
        assert (_rgba(lrow["LineStrips2D:colors"])[:, :3] == (0, 200, 0)).all()


# ---------------------------------------------------------------------------------- hand-made windows
def _windows():
    H, W = 6, 8
    ts = np.zeros((H, W), np.uint8)
    ts[1, 2], ts[4, 6] = 200, 90
    pol = np.zeros((H, W), bool)
    pol[1, 2] = True
    lab = np.full((H, W), -1, np.int32)
    lab[0:2, 0:3], lab[3:5, 5:8] = 0, 1
    a = WindowImages(1_000_000_000, ts, pol,
                     np.array([[2.0, 1.0, 300.0, 0.0], [6.0, 4.0, 0.0, 200.0], [3.0, 3.0, -100.0, 0.0]]), lab,
                     np.array([0, 2], np.int8), np.array([[2.0, 1.0, 1.5], [6.0, 4.0, 2.5]]), False, window=0)
    b = WindowImages(1_020_000_000, np.zeros((H, W), np.uint8), np.zeros((H, W), bool), np.zeros((0, 4)),
                     np.full((H, W), -1, np.int32), np.zeros(0, np.int8), np.zeros((0, 3)), False, window=1)
    board = CalibrationBoard(BoardType.SYMMETRIC_GRID, 4, 2, 0.05)
    px = np.arange(16, dtype=np.float64).reshape(2, 8, 1) * np.array([1.0, 0.5])
    px = np.repeat(px[:1], 2, 0) + np.array([[[0.0, 0.0]], [[10.0, 0.0]]])
    valid = np.ones((2, 8), bool)
    valid[1, 1] = False  # a tracked incomplete grid: point 1 (row 0) missing
    det = GridDetections(np.array([997_000_000, 1_001_000_000]), np.where(valid[..., None], px, -1.0), valid,
                         board.points(), W, H, "cam", complete=np.array([True, False]))
    return [a, b], det


@pytest.mark.parametrize("ellipses", [True, False])
def test_log_frontend_hand_made(tmp_path, monkeypatch, ellipses):
    if not ellipses:
        monkeypatch.delattr(rr, "Ellipses2D")  # older rerun: circles as closed line strips
    images, det = _windows()
    rec = rr.RecordingStream(application_id="test_frontend_log")
    rec.save(str(tmp_path / "f.rrd"))
    log_frontend(rec, "cam/left", images, det)
    rec.flush()
    rec.disconnect()
    rows, static = _load(tmp_path / "f.rrd")
    base = "/cams/cam_left/frontend/"
    # a, b: the two windows' rows of (time_surface, clusters, normal_flow, circles, grid/points, grid/rows)
    a, b = zip(*(rows[base + n] for n in ("time_surface", "clusters", "normal_flow", "circles", "grid/points",
                                          "grid/rows")))
    assert [r["time"] for r in rows[base + "time_surface"]] == [1_000_000_000, 1_020_000_000]
    img = _arr(a[0]["Image:buffer"]).reshape(6, 8, 3)
    assert tuple(img[1, 2]) == (200, 60, 20) and tuple(img[4, 6]) == (14, 45, 90)  # positive / negative
    assert img.sum() == 200 + 60 + 20 + 14 + 45 + 90  # black elsewhere
    seg = _arr(a[1]["SegmentationImage:buffer"]).reshape(6, 8)
    assert (seg[0:2, 0:3] == 1).all() and (seg[3:5, 5:8] == 3).all() and seg.sum() == 6 * 1 + 6 * 3
    assert _arr(b[1]["SegmentationImage:buffer"]).sum() == 0
    # arrows: +0.5 px origins, nf * 10 ms, hue by direction (+x red, +y chartreuse, -x cyan)
    np.testing.assert_allclose(_arr(a[2]["Arrows2D:origins"], 2), [[2.5, 1.5], [6.5, 4.5], [3.5, 3.5]])
    np.testing.assert_allclose(_arr(a[2]["Arrows2D:vectors"], 2), [[3.0, 0.0], [0.0, 2.0], [-1.0, 0.0]], atol=1e-6)
    np.testing.assert_array_equal(_rgba(a[2]["Arrows2D:colors"])[:, :3], [[255, 0, 0], [128, 255, 0], [0, 255, 255]])
    assert _arr(b[2]["Arrows2D:vectors"]).size == 0  # an empty window clears the previous arrows
    # circles: red (no grid in this window)
    if ellipses:
        np.testing.assert_allclose(_arr(a[3]["Ellipses2D:half_sizes"], 2), [[1.5, 1.5], [2.5, 2.5]])
        assert (_rgba(a[3]["Ellipses2D:colors"])[:, :3] == (255, 60, 60)).all()
        assert _arr(b[3]["Ellipses2D:centers"]).size == 0
    else:
        circ = _strips(a[3]["LineStrips2D:strips"])
        assert len(circ) == 2 and all(s.shape == (33, 2) for s in circ)
        np.testing.assert_allclose(np.linalg.norm(circ[1] - [6.5, 4.5], axis=1), 2.5, atol=1e-5)
        assert (_rgba(a[3]["LineStrips2D:colors"])[:, :3] == (255, 60, 60)).all()
    # grid: the nearest observation (1 ms after, tracked incomplete: orange) wins over the complete one 3 ms
    # before; its missing point 1 splits row 0 into [0] (dropped) and [2, 3]; row 1 is whole
    pts = _arr(a[4]["Points2D:positions"], 2)
    np.testing.assert_allclose(pts, det.pixels[1][det.valid[1]] + 0.5)
    assert (_rgba(a[4]["Points2D:colors"])[:, :3] == (255, 140, 0)).all()
    strips = _strips(a[5]["LineStrips2D:strips"])
    assert [s.shape[0] for s in strips] == [2, 4]
    np.testing.assert_allclose(strips[0], det.pixels[1, 2:4] + 0.5)
    np.testing.assert_allclose(strips[1], det.pixels[1, 4:8] + 0.5)
    # window b: no observation within 5 ms -> empty grid
    assert _arr(b[4]["Points2D:positions"]).size == 0 and len(_strips(b[5]["LineStrips2D:strips"])) == 0
    assert static[base + "clusters"]["AnnotationContext:context"] is not None
