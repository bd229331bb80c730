"""Benchmark: Kalibr AprilGrid detection on the real EuRoC cam0 image (yac-aprilgrid-images).

Detects the 6 x 6 36h11 AprilGrid of ``target.yaml`` with ekalibr_torch.frames (the ``aprilgrid`` package),
checks Kalibr's numbering against the published board points (``euroc-imu-april/board_points.csv``), then
solves a PnP (OpenCV, ITERATIVE) with the published cam0 intrinsics and radtan distortion
(``euroc-imu-april/cam0_sensor.yaml``) and reports the reprojection RMS. Times ``--repeats`` detections.
Ends with one JSON line: {"tags": .., "corners": .., "pnp_rms_px": .., "detect_ms": ..}

Usage: python scripts/bench_aprilgrid.py [--data ../shared/data] [--image cam0] [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import yaml

from ekalibr_torch.frames import detect_points
from ekalibr_torch.io.kalibr_target import read_kalibr_target


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[1].parent / "shared" / "data"))
    ap.add_argument("--image", default="cam0", choices=["cam0"], help="the camera whose intrinsics are published")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    yac, euroc = Path(a.data) / "yac-aprilgrid-images", Path(a.data) / "euroc-imu-april"
    for p in (yac, euroc):
        if not p.is_dir():
            sys.exit(f"bench_aprilgrid: {p} not found (pass --data)")
    board = read_kalibr_target(yac / "target.yaml")
    published = np.loadtxt(euroc / "board_points.csv", delimiter=",", skiprows=1)
    numbering_err = float(np.abs(board.points() - published[np.argsort(published[:, 0]), 1:]).max())
    img = cv2.imread(str(next(yac.glob(f"{a.image}_*.png"))), cv2.IMREAD_GRAYSCALE)
    times = []
    for _ in range(max(1, a.repeats)):
        t0 = time.perf_counter()
        got = detect_points(img, board)
        times.append(time.perf_counter() - t0)
    if got is None:
        sys.exit("bench_aprilgrid: no AprilGrid found")
    pixels, valid = got
    d = yaml.safe_load((euroc / "cam0_sensor.yaml").read_text().replace("%YAML:1.0", ""))
    fx, fy, cx, cy = d["intrinsics"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    D = np.array(d["distortion_coefficients"], float)
    obj, uv = board.points()[valid], pixels[valid]
    ok, rvec, tvec = cv2.solvePnP(obj, uv, K, D, flags=cv2.SOLVEPNP_ITERATIVE)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, D)
    err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)
    rms = float(np.sqrt(np.mean(err ** 2)))
    tags = int(valid.reshape(-1, 4).all(axis=1).sum())
    print(f"board {board.cols}x{board.rows} tags, tag {board.spacing} m, spacing ratio {board.tag_spacing}; "
          f"target.yaml points vs board_points.csv: max |diff| {numbering_err:.2e} m")
    print(f"detected {tags} tags / {int(valid.sum())} corners in {1e3 * min(times):.1f} ms (best of {len(times)})")
    print(f"PnP with the published cam0 intrinsics: RMS {rms:.3f} px, max {err.max():.3f} px, "
          f"distance {np.linalg.norm(tvec):.3f} m")
    print(json.dumps({"tags": tags, "corners": int(valid.sum()), "pnp_rms_px": round(rms, 4),
                      "detect_ms": round(1e3 * min(times), 1)}))


if __name__ == "__main__":
    main()
