#!/usr/bin/env python
"""Benchmark: camera-IMU calibration from accumulated event frames (``stages.frontend.mode=accumulate``) side by
side with eKalibr's circle-grid front end on the same simulated recording (issue 15, deliverable 3).

The recording is configs/sim/event_frame.yaml (DAVIS346-like event camera, 4 x 11 asymmetric circle grid, one
IMU) without its frame camera, simulated once (``--duration`` seconds, ``--seed``); the pipeline then runs
front end -> intrinsics (estimated) -> init -> batch three times on it:

* ``circles``: the circle-grid front end on raw events (the default);
* ``accumulate``: gyro-compensated event frames (R_c_i and the intrinsics guess from an uncompensated first
  pass) fed to OpenCV's circle-grid detector;
* ``accumulate_no_comp``: the same frames without motion compensation.

With ``--chessboard`` the same trajectory is simulated with a 7 x 6-corner chessboard (60 mm squares), which
the circle front end cannot extract, and the accumulate mode runs on it (``accumulate_chessboard``); with
``--aprilgrid`` with a Kalibr AprilGrid (4 x 3 tags of 13 cm, 36h11, 2-bit border: ``accumulate_aprilgrid``),
plus the AprilGrid detector on rendered frames of the same camera against the projected corners
(``aprilgrid_frames``: tags per frame, corner error median / RMS in px).

Prints the errors of the event camera against the simulator truth and ends with one JSON line
    {"circles": {rot_err_deg, p_err_mm, dt_err_ms, fx_err_pct, cx_err_px, views, frontend_s}, "accumulate": {...},
     "accumulate_no_comp": {...}[, "accumulate_chessboard": {...}][, "accumulate_aprilgrid": {...},
     "aprilgrid_frames": {...}], "duration_s", "seed"}

``accumulate_true_intrinsics`` (``--variants``) runs ``accumulate`` with the simulator's intrinsics fixed
(``data.intrinsics=truth``): the front end's camera-IMU accuracy apart from the intrinsics it gives.

Usage: python scripts/bench_accumulate.py [--duration 10] [--seed 0] [--chessboard] [--aprilgrid] [--window-ms 15]
                                         [--variants circles,accumulate,...]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
CAMERA = "cam_left"


#: the other boards on the same trajectory: a 7 x 6-corner chessboard, and a Kalibr AprilGrid whose bits are
#: ~4 px at the 1 m viewing distance (13 cm tags: Kalibr's 88 mm tags give 2.6 px bits on a 346 x 260 sensor)
BOARDS = {"chessboard": {"type": "chessboard", "cols": 7, "rows": 6, "spacing": 0.06},
          "aprilgrid": {"type": "aprilgrid", "cols": 4, "rows": 3, "spacing": 0.13, "tag_spacing": 0.3}}


#: the AprilGrid's bits are only ~4 px wide: thin ridges (less blur, a higher threshold, no closing) keep the
#: bit regions between them, and small regions are kept; views of 2 tags, a looser neighbour check (a tag's
#: corners are 0.25 px off, the detector's error at this size) and 40 frames/s: the views the init needs
#: (docs/recording.md, section 4; measured with the true warp guesses on 10 s: 24 views with the defaults'
#: min_tags 4 and 1 px, 55 with these at 20 Hz, 108 at 40 Hz)
APRILGRID_OVERRIDES = [f"++stages.frontend.accumulate.{k}={v}" for k, v in
                       (("edge_sigma_px", 0.4), ("edge_threshold", 0.15), ("close_px", 0), ("min_region_px", 2),
                        ("min_tags", 2), ("max_point_residual_px", 2.0), ("rate_hz", 40.0))]


def _scenario_dict(duration: float, board: str | None = None) -> dict:
    d = yaml.safe_load((ROOT / "configs" / "sim" / "event_frame.yaml").read_text())
    d["cameras"] = [c for c in d["cameras"] if c.get("kind") == "event"]
    d["duration_s"] = float(duration)
    if board:
        d["board"] = dict(BOARDS[board])
        d["name"] += "_" + board
    return d


def _scenario_file(tmp: Path, duration: float, board: str | None = None) -> Path:
    p = tmp / (f"accumulate_{board}.yaml" if board else "accumulate.yaml")
    p.write_text(yaml.safe_dump(_scenario_dict(duration, board), sort_keys=False))
    return p


def _known_intrinsics(duration: float) -> list[str]:
    """Overrides giving the event camera's true intrinsics to the pipeline and to the accumulate front end's warp
    (R_c_i and the time offset of the warp still come from its uncompensated first pass)."""
    cam = [c for c in _scenario_dict(duration)["cameras"] if c["name"] == CAMERA][0]
    k = [cam["fx"], cam["fy"], cam["cx"], cam["cy"]]
    return ["data.intrinsics=truth", f"++stages.frontend.accumulate.intrinsics=[{','.join(map(str, k))}]",
            f"++stages.frontend.accumulate.dist=[{','.join(map(str, cam['dist']))}]"]


def frame_corner_errors(duration: float, seed: int, n: int = 20) -> dict:
    """The AprilGrid detector on rendered frames of the event camera (same rig, trajectory and board) against
    the projected corners: the detector's own error on this sensor, apart from the event frames."""
    import numpy as np

    import ekalibr_torch.sim as sim
    from ekalibr_torch.frames import detect_points
    from ekalibr_torch.sim._aprilgrid_texture import board_points_w
    from ekalibr_torch.sim._geometry import project_np, to_camera

    sc = sim.scenario_from_dict(_scenario_dict(duration, "aprilgrid"))
    _, cams, _ = sim.prepare(sc, seed)
    cam = cams[CAMERA]
    errs, tags = [], []
    for t in float(sc.start_s) + np.linspace(0.05, 0.95, n) * float(sc.duration_s):
        img = cam.render(np.array([t]))[0].numpy().reshape(cam.H, cam.W)
        got = detect_points(np.clip(255 * img, 0, 255).astype(np.uint8), sc.board, min_tags=1)
        if got is None:
            tags.append(0)
            continue
        R, p = cam.pose(np.array([t]))
        uv = project_np(cam.model, to_camera(R, p, board_points_w(sc.board)))[0][0]
        errs.append(np.linalg.norm(got[0][got[1]] - uv[got[1]], axis=1))
        tags.append(int(got[1].sum()) // 4)
    e = np.concatenate(errs) if errs else np.zeros(0)
    res = {"frames": n, "tags_per_frame": round(float(np.mean(tags)), 2), "tags_total": sc.board.cols * sc.board.rows,
           "corner_err_median_px": round(float(np.median(e)), 4) if e.size else None,
           "corner_err_rms_px": round(float(np.sqrt(np.mean(e ** 2))), 4) if e.size else None}
    print(f"aprilgrid on rendered frames of {CAMERA}: {res}", flush=True)
    return res


def _memoise_simulation() -> None:
    """One simulation per (scenario, seed): the variants run on the same recording."""
    import ekalibr_torch.sim as sim

    original, memo = sim.simulate, {}

    def simulate(scenario, seed=0, **kw):
        key = (repr(sim.scenario_to_dict(scenario)), int(seed), repr(sorted(kw.items())))
        if key not in memo:
            tic = time.perf_counter()
            kw.setdefault("workers", 2)
            memo[key] = original(scenario, seed=seed, **kw)
            print(f"simulated {scenario.name} in {time.perf_counter() - tic:.1f} s", flush=True)
        return memo[key]

    sim.simulate = simulate


def _run(scenario: Path, args, overrides: list[str], label: str) -> dict:
    from hydra import compose, initialize_config_dir

    from ekalibr_torch.pipeline.runner import run_pipeline

    ov = ["data=sim", f"data.scenario={scenario}", "data.detections=events", "data.intrinsics=estimate",
          f"data.duration_s={args.duration}", f"seed={args.seed}", "output.plots=false", "output.rerun=false",
          *overrides]
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=ov)
    out = Path(tempfile.mkdtemp(prefix=f"bench_accumulate_{label}_"))
    tic = time.perf_counter()
    try:
        summary = run_pipeline(cfg, out)
    except Exception as exc:  # a front end that finds too few views: say so in the JSON line
        print(f"{label}: failed ({type(exc).__name__}: {exc})", flush=True)
        return {"error": f"{type(exc).__name__}: {exc}"[:300]}
    err = summary.get("errors", {})
    e = i = err.get(CAMERA, {})
    fe = yaml.safe_load((out / "stages" / "frontend" / "summary.yaml").read_text()).get(CAMERA, {})
    views = fe.get("views", fe.get("complete"))
    res = {"rot_err_deg": _r(e.get("rot_deg"), 5), "p_err_mm": _r(e.get("p_mm"), 4), "dt_err_ms": _r(e.get("dt_ms"), 5),
           "fx_err_pct": _r(i.get("f_pct"), 4), "cx_err_px": _r(i.get("c_px"), 4), "views": views,
           "frontend_s": _r(summary.get("timings", {}).get("frontend_s"), 1), "total_s": round(time.perf_counter() - tic, 1)}
    if fe.get("compensation"):
        res["compensation"] = fe["compensation"]
    print(f"{label}: {res}; front end: {fe.get('messages')}", flush=True)
    return res


