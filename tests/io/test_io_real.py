"""Real recordings in ../shared/data: AEDAT4 files, EuRoC detections + IMU; synthetic ECD / EuRoC folders."""
from __future__ import annotations

import numpy as np
import pytest
from ekio_helpers import T0, file_fingerprint

from ekalibr_torch.data.validate import validate_rig
from ekalibr_torch.io import (
    detect_format,
    read_aedat4,
    read_any,
    read_board_csv,
    read_detections_csv,
    read_ecd_folder,
    read_euroc_folder,
    read_imu_csv,
)

# (folder, file, events, imu samples, frames, event span s, width, height), from each folder's SOURCE.txt
AEDAT4 = [
    ("davis346-faery", "davis346.aedat4", 78_830, 2_363, 59, 2.36, 346, 260),
    ("davis346-aestream", "davis.aedat4", 117_667, 130, 3, 0.13, 346, 260),
    ("dvxplorer-tonic", "sample.aedat4", 111_954, 475, 0, 0.59, 320, 240),
]


@pytest.mark.parametrize("folder,fname,n_ev,n_imu,n_frames,span,w,h", AEDAT4)
def test_aedat4_matches_source_and_reference_decoding(shared_data, folder, fname, n_ev, n_imu, n_frames, span,
                                                      w, h):
    d = shared_data / folder
    before = file_fingerprint(d / fname)
    rig = read_aedat4(d / fname)
    assert file_fingerprint(d / fname) == before  # read-only, never modified
    ev = rig.events["events"]
    assert len(ev) == n_ev and (ev.width, ev.height) == (w, h)
    assert abs((ev.t_ns[-1] - ev.t_ns[0]) * 1e-9 - span) < 0.01
    ref = np.load(d / "events_txyp.npz")  # decoded independently with PyPI aedat 2.3.0
    assert np.array_equal(ev.t_ns, ref["t"] * 1000) and np.array_equal(ev.x, ref["x"])
    assert np.array_equal(ev.y, ref["y"]) and np.array_equal(ev.polarity, ref["p"] > 0)
    imu = rig.imus["imu"]
    assert len(imu) == n_imu
    csv = np.loadtxt(d / "imu.csv", delimiter=",", comments="#")  # t_us, temperature, acc g, gyro deg/s
    assert np.array_equal(imu.t_ns, csv[:, 0].astype(np.int64) * 1000)
    np.testing.assert_allclose(imu.accel, csv[:, 2:5] * 9.81, rtol=0, atol=1e-6)  # m/s^2
    np.testing.assert_allclose(imu.gyro, np.deg2rad(csv[:, 5:8]), rtol=0, atol=1e-8)  # rad/s
    rest = np.linalg.norm(imu.accel, axis=1).mean()
    # SI units: near-static sensors read ~g. These uncalibrated MEMS accelerometers are biased (faery +2.9 %,
    # DVXplorer +7.8 %, aestream -0.5 %), so 2 % only holds for aestream; 10 % separates units for all.
    assert abs(rest / 9.81 - 1) < (0.02 if folder == "davis346-aestream" else 0.10)
    assert np.abs(imu.gyro).max() < np.deg2rad(20)  # deg/s -> rad/s applied
    if n_frames:
        fr = rig.frames["frames"]
        fz = np.load(d / "frames.npz")
        assert len(fr) == n_frames and np.array_equal(fr.t_ns, fz["t"] * 1000)
        assert np.array_equal(fr.images, fz["pixels"])
        assert np.array_equal(fr.exposure_ns, (fz["exposure_end_t"] - fz["exposure_begin_t"]) * 1000)
    else:
        assert not rig.frames
    rep = validate_rig(rig)
    assert rep.ok, str(rep)
    assert detect_format(d / fname) == "aedat4"


def test_euroc_detections_and_imu_csv(shared_data):
    d = shared_data / "euroc-imu-april"
    before = file_fingerprint(d / "cam0_detections.csv.gz")
    det = read_detections_csv(d / "cam0_detections.csv.gz", d / "board_points.csv", "cam0", 752, 480)
    assert file_fingerprint(d / "cam0_detections.csv.gz") == before
    assert len(det) == 1416 and int(det.valid.sum()) == 179_524 and det.num_points == 144
    assert abs((det.t_ns[-1] - det.t_ns[0]) * 1e-9 - 71.9) < 0.05
    assert det.t_ns[0] == 1404733405732800000  # integer ns parsed exactly
    board = read_board_csv(d / "board_points.csv")
    assert np.array_equal(det.board_points, board) and np.allclose(board[1], [0.088, 0, 0])
    np.testing.assert_allclose(det.pixels[0, 0], [175.9867, 336.8252])
    assert np.all(det.pixels[~det.valid] == -1)
    imu = read_imu_csv(d / "imu0.csv", "imu0")
    assert len(imu) == 14_374 and abs(imu.rate_hz - 200) < 0.5 and imu.t_ns[0] == 1404733405747800064
    np.testing.assert_allclose(imu.gyro[0], [0.014661, -0.028623, 0.125664])
    np.testing.assert_allclose(imu.accel[0], [9.365351, -0.335061, -3.277056])


