#!/usr/bin/env python
"""Real-data benchmark: EuRoC imu_april (AprilGrid detections of cam0 + ADIS16448 at 200 Hz, 72 s) calibrated
with the pipeline's settings (`data=euroc_april`), against the published Kalibr T_BS of cam0; then, with
--halves, the same calibration on each half of the recording (37 s windows) for the repeatability.

Usage: python scripts/bench_euroc.py [--data ../shared/data/euroc-imu-april] [--halves] [--docs] [OVERRIDE ...]
  OVERRIDE: Hydra overrides, e.g. stages.batch.knot_dt_s=0.05 (eKalibr's fixed spacing).
Ends with one JSON line: seconds (load + init + batch of the whole recording), batch_seconds, batch_share
(batch / seconds), batch_cpu_seconds (process CPU time of the batch: compare these on a shared machine), rot_err_deg, p_err_mm, dt_ms, dt_std_ms, p_std_mm, rot_std_deg, knot_dt_s,
noise_factors, covariance (method), unobservable; with --halves also p_half_diff_mm, dt_half_ms,
halves_within_3sigma (every per-axis |z| <= 3, z = (first - second) / sqrt(s_first^2 + s_second^2) with the
reported std devs), z_rot, z_p, z_dt, z_hessian_max (the largest |z| with the inverse-Hessian std devs) and
the halves' std devs. --docs rewrites the EuRoC block of docs/accuracy.md with them.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def _published(data: Path):
    """R_imu_cam0, p_imu_cam0 [m] from cam0_sensor.yaml's T_BS (EuRoC's Kalibr answer)."""
    from ekalibr_torch.io.text import _sensor_yaml

    T = np.asarray(_sensor_yaml(data / "cam0_sensor.yaml")["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
    return T[:3, :3], T[:3, 3]


def _calibrate(data: Path, overrides: list):
    from hydra import compose, initialize_config_dir

    from ekalibr_torch.calib import camera_imu
    from ekalibr_torch.pipeline.data_sources import load_data

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["data=euroc_april", f"data.path={data}", *overrides])
    loaded = load_data(cfg.data, 0)
    ccfg = camera_imu.CameraImuConfig.from_mapping(cfg.stages)
    sigma = cfg.stages.batch.get("camera_sigma_px")
    if sigma is not None:
        ccfg.camera_sigma_px = float(sigma)
    init = camera_imu.initialize(loaded.rig, loaded.cameras, ccfg)
    t0, c0 = time.perf_counter(), time.process_time()
    out = camera_imu.batch_optimize(loaded.rig, loaded.cameras, init, ccfg)
    TIMES["batch_seconds"] = time.perf_counter() - t0
    TIMES["batch_cpu_seconds"] = time.process_time() - c0
    out.result.extras = out.extras  # the solution, for --bandwidths
    return out.result


TIMES: dict = {}  # of the last _calibrate: batch wall and CPU seconds (time.process_time, all threads)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "euroc-imu-april")
    ap.add_argument("--halves", action="store_true", help="also calibrate each half and report the differences")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bandwidths", default="", help="with --halves: comma-separated Bartlett widths [s] to "
                    "recompute the halves' z-scores with (e.g. 0.5,1,2,4)")
    ap.add_argument("--docs", type=Path, nargs="?", const=ROOT / "docs" / "accuracy.md", default=None,
                    help="rewrite the EuRoC block of docs/accuracy.md (or the given file) with the figures")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if not args.data.is_dir():
        raise SystemExit(f"bench_euroc: {args.data} not found (the EuRoC imu_april detections folder)")
    from ekalibr_torch.lie import so3_log

    R_pub, p_pub = _published(args.data)
    t0 = time.perf_counter()
    res = _calibrate(args.data, args.overrides)
    sec = time.perf_counter() - t0
    e = res.extrinsics["cam0"]
    rot = float(so3_log(torch.as_tensor(e.R_br_sensor).T @ torch.as_tensor(R_pub)).norm()) * 180 / np.pi
    dp = (np.asarray(e.p_br_sensor) - p_pub) * 1e3
    ks = (res.diagnostics.get("knot_spacing") or {}).get("knot_dt_s")
    print(f"T_cam0_imu vs published: rotation {rot:.4f} deg, translation {np.linalg.norm(dp):.3f} mm {dp.round(2)}, "
          f"dt {e.dt_sensor_to_br * 1e3:+.4f} +- {e.std_dt_ms:.4f} ms, knots {ks} s, {sec:.1f} s")
    print(f"batch {TIMES['batch_seconds']:.1f} s of {sec:.1f} s (CPU {TIMES['batch_cpu_seconds']:.1f} s)")
    out = {"seconds": round(sec, 1), "batch_seconds": round(TIMES["batch_seconds"], 1),
           "batch_share": round(TIMES["batch_seconds"] / sec, 3), "batch_cpu_seconds": round(TIMES["batch_cpu_seconds"], 1),
           "rot_err_deg": round(rot, 4), "p_err_mm": round(float(np.linalg.norm(dp)), 3),
           "dt_ms": round(e.dt_sensor_to_br * 1e3, 4), "dt_std_ms": None if e.std_dt_ms is None else round(e.std_dt_ms, 4),
           "p_std_mm": None if e.std_p_mm is None else np.round(e.std_p_mm, 3).tolist(), "knot_dt_s": ks,
           "noise_factors": res.diagnostics.get("noise_scale")}
    out["rot_std_deg"] = None if e.std_rot_deg is None else np.round(e.std_rot_deg, 4).tolist()
    out["covariance"] = (res.diagnostics.get("covariance") or {}).get("method")
    out["unobservable"] = [v["parameter"] for v in res.diagnostics.get("unobservable", [])]
    if args.halves:
        ra = _calibrate(args.data, [*args.overrides, "data.duration_s=37"])
        rb = _calibrate(args.data, [*args.overrides, "data.begin_s=35"])
        a, b = ra.extrinsics["cam0"], rb.extrinsics["cam0"]
        diff = (np.asarray(a.p_br_sensor) - np.asarray(b.p_br_sensor)) * 1e3
        print(f"halves: p first - second {diff.round(2)} mm (|.| {np.linalg.norm(diff):.2f}), dt "
              f"{a.dt_sensor_to_br * 1e3:+.4f} / {b.dt_sensor_to_br * 1e3:+.4f} ms")
        out["p_half_diff_mm"] = diff.round(3).tolist()
        out["dt_half_ms"] = [round(a.dt_sensor_to_br * 1e3, 4), round(b.dt_sensor_to_br * 1e3, 4)]
        z = half_z_scores(ra, rb, "cam0")
        zh = half_z_scores(ra, rb, "cam0", hessian=True)
        for k, v in z.items():
            print(f"halves z-scores ({k}): reported {np.round(v, 2)}, inverse-Hessian {np.round(zh[k], 2)}")
        out["halves_within_3sigma"] = bool(all(np.all(np.abs(v) <= 3.0) for v in z.values()))
        out["z_rot"], out["z_p"], out["z_dt"] = (np.round(z[k], 2).tolist() for k in ("rot", "p", "dt"))
        out["z_hessian_max"] = round(float(max(np.max(np.abs(v)) for v in zh.values())), 2)
        out["half_p_std_mm"] = [np.round(a.std_p_mm, 3).tolist(), np.round(b.std_p_mm, 3).tolist()]
        out["half_dt_std_ms"] = [round(a.std_dt_ms, 4), round(b.std_dt_ms, 4)]
        out["half_rot_std_deg"] = [np.round(a.std_rot_deg, 4).tolist(), np.round(b.std_rot_deg, 4).tolist()]
        if args.bandwidths:
            out["z_max_by_bandwidth_s"] = bandwidth_sweep(ra, rb, [float(x) for x in args.bandwidths.split(",")])
    print(json.dumps(out))
    if args.docs is not None:
        update_docs(args.docs, out, " ".join(args.overrides))


def bandwidth_sweep(ra, rb, bandwidths: list) -> dict:
    """{bandwidth [s]: largest per-axis |z| of the halves} with the HAC std devs recomputed at each Bartlett width."""
    from ekalibr_torch.optim import batch_covariance

    out = {}
    for bw in bandwidths:
        std = []
        for r in (ra, rb):
            cov = batch_covariance(r.extras["solution"], "hac", 0.1, bw).reported
            by = {v.name: v for v in cov.variables}
            std.append({"rot": cov.stddev(by["R_br_cj cam0"]).numpy() * 180 / np.pi,
                        "p": cov.stddev(by["p_br_cj cam0"]).numpy() * 1e3,
                        "dt": cov.stddev(by["dt_cj_to_br cam0"]).numpy() * 1e3})
        z = half_z_scores(ra, rb, "cam0")
        zr = {k: z[k] * np.sqrt(np.asarray(ra.extrinsics["cam0"].__dict__[f]) ** 2 + np.asarray(
            rb.extrinsics["cam0"].__dict__[f]) ** 2) / np.sqrt(std[0][k] ** 2 + std[1][k] ** 2)
            for k, f in (("rot", "std_rot_deg"), ("p", "std_p_mm"), ("dt", "std_dt_ms"))}
        out[str(bw)] = round(float(max(np.max(np.abs(v)) for v in zr.values())), 2)
        print(f"Bartlett width {bw} s: largest |z| {out[str(bw)]}")
    return out


def _hessian_std(res, key: str, std):
    """The inverse-Hessian std of a block from the reported one and the covariance diagnostics' ratio."""
    ratio = ((res.diagnostics.get("covariance") or {}).get("std_ratio_to_hessian") or {}).get(key)
    return np.asarray(std) if ratio is None else np.asarray(std) / np.asarray(ratio)


