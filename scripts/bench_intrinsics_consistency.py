#!/usr/bin/env python
"""Are the intrinsics' reported standard deviations honest? Simulate the default rig over several seeds, run
the event front end on each event camera, calibrate its intrinsics and compare the errors with the reported
1-sigma: z = (estimate - truth) / std for fx, fy, cx, cy, k1, k2, p1, p2, k3.

Per seed and camera it prints the errors and z-scores, then the summary: the fraction of |z| <= 3 (an honest
Gaussian std gives 0.997), RMS(z) per parameter (an honest std gives ~1; for 8 seeds x 2 cameras = 16 samples
the 95 % range of RMS(z) is about 0.65-1.3), the worst fx error [%], cx error [px] and the largest
distortion-only pixel difference against the truth (the truth's rays re-projected with the true intrinsics and
the estimated distortion, over the 10x10 px cells of the image that hold a detection, as
tests/calib/test_intrinsics.py). The same z-scores are printed for the white-noise std
(``diagnostics["std_white"]``, the std before the correlated-noise correction) for comparison, and a summary
of the front-end centre errors against the true ellipse centres (RMS, mean, correlation within a grid and
between consecutive grids), which is what the std has to describe.

Usage: python scripts/bench_intrinsics_consistency.py [--seeds 8] [--first-seed 0] [--duration 30]
                                                        [--workers 1] [--cache DIR] [--decompose]
                                                        [--circle-correction]
``--decompose`` also calibrates the same grids from the true imaged-ellipse centres (no front-end error) and
from the true projected circle centres (no detection error) and prints their z: what is left is bias.
``--circle-correction`` calibrates with ``IntrinsicsConfig(circle_radius_m=board radius)``.
``--cache DIR`` keeps, per seed, the front-end detections and the truth (not the events: ~1 GB per seed), so a
rerun only recalibrates. One simulated 30 s seed costs ~130 s CPU, the front end ~30 s per camera.
Ends with ONE JSON line: fraction_within_3sigma, z_rms_max, seeds, cameras, fx_err_pct_max, cx_err_px_max,
dist_diff_px_max (plus the per-parameter z RMS and the white-noise values).
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np
import torch

PARAMS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


# ------------------------------------------------------------------------------------------- simulate + cache
def _hermite(truth_t, truth_px, truth_vel, truth_valid, t_ns):
    """True centres (N, P, 2) and validity at t_ns by cubic Hermite interpolation of the 50 Hz truth."""
    tt = truth_t
    t_ns = np.asarray(t_ns, dtype=np.int64)
    j = np.clip(np.searchsorted(tt, t_ns, side="right") - 1, 0, len(tt) - 2)
    h = ((tt[j + 1] - tt[j]) * 1e-9)[:, None, None]
    s = np.clip((t_ns - tt[j]) * 1e-9 / h[:, 0, 0], 0.0, 1.0)[:, None, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    c = h00 * truth_px[j] + h10 * h * truth_vel[j] + h01 * truth_px[j + 1] + h11 * h * truth_vel[j + 1]
    return c, truth_valid[j] & truth_valid[j + 1]


def load_or_simulate(seed: int, duration: float, cache: Path | None) -> dict:
    """{"board", "cameras": {name: {"det", "intrinsics", "distortion", "width", "height", "true_px", "true_ok",
    "true_proj", "t_sim_s", "t_fe_s"}}} for one seed (from the cache when there)."""
    key = None if cache is None else cache / f"intr_{duration:g}s_seed{seed}.pkl"
    if key is not None and key.exists():
        with open(key, "rb") as f:
            return pickle.load(f)
    from ekalibr_torch.events import extract_grids
    from ekalibr_torch.sim import default_scenario, simulate

    t0 = time.perf_counter()
    res = simulate(default_scenario(duration), seed=seed)
    t_sim = time.perf_counter() - t0
    out = {"board": res.truth.board, "seed": seed, "duration": duration, "cameras": {}}
    for name in list(res.rig.events):
        ev = res.rig.events[name]
        t1 = time.perf_counter()
        det, _ = extract_grids(ev, res.truth.board)
        t_fe = time.perf_counter() - t1
        model = res.truth.cameras[name].model
        tr = res.truth.detections[name]
        true_px, true_ok = _hermite(tr.t_ns, tr.pixels, tr.center_velocity, tr.valid, det.t_ns)
        # projected circle centres: the ellipse centre + the (slowly varying) offset, linearly interpolated
        off = res.truth.projected_centers[name] - tr.pixels
        j = np.clip(np.searchsorted(tr.t_ns, det.t_ns, side="right") - 1, 0, len(tr.t_ns) - 2)
        a = np.clip((det.t_ns - tr.t_ns[j]) / (tr.t_ns[j + 1] - tr.t_ns[j]), 0.0, 1.0)[:, None, None]
        true_proj = true_px + (1 - a) * off[j] + a * off[j + 1]
        out["cameras"][name] = {
            "det": det, "intrinsics": model.intrinsics.detach().cpu().numpy().astype(np.float64),
            "distortion": model.distortion.detach().cpu().numpy().astype(np.float64),
            "width": model.width, "height": model.height, "true_px": true_px, "true_ok": true_ok,
            "true_proj": true_proj, "t_sim_s": t_sim, "t_fe_s": t_fe}
        del ev
        res.rig.events[name] = None
    del res
    if key is not None:
        cache.mkdir(parents=True, exist_ok=True)
        tmp = key.with_suffix(f".tmp{seed}")
        with open(tmp, "wb") as f:
            pickle.dump(out, f, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.rename(key)
    return out


# ----------------------------------------------------------------------------------------------- evaluation
def covered_pixels(det, cell: float = 10.0) -> torch.Tensor:
    cells = np.unique(np.floor(det.pixels[det.valid] / cell).astype(np.int64), axis=0)
    return torch.as_tensor((cells + 0.5) * cell, dtype=torch.float64)


def distortion_difference(true_cam, est_dist: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """|pixel difference| of the true rays through uv projected with the true intrinsics and the estimated
    distortion vs the true distortion (the error the distortion estimate alone makes)."""
    with torch.no_grad():
        rays = true_cam.unproject(uv)
        mixed = type(true_cam)(true_cam.width, true_cam.height, *true_cam.intrinsics.tolist(), est_dist)
        return (mixed.project(rays)[0] - uv).norm(dim=-1)


def front_end_errors(cam: dict) -> dict:
    """Centre errors of the front end vs the true ellipse centres: RMS, mean, and the correlation of the errors
    of two points of one grid and of the same point in consecutive grids (per axis, pooled)."""
    det = cam["det"]
    ok = det.valid & cam["true_ok"]
    e = np.where(ok[..., None], det.pixels - cam["true_px"], np.nan)
    flat = e[ok]
    out = {"rms_px": float(np.sqrt(np.mean(flat**2))), "mean_px": np.nanmean(e, axis=(0, 1)).round(4).tolist()}
    ec = e - np.nanmean(e, axis=(0, 1))
    # within a grid: correlation of the grid-mean error, rho = (var(mean) * P - var) / (var * (P - 1))
    n = ok.sum(1)
    gm = np.nanmean(ec, axis=1)[n >= 10]
    var = np.nanvar(ec)
    nn = n[n >= 10].mean()
    out["rho_within_grid"] = float((np.nanmean(gm**2) * nn / var - 1) / (nn - 1))
    # the same point in consecutive grids
    a, b = ec[:-1], ec[1:]
    m = ok[:-1] & ok[1:]
    out["rho_next_grid"] = float(np.nanmean((a * b)[m]) / var)
    return out


def _replace_pixels(det, pixels, ok):
    from ekalibr_torch.data import GridDetections

    valid = det.valid & ok
    return GridDetections(det.t_ns, np.where(valid[..., None], pixels, -1.0), valid, det.board_points, det.width,
                          det.height, det.name, det.complete & valid.all(1), det.center_velocity, det.span_ns)


def evaluate(seed: int, duration: float, cache: Path | None, decompose: bool = False,
             circle_correction: bool = False) -> dict:
    torch.set_num_threads(1)
    from ekalibr_torch.calib.intrinsics import IntrinsicsConfig, calibrate_intrinsics
    from ekalibr_torch.sensors.camera import PinholeRadtan

    data = load_or_simulate(seed, duration, cache)
    board = data["board"]
    cfg = IntrinsicsConfig(circle_radius_m=board.spacing / board.radius_rate if circle_correction else None)
    rows = []
    for name, cam in data["cameras"].items():
        det = cam["det"]
        t0 = time.perf_counter()
        r = calibrate_intrinsics(det, config=cfg)
        t_cal = time.perf_counter() - t0
        est = np.concatenate([r.camera.intrinsics.detach().numpy(), r.camera.distortion.detach().numpy()])
        true = np.concatenate([cam["intrinsics"], cam["distortion"]])
        std = np.concatenate([r.std_intrinsics.numpy(), r.std_distortion.numpy()])
        std_w = np.asarray(r.diagnostics.get("std_white", std), dtype=np.float64)
        err = est - true
        true_cam = PinholeRadtan(cam["width"], cam["height"], *cam["intrinsics"].tolist(), cam["distortion"],
                                 dtype=torch.float64)
        uv = covered_pixels(det)
        dd = distortion_difference(true_cam, r.camera.distortion.detach(), uv)
        gx, gy = np.meshgrid(np.arange(5.0, cam["width"], 10.0), np.arange(5.0, cam["height"], 10.0))
        dd_full = distortion_difference(true_cam, r.camera.distortion.detach(),
                                        torch.as_tensor(np.stack([gx.ravel(), gy.ravel()], 1)))
        rows.append({
            "seed": seed, "camera": name, "grids": len(det), "complete": int(det.complete.sum()),
            "used": int(r.used.sum()), "rms_px": r.rms_px, "err": err.tolist(), "std": std.tolist(),
            "std_white": std_w.tolist(), "z": (err / std).tolist(), "z_white": (err / std_w).tolist(),
            "fx_err_pct": float(abs(err[0]) / true[0] * 100), "fy_err_pct": float(abs(err[1]) / true[1] * 100),
            "cx_err_px": float(abs(err[2])), "cy_err_px": float(abs(err[3])),
            "dist_diff_px_max": float(dd.max()), "dist_diff_px_mean": float(dd.mean()),
            "dist_diff_px_max_full": float(dd_full.max()), "front_end": front_end_errors(cam),
            "t_cal_s": t_cal, "inflation": r.diagnostics.get("std_inflation"),
            "bandwidth_s": r.diagnostics.get("hac_bandwidth_s"),
        })
        if decompose:  # the same grids with exact centres: the error that is not the front end's
            for tag, px in (("ellipse", cam["true_px"]), ("proj", cam["true_proj"])):
                rr = calibrate_intrinsics(_replace_pixels(det, px, cam["true_ok"]), config=cfg)
                e2 = np.concatenate([rr.camera.intrinsics.detach().numpy(),
                                     rr.camera.distortion.detach().numpy()]) - true
                rows[-1][f"err_{tag}"] = e2.tolist()
                rows[-1][f"z_{tag}"] = (e2 / std).tolist()
    return {"seed": seed, "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds per seed (default 30)")
    ap.add_argument("--workers", type=int, default=1, help="parallel processes (one seed each)")
    ap.add_argument("--cache", type=Path, default=None, help="folder caching detections + truth per seed")
    ap.add_argument("--decompose", action="store_true",
                    help="also calibrate from the true ellipse centres and the true projected circle centres")
    ap.add_argument("--circle-correction", action="store_true",
                    help="IntrinsicsConfig.circle_radius_m = the board's circle radius (ellipse-centre correction)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    jobs = [(s, args.duration, args.cache, args.decompose, args.circle_correction)
            for s in range(args.first_seed, args.first_seed + args.seeds)]
    if args.workers > 1:
        import multiprocessing as mp
        with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
            results = pool.starmap(evaluate, jobs, chunksize=1)
    else:
        results = [evaluate(*j) for j in jobs]
    rows = [row for r in results for row in r["rows"]]

    np.set_printoptions(precision=3, suppress=True, linewidth=200)
    print(f"{'seed':>4} {'camera':>10} {'grids':>5} {'rms':>6} | " + " ".join(f"{p:>6}" for p in PARAMS)
          + " | fx%    cx px  dist px  (z = err / std)")
    for row in rows:
        print(f"{row['seed']:4d} {row['camera']:>10} {row['used']:5d} {row['rms_px']:6.3f} | "
              + " ".join(f"{z:6.2f}" for z in row["z"])
              + f" | {row['fx_err_pct']:.3f} {row['cx_err_px']:.3f} {row['dist_diff_px_max']:.3f}")
    Z = np.array([row["z"] for row in rows])
    Zw = np.array([row["z_white"] for row in rows])
    E = np.array([row["err"] for row in rows])
    S = np.array([row["std"] for row in rows])
    Sw = np.array([row["std_white"] for row in rows])
    z_rms = np.sqrt((Z**2).mean(0))
    zw_rms = np.sqrt((Zw**2).mean(0))
    print("\nper parameter     " + " ".join(f"{p:>9}" for p in PARAMS))
    print("RMS z            " + " ".join(f"{v:9.2f}" for v in z_rms))
    print("RMS z (white)    " + " ".join(f"{v:9.2f}" for v in zw_rms))
    print("mean z           " + " ".join(f"{v:9.2f}" for v in Z.mean(0)))
    print("RMS error        " + " ".join(f"{v:9.2e}" for v in np.sqrt((E**2).mean(0))))
    print("mean error       " + " ".join(f"{v:9.2e}" for v in E.mean(0)))
    print("mean std         " + " ".join(f"{v:9.2e}" for v in S.mean(0)))
    print("mean std (white) " + " ".join(f"{v:9.2e}" for v in Sw.mean(0)))
    for tag, what in (("ellipse", "true ellipse centres (no front-end error)"),
                      ("proj", "true projected circle centres (no detection error)")):
        if f"z_{tag}" in rows[0]:
            Zt = np.array([row[f"z_{tag}"] for row in rows])
            print(f"mean z, {what}: " + " ".join(f"{v:6.2f}" for v in Zt.mean(0)))
            print(f"RMS z,  {what}: " + " ".join(f"{v:6.2f}" for v in np.sqrt((Zt**2).mean(0))))
    infl = np.array([row["inflation"] for row in rows if row["inflation"] is not None])
    if infl.size:
        bws = [r["bandwidth_s"] for r in rows]
        print("std / white std, mean " + " ".join(f"{v:6.2f}" for v in infl.mean(0))
              + f"; HAC bandwidth {min(bws):.3f}-{max(bws):.3f} s")
    fe = [row["front_end"] for row in rows]
    print(f"front-end centre errors: RMS {np.mean([f['rms_px'] for f in fe]):.3f} px, mean (x, y) "
          f"{np.round(np.mean([f['mean_px'] for f in fe], 0), 4).tolist()} px, correlation within a grid "
          f"{np.mean([f['rho_within_grid'] for f in fe]):.2f}, same point in the next grid "
          f"{np.mean([f['rho_next_grid'] for f in fe]):.2f}")
    print(f"distortion-only difference: max {max(r['dist_diff_px_max'] for r in rows):.3f} px over the observed "
          f"area, {max(r['dist_diff_px_max_full'] for r in rows):.3f} px over the whole image (corners "
          f"extrapolated)")
    frac = float((np.abs(Z) <= 3).mean())
    out = {
        "fraction_within_3sigma": round(frac, 4), "z_rms_max": round(float(z_rms.max()), 3),
        "seeds": args.seeds, "cameras": len(rows) // max(args.seeds, 1),
        "fx_err_pct_max": round(max(max(r["fx_err_pct"], r["fy_err_pct"]) for r in rows), 4),
        "cx_err_px_max": round(max(max(r["cx_err_px"], r["cy_err_px"]) for r in rows), 4),
        "dist_diff_px_max": round(max(r["dist_diff_px_max"] for r in rows), 4),
        "z_rms": {p: round(float(v), 3) for p, v in zip(PARAMS, z_rms)},
        "fraction_within_3sigma_white": round(float((np.abs(Zw) <= 3).mean()), 4),
        "z_rms_white": {p: round(float(v), 3) for p, v in zip(PARAMS, zw_rms)},
        "circle_correction": args.circle_correction, "duration_s": args.duration,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(out))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
