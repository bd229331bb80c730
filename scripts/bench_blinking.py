"""Benchmark: intrinsics of a real DVS128 from a blinking checkerboard (dvs128-blinking-checkerboard, AEDAT 2.0).

Each of the 11 jAER recordings is one still view of a 10 x 6-square checkerboard (9 x 5 inner corners)
flashing on a monitor. For every file: ekalibr_torch.io.aedat2 reads it, the blinking front end
(ekalibr_torch.events.extract_blinking_views) finds the blink period, the still segments and the board;
the views of all files (stamps shifted so the files follow each other) then go to the intrinsics stage
(calib.intrinsics.calibrate_intrinsics: OpenCV init, BA, HAC / white std devs). Repeatability: the views are
split into two disjoint halves (alternating, each with half the complete views) and calibrated separately;
z = (fx_a - fx_b) / sqrt(std_a^2 + std_b^2) should be within 3.
Ends with one JSON line:
    {"views_found", "views_total", "complete", "rms_px", "fx", "fy", "cx", "cy", "fx_std", "fy_std", "cx_std",
     "cy_std", "halves_fx_z", "fx_over_fy", "square_aspect_fit", "rms_px_fx_eq_fy_fitted_aspect",
     "rms_px_fx_eq_fy_square"}
The square-aspect check (:func:`square_aspect_check`) tells a board whose squares are not square (a pattern
stretched to fill a monitor) from a sensor whose pixels are not (fx != fy).

With ``--sim configs/sim/blinking.yaml`` it runs the simulated blinking board instead and ends with
    {"views_found", "views_total", "rms_px", "fx_err_pct", "fy_err_pct", "cx_err_px", "cy_err_px", "fx_std", ...}

Usage: python scripts/bench_blinking.py [--data ../shared/data/dvs128-blinking-checkerboard] [--model pinhole-radtan]
                                        [--square-aspect 1.0667]
       python scripts/bench_blinking.py --sim configs/sim/blinking.yaml [--seed 0] [--views N]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from ekalibr_torch.calib.intrinsics import IntrinsicsConfig, calibrate_intrinsics
from ekalibr_torch.data import BoardType, CalibrationBoard, GridDetections
from ekalibr_torch.events import BlinkingConfig, extract_blinking_views
from ekalibr_torch.io.aedat2 import read_aedat2

#: the recordings' board (SOURCE.txt): 10 x 6 squares of 55 mm on the monitor
BOARD = CalibrationBoard(BoardType.CHESSBOARD, 9, 5, 0.055)


def merge(dets: list[GridDetections], gap_ns: int = 1_000_000_000) -> GridDetections:
    """Views of several recordings as one camera's detections, later files shifted to follow earlier ones."""
    t, px, va, off = [], [], [], 0
    for d in dets:
        if len(d) == 0:
            continue
        t.append(d.t_ns - d.t_ns[0] + off)
        px.append(d.pixels)
        va.append(d.valid)
        off = int(t[-1][-1]) + gap_ns
    v = np.concatenate(va)
    d0 = dets[0]
    return GridDetections(np.concatenate(t), np.concatenate(px), v, d0.board_points, d0.width, d0.height, d0.name,
                          v.all(axis=1))


def square_aspect_check(det: GridDetections, aspects=np.linspace(0.90, 1.15, 26)) -> tuple[float, float, float]:
    """Is fx != fy the lens/sensor or the board? OpenCV calibrations with fx = fy forced (a DVS128's pixels are
    square, 40 um) of the board with its squares stretched along the board's x axis (the monitor's horizontal)
    by each ``aspect``: the aspect of least reprojection RMS (parabola through the three best), and that
    RMS next to the square board's. Pixel anisotropy and board anisotropy are the same for a fronto-parallel
    view only; tilted views tell them apart.

    Returns:
        (aspect of least RMS, RMS there, RMS of the square board), both calibrations with fx = fy.
    """
    import cv2

    def rms_at(a):
        obj, img = [], []
        for g in range(len(det)):
            v = det.valid[g]
            q = det.board_points[v].copy()
            q[:, 0] *= a
            obj.append(q.astype(np.float32))
            img.append(det.pixels[g][v].astype(np.float32))
        K0 = np.array([[det.width, 0, det.width / 2], [0, det.width, det.height / 2], [0, 0, 1.0]])
        return cv2.calibrateCamera(obj, img, (det.width, det.height), K0, None,
                                   flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_ASPECT_RATIO)[0]

    rms = np.array([rms_at(a) for a in aspects])
    k = int(np.clip(np.argmin(rms), 1, len(aspects) - 2))
    c = np.polyfit(aspects[k - 1:k + 2], rms[k - 1:k + 2], 2)
    best = float(-c[1] / (2 * c[0])) if c[0] > 0 else float(aspects[k])
    return best, float(rms_at(best)), float(rms_at(1.0))


def calibrate(det: GridDetections, model: str):
    res = calibrate_intrinsics(det, model=model, config=IntrinsicsConfig(min_complete_grids=3))
    return res, res.camera.intrinsics.detach().numpy(), res.std_intrinsics.numpy()


