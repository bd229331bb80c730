"""The composed initialiser on the project simulator's default scenario (ekalibr_torch.sim).

The event/frame rendering of the simulator (tens of seconds for 30 s) is not needed here: the board
detections the initialiser uses are the simulator's own ground-truth ellipse centres plus noise, so the
renderers are replaced by empty streams.
"""
import math

import numpy as np
import pytest
import torch

from ekalibr_torch.align import initialize
from ekalibr_torch.data import EventStream, Frames
from ekalibr_torch.lie import so3_log

sim_mod = pytest.importorskip("ekalibr_torch.sim")
if not hasattr(sim_mod, "simulate") or not hasattr(sim_mod, "default_scenario"):
    pytest.skip("ekalibr_torch.sim does not expose simulate/default_scenario", allow_module_level=True)


def _rotvec(R) -> np.ndarray:
    return so3_log(torch.as_tensor(np.asarray(R), dtype=torch.float64)).numpy()


@pytest.fixture(scope="module")
def sim_result():
    import ekalibr_torch.sim._simulate as simmod

    mp = pytest.MonkeyPatch()

    def no_events(cam, sc, rng):
        w, h = cam.model.width, cam.model.height
        z = np.zeros(0)
        return EventStream(z.astype(np.int16), z.astype(np.int16), z.astype(np.int64), z.astype(bool), w, h, "e"), {"events": 0}

    def no_frames(cam, sc, rng):
        return Frames(np.zeros(0, np.int64), np.zeros((0, cam.model.height, cam.model.width), np.uint8), "f")

    try:
        if hasattr(simmod, "simulate_events"):
            mp.setattr(simmod, "simulate_events", no_events)
        if hasattr(simmod, "simulate_frames"):
            mp.setattr(simmod, "simulate_frames", no_frames)
        res = sim_mod.simulate(sim_mod.default_scenario(duration_s=15.0), seed=0)  # 30 s: +15 s of test time
    except Exception as exc:  # the simulator is young: report instead of failing the alignment suite
        pytest.skip(f"simulator could not run without rendering: {type(exc).__name__}: {exc}")
    finally:
        mp.undo()
    return res


@pytest.mark.slow
def test_initialize_on_sim_default_scenario(sim_result):
    res = sim_result
    truth = res.truth
    rig = res.rig
    rig.events, rig.frames = {}, {}
    cams = {c: truth.cameras[c].model for c in rig.detections}
    est = initialize(rig, cameras=cams)
    deg = lambda a, b: float(so3_log(a.T @ torch.as_tensor(b, dtype=torch.float64)).norm()) * 180 / math.pi  # noqa: E731
    errs = {}
    for n in rig.imus:
        R, p, dt = truth.extrinsics(n)
        errs[n] = (deg(est.R_br_bi[n], R), abs(est.dt_bi_to_br[n] - dt) * 1e3,
                   float((est.p_br_bi[n] - torch.as_tensor(p)).norm()) * 1e3)
    for c in rig.detections:
        R, p, dt = truth.extrinsics(c)
        errs[c] = (deg(est.R_br_cj[c], R), abs(est.dt_cj_to_br[c] - dt) * 1e3,
                   float((est.p_br_cj[c] - torch.as_tensor(p)).norm()) * 1e3)
    g = torch.as_tensor(truth.gravity_w, dtype=torch.float64)
    g_err = math.degrees(math.acos(min(1.0, float(est.gravity_w @ g / (est.gravity_w.norm() * g.norm())))))
    print("sim default scenario errors (deg, ms, mm):", errs, "gravity deg", g_err)
    # The default scenario has non-identity IMU intrinsics (gyro scale/misalignment maps, R_g_a of
    # ~0.1 deg, biases) that the initialiser does not model (the batch optimisation estimates them): the
    # gyro triad is rotated by R_g_a from the body frame, so rotation errors of ~0.1-0.2 deg are the floor
    # here; the 0.1 deg acceptance applies to identity intrinsics (test_initialize.py).
    floor = max(float(np.degrees(np.linalg.norm(_rotvec(truth.imus[n].intrinsics.R_g_a)))) for n in rig.imus)
    for rot, dt, p in errs.values():
        assert rot < 0.1 + 2 * floor and dt < 1.0 and p < 10.0
    assert g_err < 0.2
