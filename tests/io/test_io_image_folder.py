"""Image folders named by stamp + IMU text (table or one file per sample), written here with OpenCV / numpy."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from ekio_helpers import file_fingerprint

from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io import detect_format, read_any, read_image_folder
from ekalibr_torch.io.image_folder import stems_to_ns

T0 = 1_690_000_000_123_456_789


def _write(root, imu="csv", header="t,gx,gy,gz,ax,ay,az"):
    rng = np.random.default_rng(0)
    imgs = {}
    for cam, shape in (("cam0", (24, 32)), ("cam1", (24, 32, 3))):
        (root / cam).mkdir(parents=True)
        for k in (2, 0, 1):  # written out of order: the reader sorts by stamp
            img = rng.integers(0, 256, shape, dtype=np.uint8)
            cv2.imwrite(str(root / cam / f"{T0 + k * 50_000_000}.png"), img)
            imgs[(cam, k)] = img
    t = T0 + np.arange(20) * 5_000_000
    g, a = rng.normal(size=(20, 3)), rng.normal(size=(20, 3)) + [0, 0, 9.81]
    if imu == "csv":
        rows = np.column_stack([g, a]) if "gx" in header.split(",")[1] else np.column_stack([a, g])
        with open(root / "imu.csv", "w") as f:
            f.write(header + "\n")
            for tk, r in zip(t, rows):
                f.write(f"{tk}," + ",".join(f"{v:.17g}" for v in r) + "\n")
    elif imu == "files":
        (root / "imu").mkdir()
        for k in range(20):
            (root / "imu" / f"{t[k]}.txt").write_text(" ".join(f"{v:.17g}" for v in (*g[k], *a[k])))
    return imgs, t, g, a


@pytest.mark.parametrize("imu,header", [("csv", "t,gx,gy,gz,ax,ay,az"), ("csv", "timestamp,ax,ay,az,gx,gy,gz"),
                                        ("files", None)])
def test_cameras_and_imu(tmp_path, imu, header):
    root = tmp_path / "capture"
    imgs, t, g, a = _write(root, imu, header or "")
    before = file_fingerprint(root)
    assert detect_format(root) == "image_folder"
    rig = read_any(root)
    assert file_fingerprint(root) == before
    for cam in ("cam0", "cam1"):
        fr = rig.frames[cam]
        assert list(fr.t_ns) == [T0, T0 + 50_000_000, T0 + 100_000_000]
        for k in range(3):
            assert np.array_equal(fr.images[k], imgs[(cam, k)])
    imu_s = rig.imus["imu"]
    assert np.array_equal(imu_s.t_ns, t)
    # the values were written with 17 significant digits: they come back to the last bit either way round
    assert np.array_equal(imu_s.gyro, g) and np.array_equal(imu_s.accel, a)


def test_stamp_units_and_bad_names(tmp_path):
    assert list(stems_to_ns(["1690000000.000000001", "1690000000.5"], "auto", "x")) == [1690000000000000001,
                                                                                      1690000000500000000]
    assert list(stems_to_ns(["1690000000123456"], "auto", "x")) == [1690000000123456000]
    assert list(stems_to_ns(["15"], "ms", "x")) == [15_000_000]
    root = tmp_path / "r"
    (root / "cam0").mkdir(parents=True)
    cv2.imwrite(str(root / "cam0" / "100.png"), np.zeros((4, 4), np.uint8))
    cv2.imwrite(str(root / "cam0" / "frame_a.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(DataFormatError, match=r"cam0.*'frame_a' is not a time stamp"):
        read_image_folder(root)
    (root / "cam0" / "frame_a.png").unlink()
    (root / "cam0" / "200.png").write_bytes(b"\x89PNG truncated")
    with pytest.raises(DataFormatError, match=r"cam0.*cannot read image .*200\.png"):
        read_image_folder(root, time_unit="ns")
    (root / "cam0" / "200.png").unlink()
    (root / "imu.csv").write_text("t,gx,gy,gz,ax,ay,az\n1,2,3\n")
    with pytest.raises(DataFormatError, match=r"imu\.csv"):
        read_image_folder(root, time_unit="ns")
    (root / "imu.csv").unlink()
    (root / "imu").mkdir()
    (root / "imu" / "5.txt").write_text("1 2 3 4 5")
    with pytest.raises(DataFormatError, match=r"5\.txt.*six numbers"):
        read_image_folder(root, time_unit="ns")
    empty = tmp_path / "e"
    (empty / "notes").mkdir(parents=True)
    with pytest.raises(DataFormatError, match="unknown layout"):
        read_any(empty)