def bench_sim(a) -> None:
    import yaml

    from ekalibr_torch.sim._blinking import blinking_from_dict, simulate_blinking

    d = yaml.safe_load(Path(a.sim).read_text())
    if a.views:
        d["views"] = int(a.views)
    sc = blinking_from_dict(d)
    tic = time.perf_counter()
    res = simulate_blinking(sc, a.seed)
    print(f"simulated {sc.views} views, {len(res.events)} events ({time.perf_counter() - tic:.1f} s)")
    tic = time.perf_counter()
    det, diag = extract_blinking_views(res.events, sc.board, BlinkingConfig())
    print(f"front end ({time.perf_counter() - tic:.1f} s): {diag.messages[-1]}")
    r, k, s = calibrate(det, a.model)
    truth = res.camera.intrinsics.detach().numpy()
    err = k - truth
    print(f"fx fy cx cy = {np.round(k, 3).tolist()} +- {np.round(s, 3).tolist()}; truth {truth.tolist()}; "
          f"errors f {np.round(100 * err[:2] / truth[:2], 3).tolist()} %, c {np.round(err[2:], 3).tolist()} px; "
          f"RMS {r.rms_px:.3f} px")
    print(json.dumps({"views_found": int(len(det)), "views_total": sc.views, "rms_px": round(r.rms_px, 4),
                      "fx_err_pct": round(100 * err[0] / truth[0], 4), "fy_err_pct": round(100 * err[1] / truth[1], 4),
                      "cx_err_px": round(float(err[2]), 3), "cy_err_px": round(float(err[3]), 3),
                      **{f"{n}_std": round(float(v), 3) for n, v in zip(("fx", "fy", "cx", "cy"), s)}}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[1].parent / "shared" / "data"
                                          / "dvs128-blinking-checkerboard"))
    ap.add_argument("--model", default="pinhole-radtan", choices=["pinhole-radtan", "pinhole-equi"])
    ap.add_argument("--sim", default=None, help="a kind: blinking scenario YAML (configs/sim/blinking.yaml)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--views", type=int, default=None, help="--sim: number of views (default: the scenario's)")
    ap.add_argument("--square-aspect", type=float, default=1.0,
                    help="width / height of one board square (e.g. 1.0667: the 10 x 6 board full screen on 16:9)")
    a = ap.parse_args()
    if a.sim:
        return bench_sim(a)
    files = sorted(Path(a.data).glob("*.aedat"), key=lambda p: (len(p.stem), p.stem))
    if not files:
        sys.exit(f"bench_blinking: no .aedat files in {a.data}")
    dets, n_found, n_complete = [], 0, 0
    tic = time.perf_counter()
    for f in files:
        ev = next(iter(read_aedat2(f).events.values()))
        det, diag = extract_blinking_views(ev, BOARD, BlinkingConfig())
        n_found += int(len(det) > 0)
        n_complete += int(det.complete.any())
        dets.append(det)
        print(f"{f.name}: {len(ev)} events, {diag.messages[-1]}; views: {diag.found}", flush=True)
    t_front = time.perf_counter() - tic
    det = merge(dets)
    if a.square_aspect != 1.0:  # the board's squares are wider than tall (board x axis = the monitor's horizontal)
        pts = det.board_points * np.array([a.square_aspect, 1.0, 1.0])
        det = GridDetections(det.t_ns, det.pixels, det.valid, pts, det.width, det.height, det.name, det.complete)
    res, k, s = calibrate(det, a.model)
    dist = res.camera.distortion.detach().numpy()
    print(f"front end: {t_front:.1f} s for {len(files)} files; {len(det)} views "
          f"({int(det.complete.sum())} complete, {int((~det.complete).sum())} partial chessboard sub-grids)")
    print(f"intrinsics ({a.model}, {res.diagnostics.get('covariance')} std): fx fy cx cy = {np.round(k, 2).tolist()} "
          f"+- {np.round(s, 2).tolist()} px; dist {np.round(dist, 4).tolist()}; RMS {res.rms_px:.3f} px over "
          f"{int(res.used.sum())} views; invalid projections {res.diagnostics.get('num_invalid_projections')}")
    # repeatability: two disjoint halves, each with half of the complete views (the OpenCV init needs them)
    idx_c, idx_p = np.nonzero(det.complete)[0], np.nonzero(~det.complete)[0]
    half_a = np.sort(np.r_[idx_c[0::2], idx_p[0::2]])
    half_b = np.sort(np.r_[idx_c[1::2], idx_p[1::2]])
    z = float("nan")
    try:
        _, ka, sa = calibrate(det.select(half_a), a.model)
        _, kb, sb = calibrate(det.select(half_b), a.model)
        z = float((ka[0] - kb[0]) / np.hypot(sa[0], sb[0]))
        print(f"halves ({len(half_a)} / {len(half_b)} views): fx {ka[0]:.2f} +- {sa[0]:.2f} vs {kb[0]:.2f} +- "
              f"{sb[0]:.2f} px -> z = {z:.2f}")
    except Exception as exc:  # a half may be too small to calibrate: say so, keep the full result
        print(f"halves: not calibratable ({type(exc).__name__}: {exc})")
    aspect, rms_a, rms_1 = square_aspect_check(det)
    print(f"square aspect check (OpenCV, fx = fy): least RMS {rms_a:.4f} px with the squares {aspect:.4f} x as wide as "
          f"tall, {rms_1:.4f} px with square squares; fx / fy of the free fit = {k[0] / k[1]:.4f} (a 10 x 6-square "
          f"board shown full screen on a 16:9 monitor has squares (16 / 9) / (10 / 6) = 1.0667 x as wide as tall)")
    print(json.dumps({"views_found": n_found, "views_total": len(files), "complete": n_complete,
                      "views": len(det), "rms_px": round(res.rms_px, 4),
                      **{n: round(float(v), 3) for n, v in zip(("fx", "fy", "cx", "cy"), k)},
                      **{f"{n}_std": round(float(v), 3) for n, v in zip(("fx", "fy", "cx", "cy"), s)},
                      "halves_fx_z": round(z, 3), "fx_over_fy": round(float(k[0] / k[1]), 4),
                      "square_aspect_fit": round(aspect, 4), "rms_px_fx_eq_fy_fitted_aspect": round(rms_a, 4),
                      "rms_px_fx_eq_fy_square": round(rms_1, 4)}))


if __name__ == "__main__":
    main()