def half_z_scores(ra, rb, cam: str, hessian: bool = False) -> dict:
    """Per-axis z = (first - second) / sqrt(std_first^2 + std_second^2): rotation (tangent of R_br_cj), lever
    arm and time offset; ``hessian``: with the plain inverse-Hessian std devs instead of the reported ones."""
    from ekalibr_torch.lie import so3_log

    a, b = ra.extrinsics[cam], rb.extrinsics[cam]
    names = {"rot": f"R_br_cj {cam}", "p": f"p_br_cj {cam}", "dt": f"dt_cj_to_br {cam}"}
    std = {}
    for r, e in (("a", a), ("b", b)):
        res = ra if r == "a" else rb
        s = {"rot": e.std_rot_deg, "p": e.std_p_mm, "dt": np.array([e.std_dt_ms])}
        std[r] = {k: (_hessian_std(res, names[k], v) if hessian else np.asarray(v)) for k, v in s.items()}
    d_rot = so3_log(torch.as_tensor(a.R_br_sensor.T @ b.R_br_sensor)).numpy() * 180 / np.pi
    d = {"rot": d_rot, "p": (a.p_br_sensor - b.p_br_sensor) * 1e3, "dt": np.array([(a.dt_sensor_to_br - b.dt_sensor_to_br) * 1e3])}
    return {k: d[k] / np.sqrt(std["a"][k] ** 2 + std["b"][k] ** 2) for k in d}