def _write_png(path, img):
    import cv2

    assert cv2.imwrite(str(path), img)


def test_ecd_folder(tmp_path):
    rng = np.random.default_rng(0)
    n = 500
    t = np.sort(rng.uniform(0, 2, n))
    x, y, p = rng.integers(0, 240, n), rng.integers(0, 180, n), rng.integers(0, 2, n)
    np.savetxt(tmp_path / "events.txt", np.c_[t, x, y, p], fmt=["%.9f", "%d", "%d", "%d"])
    ti = np.arange(0, 2, 0.001)
    acc, gyr = rng.normal(size=(len(ti), 3)) + [0, 9.81, 0], rng.normal(size=(len(ti), 3))
    np.savetxt(tmp_path / "imu.txt", np.c_[ti, acc, gyr], fmt="%.9f")
    (tmp_path / "images").mkdir()
    imgs = rng.integers(0, 256, (3, 180, 240), dtype=np.uint8)
    lines = []
    for k in range(3):
        _write_png(tmp_path / "images" / f"frame_{k:08d}.png", imgs[k])
        lines.append(f"{0.5 * k + 0.1:.9f} images/frame_{k:08d}.png")
    (tmp_path / "images.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "calib.txt").write_text("199.09 198.70 132.19 110.71 -0.368 0.150 -0.0003 -0.0003 0.0\n")
    rig = read_ecd_folder(tmp_path)
    assert detect_format(tmp_path) == "ecd"
    ev = rig.events["events"]
    assert len(ev) == n and (ev.width, ev.height) == (240, 180)
    assert np.array_equal(ev.t_ns, np.rint(t * 1e9).astype(np.int64)) and np.array_equal(ev.x, x)
    assert np.array_equal(ev.polarity, p > 0)
    imu = rig.imus["imu"]  # accelerometer first in ECD files
    np.testing.assert_allclose(imu.accel, acc, atol=1e-9)
    np.testing.assert_allclose(imu.gyro, gyr, atol=1e-9)
    assert np.array_equal(rig.frames["frames"].images, imgs)
    assert rig.calib["fx"] == pytest.approx(199.09) and len(rig.calib["dist"]) == 5


def test_euroc_folder(tmp_path):
    rng = np.random.default_rng(1)
    mav = tmp_path / "mav0"
    (mav / "imu0").mkdir(parents=True)
    (mav / "cam0" / "data").mkdir(parents=True)
    ti = T0 + np.arange(100) * 5_000_000
    gyr, acc = rng.normal(size=(100, 3)), rng.normal(size=(100, 3)) + [9.81, 0, 0]
    with open(mav / "imu0" / "data.csv", "w") as f:
        f.write("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y,w_RS_S_z,a_RS_S_x [m s^-2],a_RS_S_y,a_RS_S_z\n")
        for k in range(100):
            f.write(f"{ti[k]}," + ",".join(f"{v:.17g}" for v in (*gyr[k], *acc[k])) + "\n")
    (mav / "imu0" / "sensor.yaml").write_text("%YAML:1.0\nsensor_type: imu\ngyroscope_noise_density: 1.7e-4\n"
                                               "accelerometer_noise_density: 2.0e-3\ngyroscope_random_walk: "
                                               "1.9e-5\naccelerometer_random_walk: 3.0e-3\n")
    tc = T0 + np.arange(4) * 50_000_000 + 1
    imgs = rng.integers(0, 256, (4, 30, 40), dtype=np.uint8)
    with open(mav / "cam0" / "data.csv", "w") as f:
        f.write("#timestamp [ns],filename\n")
        for k in range(4):
            _write_png(mav / "cam0" / "data" / f"{tc[k]}.png", imgs[k])
            f.write(f"{tc[k]},{tc[k]}.png\n")
    before = file_fingerprint(mav)
    rig = read_any(tmp_path)
    assert file_fingerprint(mav) == before
    imu = rig.imus["imu0"]
    assert np.array_equal(imu.t_ns, ti) and np.array_equal(imu.gyro, gyr) and np.array_equal(imu.accel, acc)
    assert imu.gyro_noise_density == 1.7e-4 and imu.accel_random_walk == 3.0e-3
    assert np.array_equal(rig.frames["cam0"].t_ns, tc) and np.array_equal(rig.frames["cam0"].images, imgs)
    assert read_euroc_folder(mav).imus["imu0"].t_ns[0] == T0
