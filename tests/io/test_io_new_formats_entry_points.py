"""The new readers behind ekalibr-torch-convert and data=recording (load_recording), on the real files."""
from __future__ import annotations

import numpy as np
import pytest
from omegaconf import OmegaConf

from ekalibr_torch.errors import ConfigError
from ekalibr_torch.io import read_any, read_npz
from ekalibr_torch.io.convert import main as convert_main
from ekalibr_torch.pipeline.data_sources import load_recording

CASES = [("dvs128-blinking-checkerboard/checkerboard_2.aedat", None, "events"),
         ("prophesee-evt-samples/evt3_sample.raw", None, "events"),
         ("prophesee-evt-samples/evt2_sample.raw", None, "events"),
         ("event-camera-msgs-bags/test_events_2", "/event_camera/events:DVS_EVENT", "/event_camera/events")]


@pytest.mark.parametrize("rel,topics,name", CASES)
def test_convert_to_npz_keeps_every_event(shared_data, tmp_path, rel, topics, name):
    src = shared_data / rel
    if not src.exists():
        pytest.skip(f"{src} is absent")
    out = tmp_path / "out.npz"
    argv = [str(src), str(out), "--quiet"] + (["--topics", topics] if topics else [])
    assert convert_main(argv) == 0
    a = read_any(src, topics=dict([topics.rsplit(":", 1)]) if topics else None).events[name]
    b = read_npz(out).events[name]
    assert np.array_equal(a.t_ns, b.t_ns) and np.array_equal(a.x, b.x) and np.array_equal(a.polarity, b.polarity)
    assert convert_main(argv) == 2  # never overwrites


def _cfg(path, **kw):
    base = {"source": "recording", "path": str(path), "topics": None, "begin_s": 0.0, "duration_s": 0.0,
            "cameras": None, "imus": None, "reference_imu": None, "gyro_noise_density": None,
            "accel_noise_density": None, "imu_noise": None, "use_recorded_detections": False,
            "board": {"type": "chessboard", "cols": 9, "rows": 5, "spacing": 0.055}, "intrinsics": "estimate",
            "intrinsics_files": None, "truth": None, "resolution": None}
    base.update(kw)
    return OmegaConf.create(base)


def test_data_recording_reads_aedat2_and_hdf5_with_resolution(shared_data, tmp_path):
    src = shared_data / "dvs128-blinking-checkerboard" / "checkerboard_1.aedat"
    if not src.exists():
        pytest.skip(f"{src} is absent")
    loaded = load_recording(_cfg(src))
    assert list(loaded.rig.events) == ["events"] and len(loaded.rig.events["events"]) == 63_483
    h5py = pytest.importorskip("h5py")
    h5 = tmp_path / "e.h5"
    with h5py.File(h5, "w") as f:
        for k, v in zip("xytp", (np.arange(10) % 5, np.arange(10) % 4, np.arange(10) * 100, np.arange(10) % 2)):
            f[k] = v
    ev = load_recording(_cfg(h5, resolution=[5, 4])).rig.events["events"]
    assert (ev.width, ev.height) == (5, 4) and len(ev) == 10
    with pytest.raises(ConfigError, match="data.resolution"):
        load_recording(_cfg(src, resolution=[5, 4]))
