"""Fuzz the `ekalibr-torch` app with corrupted inputs of every kind for N seconds.

    python scripts/fuzz_inputs.py --seconds 300 [--seed 0] [--keep DIR]

Inputs (small simulated ones, written once): a data=detections folder (detections CSV, board_points.csv,
sensor.yaml, IMU CSV), a ROS1 bag (raw events + IMU), an npz recording, a resume_from run directory, and the
config itself. First every clean input is run once and must succeed (otherwise a broken set-up would make every
corrupted case "fail correctly"). Then, until the time is up, one random corruption of one input per case
(truncation mid-row, garbage rows, random bytes, NaN / shuffled / huge / wrong-unit IMU rows, a wrongly scaled
board, broken sensor.yaml values, truncated binary files, damaged resume files, typo'd keys, wrong types and
ranges), each run in its own subprocess with a 60 s timeout. Every corruption is one the app must refuse, so:

    raw_tracebacks: a Python traceback on stdout/stderr, or exit code 3 (an untyped internal error), or any
                    exit code other than 0/2;
    hangs:          the 60 s timeout;
    silent_wrong:   exit code 0 on a corrupted input.

Prints one line per case and ends with one JSON line
{"cases": .., "raw_tracebacks": 0, "hangs": 0, "silent_wrong": 0, ...}; exits 1 when any count is non-zero.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import string
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 60
BAG_TOPICS = "data.topics={/dvs: DVS_EVENT, /imu0: SENSOR_IMU}"


# ------------------------------------------------------------------------------------------ clean inputs
def make_inputs(base: Path) -> dict:
    sys.path.insert(0, str(ROOT))
    from ekalibr_torch.data.result import CalibrationResult, CameraCalibration, Extrinsic, ImuCalibration
    from ekalibr_torch.data import ImuSamples, RigData
    from ekalibr_torch.events._synthetic import generate_sequence
    from ekalibr_torch.io import write_npz, write_rosbag1
    from ekalibr_torch.io.calib_files import write_ekalibr_param
    from ekalibr_torch.testing.inputs import simulated_rig, write_detections_folder

    det = write_detections_folder(base / "clean_detections")
    # ROS1 bag: 0.3 s of board events and a 200 Hz IMU (the front end runs on it)
    ev = generate_sequence(duration_s=0.3, seed=2, name="/dvs").events
    t = np.arange(ev.t_ns[0] - 5_000_000, ev.t_ns[-1] + 5_000_000, 5_000_000, dtype=np.int64)
    rng = np.random.default_rng(0)
    imu = ImuSamples(t, rng.normal(0, 0.05, (t.size, 3)), rng.normal(0, 0.05, (t.size, 3)) + [0, 0, 9.81], "/imu0")
    bag = base / "clean.bag"
    write_rosbag1(RigData(imus={"/imu0": imu}, events={ev.name: ev}), bag)
    # npz recording with recorded detections (cam_left) and the reference IMU
    rig, _ = simulated_rig()
    npz = base / "clean.npz"
    write_npz(RigData(imus={"imu_left": rig.imus["imu_left"]}, detections={"cam_left": rig.detections["cam_left"]}),
              npz)
    # resume_from: a previous run's init stage (parameters + rotation spline)
    prev = base / "prev_run"
    ex = {n: Extrinsic(np.eye(3), np.zeros(3), 0.0) for n in ("imu0", "cam0")}
    write_ekalibr_param(CalibrationResult("imu0", ex, imus={"imu0": ImuCalibration()}, cameras={
        "cam0": CameraCalibration(346, 260, np.array([300.0, 300, 173, 130]), np.zeros(5), "pinhole-radtan")},
        gravity_w=np.array([0, 0, -9.81])), prev / "stages" / "init" / "ekalibr_param.yaml")
    np.savez(prev / "stages" / "init" / "so3_spline.npz", q_wxyz=np.tile([1.0, 0, 0, 0], (90, 1)), t0_ns=0,
             dt_ns=50_000_000, order=4)
    return {"detections": det, "bag": bag, "npz": npz, "prev": prev,
            "cam_yaml": det.path / "cam0_sensor.yaml"}


def detections_args(folder: Path) -> list:
    return ["data=detections", f"data.path={folder}", "data.cameras=[cam0]", "data.imus=[imu0]",
            "data.reference_imu=imu0", "data.intrinsics=file", "output.rerun=false", "output.plots=false",
            "stages.run=[init]"]


def bag_args(path: Path) -> list:
    return ["data=recording", f"data.path={path}", BAG_TOPICS, "stages.run=[frontend]", "output.rerun=false"]


def npz_args(path: Path, cam_yaml: Path) -> list:
    return ["data=recording", f"data.path={path}", "data.use_recorded_detections=true", "data.intrinsics=file",
            f"data.intrinsics_files={{cam_left: '{cam_yaml}'}}", "stages.run=[init]", "output.rerun=false",
            "output.plots=false"]


# ------------------------------------------------------------------------------------------ corruptions
def _cut_mid_row(data: bytes, rng: random.Random) -> bytes:
    """Cut a text file inside a row, right after a delimiter, so the last row lacks a field."""
    lines = data.split(b"\n")
    k = rng.randrange(2, max(3, len(lines) - 1))
    fields = lines[k].split(b",")
    if len(fields) < 2:
        return b"\n".join(lines[:k]) + b"\n" + lines[k][: max(1, len(lines[k]) // 2)] + b",x"
    j = rng.randrange(1, len(fields))
    return b"\n".join(lines[:k]) + b"\n" + b",".join(fields[:j]) + b","


def _garbage_row(data: bytes, rng: random.Random) -> bytes:
    lines = data.split(b"\n")
    k = rng.randrange(1, len(lines))
    junk = "".join(rng.choice(string.ascii_letters + string.punctuation + " ") for _ in range(rng.randrange(3, 40)))
    junk = junk.replace("#", "x")  # '#' would make it a comment
    return b"\n".join(lines[:k] + [junk.encode()] + lines[k:])


def _random_block(data: bytes, rng: random.Random) -> bytes:
    """Random bytes over 1-10 % of the file, starting somewhere in its first 80 %."""
    n = len(data)
    a = rng.randrange(0, int(0.8 * n))
    m = max(16, int(rng.uniform(0.01, 0.1) * n))
    junk = bytes(rng.randrange(256) for _ in range(m))
    if b"," not in data[:200] or rng.random() < 0.5:
        return data[:a] + junk + data[a + m:]
    return data[:a] + junk.replace(b",", b";") + b"\xff\xfe" + data[a + m:]


def _ros1_layout(data: bytes) -> tuple[int, int]:
    """(end of the bag header's fields, index_pos) of a ROS1 bag: the header record after '#ROSBAG V2.0\\n'."""
    import struct

    n = struct.unpack("<I", data[13:17])[0]
    h, i, fields = data[17:17 + n], 0, {}
    while i < len(h):
        m = struct.unpack("<I", h[i:i + 4])[0]
        k, _, v = h[i + 4:i + 4 + m].partition(b"=")
        fields[k] = v
        i += 4 + m
    return 17 + n, struct.unpack("<Q", fields[b"index_pos"])[0]


def _yaml_edit(text: str, rng: random.Random) -> str:
    edits = [("intrinsics: [", "intrinsics: [-"), ("resolution: [346, 260]", "resolution: [0, 260]"),
             ("resolution: [346, 260]", "resolution: [-346, 260]"), ("intrinsics: [", "intrinsics: [nan, "),
             ("intrinsics:", "intrinsic:"), ("distortion_coefficients: [", "distortion_coefficients: [abc, "),
             ("resolution: [346, 260]", "resolution: [346]"), ("intrinsics: [", "intrinsics: [0, ")]
    a, b = rng.choice(edits)
    return text.replace(a, b, 1)


def _typo(key: str, rng: random.Random) -> str:
    head, _, last = key.rpartition(".")
    i = rng.randrange(len(last))
    op = rng.choice("dit")
    if op == "d" and len(last) > 2:
        last = last[:i] + last[i + 1:]
    elif op == "i":
        last = last[:i] + rng.choice(string.ascii_lowercase) + last[i:]
    else:
        last = last[:i] + rng.choice(string.ascii_lowercase) + last[i + 1:]
    return f"{head}.{last}" if head else last


def config_case(rng: random.Random, inputs: dict) -> tuple[str, list] | None:
    sys.path.insert(0, str(ROOT))
    from ekalibr_torch.pipeline.validate_config import _paths, config_schema

    schema = config_schema("detections")
    valid = _paths(schema)
    leaves = {}
    for p in valid:
        node = schema
        for part in p.split("."):
            node = node[part]
        if not isinstance(node, dict):
            leaves[p] = node
    base = detections_args(inputs["detections"].path)
    kind = rng.choice(["typo", "typo_plus", "type", "range", "choice"])
    if kind in ("typo", "typo_plus"):
        key = rng.choice(sorted(k for k in leaves if not k.startswith("stages.run")))
        bad = _typo(key, rng)
        if bad in valid or bad.split(".")[-1] == "":
            return None
        return f"config:{kind}:{bad}", base + [f"{'+' if kind == 'typo_plus' else ''}{bad}=1"]
    if kind == "type":
        nums = sorted(k for k, v in leaves.items() if isinstance(v, (int, float)) and not isinstance(v, bool))
        bools = sorted(k for k, v in leaves.items() if isinstance(v, bool))
        key = rng.choice(nums + bools)
        val = rng.choice(["abc", "'1,2'", "[1,2]", "{a: 1}"]) if key in nums else rng.choice(["maybe", "2", "abc"])
        return f"config:type:{key}", base + [f"{key}={val}"]
    if kind == "range":
        key, val = rng.choice([("data.duration_s", "-5"), ("data.begin_s", "-1"), ("data.begin_s", "1e9"),
                               ("stages.batch.max_iterations", "0"), ("stages.batch.max_iterations", "2.5"),
                               ("stages.batch.stages", "0"), ("stages.batch.knot_dt_s", "-0.05"),
                               ("stages.batch.knot_dt_s", "0"), ("stages.batch.knot_dt_s", "2"),
                               ("stages.batch.huber_px", "0"), ("data.gyro_noise_density", "-1"),
                               ("data.accel_noise_density", "0"), ("stages.batch.imu_rate_hz", "0"),
                               ("data.max_drop_fraction", "-0.1"), ("seed", "1.5"),
                               ("stages.batch.noise_reestimation_rounds", "-1"), ("data.duration_s", "nan")])
        return f"config:range:{key}={val}", base + [f"{key}={val}"]
    key, val = rng.choice([("dtype", "float17"), ("dtype", "int8"), ("device", "tpu"), ("data.intrinsics", "guess"),
                           ("stages.run", "[init,bogus]"), ("data.imu_units", "SENSOR_IMU_KG"),
                           ("data.source", "camera"), ("stages", "nosuch"), ("data", "nosuch"),
                           ("resume_from", "/nonexistent/run"), ("data.path", "/nonexistent/folder"),
                           ("output.viz", "rerunn")])
    return f"config:choice:{key}={val}", base + [f"{key}={val}"]


def make_case(rng: random.Random, inputs: dict, work: Path) -> tuple[str, list] | None:
    """One corrupted input in ``work`` (a new folder) and the app arguments that use it."""
    from ekalibr_torch.testing.inputs import write_detections_folder

    kind = rng.choice(["csv", "csv", "imu", "board", "yaml", "bag", "npz", "resume", "config", "config", "window"])
    clean = inputs["detections"].path
    if kind == "csv":
        folder = work / "rig"
        shutil.copytree(clean, folder)
        name = rng.choice(["imu0.csv", "cam0_detections.csv", "board_points.csv"])
        p = folder / name
        data = p.read_bytes()
        how = rng.choice(["cut", "garbage", "bytes", "empty", "header_only", "dir"])
        if how == "cut":
            p.write_bytes(_cut_mid_row(data, rng))
        elif how == "garbage":
            p.write_bytes(_garbage_row(data, rng))
        elif how == "bytes":
            p.write_bytes(_random_block(data, rng))
        elif how == "empty":
            p.write_bytes(b"")
        elif how == "header_only":
            p.write_bytes(data.split(b"\n")[0] + b"\n")
        else:
            p.unlink()
            p.mkdir()
        return f"csv:{name}:{how}", detections_args(folder)
    if kind == "imu":
        how = rng.choice(["g", "deg", "g_deg", "huge", "nan", "shuffle", "dup_stamps", "inf", "zero_accel"])
        n_frac = rng.uniform(0.1, 0.5)

        def rows(t, w, a):
            r = np.random.default_rng(rng.randrange(1 << 30))
            idx = r.choice(len(t), int(n_frac * len(t)), replace=False)
            t, w, a = t.copy(), w.copy(), a.copy()
            if how == "huge":
                a[idx] = 1e30
            elif how == "nan":
                w[idx, r.integers(0, 3)] = np.nan
            elif how == "inf":
                a[idx, r.integers(0, 3)] = np.inf
            elif how == "shuffle":
                t[np.sort(idx)] = t[idx]
            elif how == "dup_stamps":
                t[idx[idx > 0]] = t[idx[idx > 0] - 1]
            elif how == "zero_accel":
                a[:] = 0.0
            return t, w, a
        kw = {"g": dict(accel_factor=1 / 9.81), "deg": dict(gyro_factor=180 / np.pi),
              "g_deg": dict(accel_factor=1 / 9.81, gyro_factor=180 / np.pi)}.get(how, dict(imu_rows=rows))
        f = write_detections_folder(work / "rig", **kw)
        return f"imu:{how}", detections_args(f.path)
    if kind == "board":
        # (not -1: negating a planar board's points is a 180 deg rotation of the board, a valid board)
        s = rng.choice([rng.uniform(3, 20), 1 / rng.uniform(3, 20), 0.0])
        f = write_detections_folder(work / "rig", board_scale=s)
        return f"board:scale={s:.3g}", detections_args(f.path)
    if kind == "yaml":
        folder = work / "rig"
        shutil.copytree(clean, folder)
        y = folder / "cam0_sensor.yaml"
        if rng.random() < 0.2:
            y.write_bytes(_random_block(y.read_bytes(), rng))
            how = "bytes"
        else:
            text = y.read_text()
            new = _yaml_edit(text, rng)
            how = "edit"
            if new == text:
                return None
            y.write_text(new)
        return f"sensor_yaml:{how}", detections_args(folder)
    if kind == "bag":
        p = work / "rig.bag"
        data = inputs["bag"].read_bytes()
        how = rng.choice(["truncate", "bytes", "header"])
        if how == "truncate":
            p.write_bytes(data[: int(rng.uniform(0.05, 0.95) * len(data))])
        elif how == "bytes":
            # random bytes in the bag's structure: the bag header's fields or the index (connection and chunk-info
            # records). Bytes inside message payloads are left alone: they decode to valid-looking event / IMU
            # values that no reader can tell from real ones.
            head_end, index_pos = _ros1_layout(data)
            a = rng.choice([rng.randrange(17, head_end - 8), rng.randrange(index_pos, len(data) - 16)])
            p.write_bytes(data[:a] + bytes(rng.randrange(256) for _ in range(16)) + data[a + 16:])
        else:
            p.write_bytes(b"#ROSBAG V2.0\n" + bytes(rng.randrange(256) for _ in range(rng.randrange(10, 4000))))
        return f"bag:{how}", bag_args(p)
    if kind == "npz":
        p = work / "rec.npz"
        data = inputs["npz"].read_bytes()
        how = rng.choice(["truncate", "bytes"])
        if how == "truncate":
            p.write_bytes(data[: int(rng.uniform(0.05, 0.98) * len(data))])
        else:
            a = rng.randrange(0, len(data) - 256)
            p.write_bytes(data[:a] + bytes(rng.randrange(256) for _ in range(256)) + data[a + 256:])
        return f"npz:{how}", npz_args(p, inputs["cam_yaml"])
    if kind == "resume":
        prev = work / "prev"
        shutil.copytree(inputs["prev"], prev)
        name = rng.choice(["so3_spline.npz", "ekalibr_param.yaml"])
        p = prev / "stages" / "init" / name
        how = rng.choice(["truncate", "bytes", "empty", "missing"])
        data = p.read_bytes()
        if how == "truncate":
            p.write_bytes(data[: int(rng.uniform(0.1, 0.9) * len(data))])
        elif how == "bytes":
            a = rng.randrange(0, max(1, len(data) - 64))
            p.write_bytes(data[:a] + bytes(rng.randrange(256) for _ in range(64)) + data[a + 64:])
        elif how == "empty":
            p.write_bytes(b"")
        else:
            p.unlink()
        args = [a for a in detections_args(clean) if not a.startswith("stages.run")]
        return f"resume:{name}:{how}", args + ["stages.run=[batch]", f"resume_from={prev}"]
    if kind == "window":
        which = rng.choice(["detections", "bag"])
        begin = rng.choice(["100", "4.5", "1e6"])
        if which == "bag":
            return f"window:bag:begin={begin}", bag_args(inputs["bag"]) + [f"data.begin_s={begin}"]
        return f"window:detections:begin={begin}", detections_args(clean) + [f"data.begin_s={begin}"]
    return config_case(rng, inputs)


# ------------------------------------------------------------------------------------------ running
def run_app(args: list, run_dir: Path, cwd: Path) -> tuple[str, int | None, str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    cmd = [sys.executable, "-m", "ekalibr_torch.pipeline.app", f"hydra.run.dir={run_dir}", *args]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S, env=env, cwd=cwd)
    except subprocess.TimeoutExpired:
        return "hang", None, f"no answer in {TIMEOUT_S} s"
    text = proc.stdout + proc.stderr
    err = proc.stderr.strip().splitlines()
    first = next((l for l in err if l.startswith("ekalibr-torch:")), err[-1] if err else "")
    if "Traceback (most recent call last)" in text or proc.returncode not in (0, 2):
        return "raw_traceback", proc.returncode, first or text[-300:]
    if proc.returncode == 0:
        return "success", 0, (proc.stdout.strip().splitlines() or [""])[-1]
    return "typed_error", 2, first


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="fuzzing time budget (after the clean runs)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", default=None, help="keep the inputs and run directories in this (new) folder")
    a = ap.parse_args(argv)
    base = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="ekalibr_fuzz_"))
    base.mkdir(parents=True, exist_ok=True)
    rng = random.Random(a.seed)
    t0 = time.perf_counter()
    inputs = make_inputs(base / "inputs")
    # the clean inputs must succeed, or every "refusal" below would prove nothing
    clean = {"detections": detections_args(inputs["detections"].path), "bag": bag_args(inputs["bag"]),
             "npz": npz_args(inputs["npz"], inputs["cam_yaml"])}
    for name, args in clean.items():
        verdict, rc, line = run_app(args, base / "runs" / f"clean_{name}", base)
        print(f"clean {name:10s} -> {verdict} (rc {rc}) {line}", flush=True)
        if verdict != "success":
            print(json.dumps({"error": f"the clean {name} input does not run: {line}"}))
            return 2
    counts = {"cases": 0, "raw_tracebacks": 0, "hangs": 0, "silent_wrong": 0, "typed_errors": 0}
    kinds: dict = {}
    t_fuzz = time.perf_counter()
    i = 0
    while time.perf_counter() - t_fuzz < a.seconds:
        i += 1
        work = base / "cases" / f"{i:04d}"
        work.mkdir(parents=True)
        case = make_case(rng, inputs, work)
        if case is None:
            shutil.rmtree(work)
            continue
        name, args = case
        verdict, rc, line = run_app(args, work / "run", base)
        counts["cases"] += 1
        key = {"raw_traceback": "raw_tracebacks", "hang": "hangs", "success": "silent_wrong",
               "typed_error": "typed_errors"}[verdict]
        counts[key] += 1
        kinds[name.split(":")[0]] = kinds.get(name.split(":")[0], 0) + 1
        flag = "" if verdict == "typed_error" else "   <-- " + verdict.upper()
        print(f"{i:4d} {name:48s} rc {rc}: {line[:150]}{flag}", flush=True)
        if verdict == "typed_error" and not a.keep:
            shutil.rmtree(work, ignore_errors=True)
    counts["kinds"] = kinds
    counts["seconds"] = round(time.perf_counter() - t0, 1)
    if not a.keep:
        shutil.rmtree(base / "inputs", ignore_errors=True)
    print(json.dumps(counts))
    return 1 if counts["raw_tracebacks"] or counts["hangs"] or counts["silent_wrong"] else 0


if __name__ == "__main__":
    sys.exit(main())
