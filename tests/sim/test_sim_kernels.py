"""Compiled simulator kernels (numba) against their plain references: the torch edge-band render, a numpy
level-crossing generator (the pre-numba implementation, kept here), a stable sort of the merged stream."""
import numpy as np
import torch

from ekalibr_torch.data.board import BoardType, CalibrationBoard
from ekalibr_torch.sim import EventSpec
from ekalibr_torch.sim._band_kernels import band_constants, band_log_intensity, edge_band_circles
from ekalibr_torch.sim._events import EventGenerator, assemble_stream
from ekalibr_torch.sim._render import BoardScene, edge_band, homography_inv, render_band


def _numpy_level_crossings(gen: EventGenerator, t_s, pix, L):
    """The level-crossing rule in plain numpy and Python loops (the reference); updates gen's state."""
    refr = float(gen.spec.refractory_s)
    prev, ref, cp, cn = gen.L_prev[pix], gen.ref[pix].copy(), gen.cp[pix], gen.cn[pix]
    Lc = np.concatenate([prev[None], L], axis=0)
    ts = np.concatenate([[gen.t_prev], t_s])
    last = gen.last_t[pix].copy()
    out = []
    for k in range(1, Lc.shape[0]):
        d = Lc[k] - ref
        pos = d >= cp
        fire = (pos | (d <= -cn)).nonzero()[0]
        c = np.where(pos[fire], cp[fire], cn[fire])
        cnt = np.maximum(np.floor(np.abs(d[fire]) / c), 1).astype(np.int64)
        step = np.where(pos[fire], c, -c).astype(np.float64)
        l0 = Lc[k - 1, fire].astype(np.float64)
        dl = Lc[k, fire].astype(np.float64) - l0
        dl = np.where(dl == 0, 1e-30, dl)
        r0 = ref[fire].astype(np.float64)
        for i in range(1, int(cnt.max(initial=0)) + 1):
            for q in (cnt >= i).nonzero()[0]:
                frac = min(max((r0[q] + i * step[q] - l0[q]) / dl[q], 0.0), 1.0)
                te = ts[k - 1] + frac * (ts[k] - ts[k - 1])
                if refr > 0 and not te - last[fire[q]] >= refr:
                    continue
                last[fire[q]] = te
                out.append((te, pix[fire[q]], bool(pos[fire[q]])))
        ref[fire] = (r0 + cnt * step).astype(np.float32)
    gen.ref[pix], gen.last_t[pix], gen.L_prev[pix], gen.t_prev = ref, last, L[-1], float(t_s[-1])
    out.sort(key=lambda e: e[0])  # stable: (step, level, pixel) order on equal times
    return out


def test_level_crossing_kernel_equals_numpy_reference():
    """Random log intensities (several crossings per step, both polarities, refractory drops) in uneven chunks:
    the compiled generator emits exactly the reference's events, in the same order."""
    rng = np.random.default_rng(0)
    width, height = 7, 5
    n = width * height
    spec = EventSpec(threshold_pos=0.15, threshold_neg=0.2, threshold_sigma=0.03, refractory_s=2e-3,
                     background_rate_hz=0.0)
    L0 = rng.normal(-1.0, 0.3, n).astype(np.float32)
    gen = EventGenerator(width, height, spec, np.random.default_rng(1), L0, 0.0)
    ref_gen = EventGenerator(width, height, spec, np.random.default_rng(1), L0, 0.0)
    expected = []
    t = 0.0
    for K in (1, 5, 17, 3, 40):
        t_s = t + np.cumsum(rng.uniform(2e-4, 3e-3, K))
        t = float(t_s[-1])
        pix = np.sort(rng.choice(n, size=rng.integers(5, n + 1), replace=False))
        L = (L0[pix] + np.cumsum(rng.normal(0.0, 0.25, (K, pix.size)), axis=0)).astype(np.float32)
        expected += _numpy_level_crossings(ref_gen, t_s, pix, L)
        gen.feed(t_s, pix, L)
    x, y, te, p = gen.result()
    assert len(expected) > 200 and p.any() and (~p).any()
    assert np.array_equal(te, np.array([e[0] for e in expected]))
    assert np.array_equal(y.astype(np.int64) * width + x, np.array([e[1] for e in expected]))
    assert np.array_equal(p, np.array([e[2] for e in expected]))