def _r(v, n):
    return None if v is None else round(float(v), n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--window-ms", type=float, default=None, help="stages.frontend.accumulate.window_ms")
    ap.add_argument("--chessboard", action="store_true", help="also: accumulate on a chessboard recording")
    ap.add_argument("--aprilgrid", action="store_true",
                    help="also: accumulate on a Kalibr AprilGrid recording, and the AprilGrid detector on rendered frames")
    ap.add_argument("--variants", default=None,
                    help="comma-separated subset of circles, accumulate, accumulate_no_comp, "
                         "accumulate_true_intrinsics, accumulate_chessboard, accumulate_aprilgrid")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    _memoise_simulation()
    tmp = Path(tempfile.mkdtemp(prefix="bench_accumulate_"))
    acc = ["stages.frontend.mode=accumulate"] + ([f"++stages.frontend.accumulate.window_ms={args.window_ms}"]
                                                 if args.window_ms else [])
    sc = _scenario_file(tmp, args.duration, False)
    variants = {"circles": (sc, []), "accumulate": (sc, acc),
                "accumulate_no_comp": (sc, acc + ["++stages.frontend.accumulate.compensation=none"]),
                # the front end's camera-IMU accuracy apart from its intrinsics (the simulator's true ones)
                "accumulate_true_intrinsics": (sc, acc + ["data.intrinsics=truth"]),
                "accumulate_chessboard": (_scenario_file(tmp, args.duration, "chessboard"), acc),
                # the intrinsics known (a blinking-board run): the intrinsics stage needs complete views, which a
                # partly seen AprilGrid rarely gives
                "accumulate_aprilgrid": (_scenario_file(tmp, args.duration, "aprilgrid"),
                                         acc + APRILGRID_OVERRIDES + _known_intrinsics(args.duration))}
    chosen = args.variants.split(",") if args.variants else \
        ["circles", "accumulate", "accumulate_no_comp"] + (["accumulate_chessboard"] if args.chessboard else []) + \
        (["accumulate_aprilgrid"] if args.aprilgrid else [])
    unknown = sorted(set(chosen) - set(variants))
    if unknown:
        raise SystemExit(f"bench_accumulate: unknown --variants {unknown}; choose from {sorted(variants)}")
    out = {v: _run(*variants[v][:1], args, variants[v][1], v) for v in chosen}
    if args.aprilgrid or "accumulate_aprilgrid" in chosen:
        out["aprilgrid_frames"] = frame_corner_errors(args.duration, args.seed)
    out.update(duration_s=args.duration, seed=args.seed)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
