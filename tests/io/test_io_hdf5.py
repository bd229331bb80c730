"""HDF5 event files (DSEC, M3ED, e2calib, Prophesee layouts) written here with h5py; codec refusal; bad input."""
from __future__ import annotations

import time

import numpy as np
import pytest
from ekio_helpers import file_fingerprint
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io import detect_format, read_any, read_hdf5_events

h5py = pytest.importorskip("h5py")


def _events(n=2000, w=640, h=480, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.integers(0, w, n).astype(np.uint16), rng.integers(0, h, n).astype(np.uint16),
            np.sort(rng.integers(0, 5_000_000, n)).astype(np.int64), rng.integers(0, 2, n).astype(np.uint8))


def test_dsec_layout_with_t_offset_and_blosc(tmp_path):
    hdf5plugin = pytest.importorskip("hdf5plugin")
    x, y, t, p = _events()
    path = tmp_path / "events.h5"
    with h5py.File(path, "w") as f:
        for k, v in zip("xytp", (x, y, t.astype(np.uint32), p)):
            f.create_dataset(f"events/{k}", data=v, **hdf5plugin.Blosc(cname="zstd"))
        f["t_offset"] = np.int64(1_500_000_000_000_000)
        f["ms_to_idx"] = np.searchsorted(t, np.arange(0, 5000) * 1000)
    before = file_fingerprint(path)
    assert detect_format(path) == "hdf5"
    rig = read_any(path, width=640, height=480)
    assert file_fingerprint(path) == before and sorted(q.name for q in tmp_path.iterdir()) == ["events.h5"]
    ev = rig.events["events"]
    assert np.array_equal(ev.t_ns, (t + 1_500_000_000_000_000) * 1000)
    assert np.array_equal(ev.x, x) and np.array_equal(ev.y, y) and np.array_equal(ev.polarity, p == 1)
    with pytest.raises(DataFormatError, match=r"events\.h5.*width= and height="):
        read_hdf5_events(path)


def test_m3ed_two_cameras_e2calib_top_level_and_attributes(tmp_path):
    path = tmp_path / "m3ed.h5"
    with h5py.File(path, "w") as f:
        for side, seed in (("left", 1), ("right", 2)):
            x, y, t, p = _events(500, 1280, 720, seed)
            g = f.create_group(f"prophesee/{side}")
            g.attrs["width"], g.attrs["height"] = 1280, 720
            for k, v in zip("xytp", (x, y, t, p)):
                g.create_dataset(k, data=v, compression="lzf")
    rig = read_hdf5_events(path)
    assert sorted(rig.events) == ["prophesee/left", "prophesee/right"]
    x, y, t, p = _events(500, 1280, 720, 2)
    r = rig.events["prophesee/right"]
    assert (r.width, r.height) == (1280, 720) and np.array_equal(r.t_ns, t * 1000) and np.array_equal(r.x, x)
    assert list(read_hdf5_events(path, group="prophesee/left").events) == ["prophesee/left"]
    e2 = tmp_path / "e2calib.h5"
    x, y, t, p = _events(300, 346, 260, 3)
    with h5py.File(e2, "w") as f:
        f.attrs["geometry"] = "346x260"
        for k, v in zip("xytp", (x, y, t * 1000, p)):
            f.create_dataset(k, data=v)
    ev = read_hdf5_events(e2, time_unit="ns").events["events"]
    assert (ev.width, ev.height) == (346, 260) and np.array_equal(ev.t_ns, t * 1000)


def _prophesee_file(path, with_filter):
    from h5py import h5d, h5p, h5s, h5t, h5z

    dt = np.dtype([("x", "<u2"), ("y", "<u2"), ("p", "<i2"), ("t", "<i8")])
    x, y, t, p = _events(400, 1280, 720, 4)
    arr = np.zeros(400, dt)
    arr["x"], arr["y"], arr["p"], arr["t"] = x, y, p, t
    with h5py.File(path, "w") as f:
        g = f.create_group("CD")
        f.attrs["geometry"] = "1280x720"
        dcpl = h5p.create(h5p.DATASET_CREATE)
        dcpl.set_chunk((100,))
        if with_filter:  # recorded in the pipeline as Prophesee's ECF (0x8ECF), which this HDF5 lacks
            dcpl.set_filter(0x8ECF, h5z.FLAG_OPTIONAL)
        ds = h5py.Dataset(h5d.create(g.id, b"events", h5t.py_create(dt), h5s.create_simple((400,)), dcpl=dcpl))
        ds[...] = arr
    return arr


def test_prophesee_compound_and_unavailable_ecf_codec(tmp_path):
    plain = tmp_path / "plain.hdf5"
    arr = _prophesee_file(plain, with_filter=False)
    ev = read_any(plain).events["events"]
    assert np.array_equal(ev.t_ns, arr["t"] * 1000) and np.array_equal(ev.polarity, arr["p"] > 0)
    ecf = tmp_path / "ecf.hdf5"
    _prophesee_file(ecf, with_filter=True)
    assert not h5py.h5z.filter_avail(0x8ECF)
    with pytest.raises(DataFormatError, match=r"ecf\.hdf5.*36559 \(Prophesee ECF\).*hdf5_ecf"):
        read_any(ecf)


def test_bad_hdf5_files(tmp_path):
    path = tmp_path / "a.h5"
    x, y, t, p = _events(100)
    with h5py.File(path, "w") as f:
        f["x"], f["y"], f["t"], f["p"] = x, y, t[:50], p
        f["other"] = np.zeros(3)
    with pytest.raises(DataFormatError, match=r"a\.h5.*one length"):
        read_hdf5_events(path, width=640, height=480)
    empty = tmp_path / "b.h5"
    with h5py.File(empty, "w") as f:
        f["imu"] = np.zeros((3, 6))
    with pytest.raises(DataFormatError, match=r"b\.h5.*no group with x, y, t, p.*imu"):
        read_hdf5_events(empty)
    good = tmp_path / "c.h5"
    with h5py.File(good, "w") as f:
        for k, v in zip("xytp", _events(20000)):
            f.create_dataset(k, data=v, chunks=(1000,), compression="gzip")
    data = good.read_bytes()
    for frac in (0.001, 0.3, 0.7, 0.98):
        q = tmp_path / f"t{frac}.h5"
        q.write_bytes(data[:max(9, int(len(data) * frac))])
        with pytest.raises(DataFormatError) as ei:
            read_hdf5_events(q, width=640, height=480)
        assert str(q) in str(ei.value)
    q = tmp_path / "n.h5"
    q.write_bytes(b"not hdf5 at all")
    with pytest.raises(DataFormatError, match=r"n\.h5.*not an HDF5 file.*byte 0"):
        read_hdf5_events(q)


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(edits=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=8))
def test_fuzz_hdf5(tmp_path, edits):
    path = tmp_path / "f.h5"
    if not path.exists():
        with h5py.File(path, "w") as f:
            for k, v in zip("xytp", _events(3000)):
                f.create_dataset(k, data=v, chunks=(500,), compression="gzip")
    b = bytearray(path.read_bytes())
    for pos, val in edits:
        b[pos % len(b)] = val
    q = tmp_path / "fz.h5"
    q.write_bytes(bytes(b))
    t0 = time.perf_counter()
    try:
        rig = read_hdf5_events(q, width=640, height=480, max_drop_fraction=1.0)
        assert all(len(e.x) == len(e.t_ns) for e in rig.events.values())
    except DataFormatError as err:
        assert str(q) in str(err)
    assert time.perf_counter() - t0 < 5.0