def update_docs(path: Path, out: dict, overrides: str) -> None:
    """Rewrite the block between the bench_euroc markers of ``path`` (docs/accuracy.md) with this run's figures."""
    begin, end = "<!-- bench_euroc:begin -->", "<!-- bench_euroc:end -->"
    text = path.read_text()
    if begin not in text or end not in text:
        raise SystemExit(f"bench_euroc: {path} has no {begin} ... {end} block to update")
    f = lambda v: "-" if v is None else ", ".join(f"{x:g}" for x in np.atleast_1d(v))  # noqa: E731
    rows = ["| run | rotation vs published | translation vs published | dt ± 1 sigma | p 1 sigma | rotation 1 sigma |",
            "|---|---|---|---|---|---|",
            f"| full 72 s{(' (' + overrides + ')') if overrides else ''} | {out['rot_err_deg']} deg | "
            f"{out['p_err_mm']} mm | {out['dt_ms']:+g} ± {out['dt_std_ms']} ms | ({f(out['p_std_mm'])}) mm | "
            f"({f(out['rot_std_deg'])}) deg |"]
    if "z_p" in out:
        rows += ["", "| halves (first 37 s − from 35 s) | per axis | z (reported sigma) | within 3 sigma |",
                 "|---|---|---|---|",
                 f"| lever arm | ({f(out['p_half_diff_mm'])}) mm | ({f(out['z_p'])}) | |",
                 f"| rotation | | ({f(out['z_rot'])}) | |",
                 f"| time offset | {out['dt_half_ms'][0]:+g} vs {out['dt_half_ms'][1]:+g} ms | ({f(out['z_dt'])}) | "
                 f"{'yes' if out['halves_within_3sigma'] else 'NO'} |",
                 "", f"Half std devs: lever arm ({f(out['half_p_std_mm'][0])}) / ({f(out['half_p_std_mm'][1])}) mm, "
                 f"rotation ({f(out['half_rot_std_deg'][0])}) / ({f(out['half_rot_std_deg'][1])}) deg, time offset "
                 f"{out['half_dt_std_ms'][0]} / {out['half_dt_std_ms'][1]} ms. With the plain inverse-Hessian std devs "
                 f"the largest |z| is {out['z_hessian_max']}."]
    rows += ["", "JSON line: `" + json.dumps(out) + "`"]
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    path.write_text(head + begin + "\n" + "\n".join(rows) + "\n" + end + tail)
    print(f"bench_euroc: updated {path}")


if __name__ == "__main__":
    main()