def test_band_kernels_equal_the_torch_render():
    """Edge band (pixels, circles) and log intensities of the compiled kernels equal the torch path bit for bit
    (both circle grids, a distorted lens's pixel areas, poses seen obliquely)."""
    rng = np.random.default_rng(3)
    W, H = 60, 45
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    xy = np.stack([(u.ravel() - 29.5) / 50.0, (v.ravel() - 22.0) / 50.0], 1).astype(np.float32)
    xy *= (1 + 0.05 * (xy ** 2).sum(1, keepdims=True)).astype(np.float32)
    ok = np.ones(W * H, bool)
    ok[:3] = False
    area = (1.0 / 2500.0) * (1 + 0.1 * rng.random(W * H))
    for btype in (BoardType.ASYMMETRIC_GRID, BoardType.SYMMETRIC_GRID):
        board = CalibrationBoard(btype, 4, 5, 0.02, 4.0)
        scene = BoardScene(board, 0.01, 0.8, 0.1, 0.3)
        ang = rng.normal(0.0, 0.25, (6, 3))
        R = np.stack([_rotz(a[2]) @ _rotx(np.pi + a[0]) @ _roty(a[1]) for a in ang])
        p = np.stack([np.array([0.05, 0.04, 0.0]) + rng.normal(0, 0.01, 3) + R[k] @ [0, 0, -0.3] for k in range(6)])
        A = homography_inv(R, p)
        det = torch.linalg.det(torch.as_tensor(A)).abs().clamp_min(1e-30).numpy()
        c = band_constants(scene)
        xt, okt, at = torch.as_tensor(xy), torch.as_tensor(ok), torch.as_tensor(area)
        band = edge_band(scene, xt, okt, A[2:3], 50.0, 50.0, 2.5, at)
        bp, cx, cy, has = edge_band_circles(np.array([0, 0, W, H]), W, A.astype(np.float32)[2], det[2], xy, ok,
                                            area, 2500.0, c, btype == BoardType.ASYMMETRIC_GRID, board.rows,
                                            board.cols, np.float32(2.5))
        assert 100 < bp.size < W * H and np.array_equal(bp, band.index)
        assert np.array_equal(cx, band.cx.numpy()) and np.array_equal(has, band.has_circle.numpy())
        bi = torch.as_tensor(band.index)
        want = render_band(scene, xt[bi], okt[bi], A, 50.0, 50.0, band, at[bi]).add_(1e-3).log_().numpy()
        got = band_log_intensity(A.astype(np.float32), det, xy, ok, area, 2500.0, c, np.float32(0.3),
                                 np.float32(1e-3), bp, cx, cy, has)
        assert np.array_equal(got, want) and np.ptp(want) > 1.0


def _rotx(a):
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def _roty(a):
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _rotz(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_assemble_stream_merge_equals_stable_sort():
    """Sorted parts with equal stamps across and within parts: the merge gives the stable sort's order."""
    rng = np.random.default_rng(5)
    parts = []
    for n in (50, 0, 31, 200):
        t = np.sort(rng.integers(0, 40, n)) * 1e-9
        parts.append((rng.integers(0, 10, n).astype(np.int16), rng.integers(0, 8, n).astype(np.int16), t,
                      rng.random(n) < 0.5))
    s = assemble_stream(parts, 10, 8, "m")
    t_ns = np.rint(np.concatenate([q[2] for q in parts]) * 1e9).astype(np.int64)
    o = np.argsort(t_ns, kind="stable")
    assert np.array_equal(s.t_ns, t_ns[o])
    assert np.array_equal(s.x, np.concatenate([q[0] for q in parts])[o])
    assert np.array_equal(s.y, np.concatenate([q[1] for q in parts])[o])
    parts[0] = (parts[0][0], parts[0][1], parts[0][2][::-1].copy(), parts[0][3])  # an unsorted part is sorted
    s2 = assemble_stream(parts, 10, 8, "m")
    assert np.all(np.diff(s2.t_ns) >= 0)


def test_compiled_event_simulation_equals_the_torch_path(monkeypatch):
    """A whole (short) event stream: compiled band kernels and the torch render give the same events."""
    import ekalibr_torch.sim._cameras as cams_mod
    from ekalibr_torch.sim import CameraSpec, ImuSpec, Scenario, TrajectorySpec
    from ekalibr_torch.sim._simulate import prepare

    cam = CameraSpec(name="ev", width=80, height=60, fx=70.0, fy=70.0, cx=39.5, cy=29.5,
                     dist=(-0.1, 0.01, 0.0, 0.0, 0.0), events=EventSpec(background_rate_hz=0.0))
    sc = Scenario(name="small", duration_s=0.15, imus=[ImuSpec(name="imu")], cameras=[cam],
                  trajectory=TrajectorySpec(angular_rate_rms=0.8), detection_rate_hz=20.0)
    _, cams, _ = prepare(sc, seed=0)
    a, _ = cams_mod.simulate_events(cams["ev"], sc, np.random.default_rng(1))
    monkeypatch.setattr(cams_mod, "is_compiled_board", lambda board: False)
    b, _ = cams_mod.simulate_events(cams["ev"], sc, np.random.default_rng(1))
    assert len(a) > 1000
    for f in ("x", "y", "t_ns", "polarity"):
        assert np.array_equal(getattr(a, f), getattr(b, f))


def test_step_sort_equals_numpy_stable_argsort():
    """The events' per-step stable sort (buckets + insertion, merge-sort fallback for clustered times) equals
    numpy's stable argsort: spread-out times, many ties, a tight cluster, tiny and empty steps."""
    from ekalibr_torch.sim._events import _stable_time_order

    rng = np.random.default_rng(7)
    steps = [rng.uniform(0.0, 1.0, 500), np.round(rng.uniform(1.0, 2.0, 300), 2),
             np.r_[2.0 + 1e-9 * rng.random(400), rng.uniform(2.0, 3.0, 5)], rng.uniform(3.0, 4.0, 7), np.zeros(0),
             np.full(50, 4.5)]
    t = np.concatenate(steps)
    start = np.cumsum([0] + [len(x) for x in steps]).astype(np.int64)
    order = _stable_time_order(t, t.size, start)
    assert np.array_equal(order, np.argsort(t, kind="stable"))
    t2 = t[::-1].copy()  # steps overlapping in time: the whole chunk is sorted
    assert np.array_equal(_stable_time_order(t2, t2.size, start), np.argsort(t2, kind="stable"))
