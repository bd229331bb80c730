"""The textured scene at infinity (scene "texture", ekalibr_torch.sim._texture)."""
import numpy as np
import pytest
import torch

from ekalibr_torch.errors import ConfigError
from ekalibr_torch.sim import prepare, scenario_from_dict, scenario_to_dict, simulate, texture_scenario
from ekalibr_torch.sim._simulate import _rng
from ekalibr_torch.sim._texture import SphereTexture, texture_render_steps


def _small(duration_s=0.25):
    return texture_scenario(duration_s=duration_s, width=64, height=48, fx=55.0)


@pytest.fixture(scope="module")
def small_result():
    return simulate(_small(), seed=5)


@pytest.mark.slow
def test_texture_events_are_deterministic_and_board_free(small_result):
    res = small_result
    ev = res.rig.events["cam0"]
    assert len(ev) > 5000
    assert np.all(np.diff(ev.t_ns) >= 0)
    assert ev.t_ns[0] >= res.truth.t_begin_ns and ev.t_ns[-1] <= res.truth.t_end_ns
    assert res.rig.detections == {} and res.truth.detections == {}
    assert "imu0" in res.rig.imus
    again = simulate(_small(), seed=5)
    ev2 = again.rig.events["cam0"]
    for a in ("t_ns", "x", "y", "polarity"):
        assert np.array_equal(getattr(ev, a), getattr(ev2, a))


def test_texture_events_follow_log_intensity_levels():
    """Consecutive same-polarity events of a pixel are one threshold apart in rendered log intensity.

    Soft edges (sharpness 6): the level-crossing times are interpolated linearly between render steps, which
    is exact to < 0.01 in log intensity only where the intensity is smooth on the scale of one step.
    """
    sc = _small()
    sc.texture.sharpness = 6.0
    res = simulate(sc, seed=5)
    sc = res.scenario
    (_, _), cams, _ = prepare(sc, 5)
    cam = cams["cam0"]
    tex = SphereTexture(sc.texture, _rng(5, "texture"))
    ev = res.rig.events["cam0"]
    xy, ok = cam.rays
    d_c = torch.cat([xy, torch.ones_like(xy[:, :1])], 1)
    pix = ev.y.astype(np.int64) * cam.W + ev.x
    vals, cnt = np.unique(pix, return_counts=True)
    thr = sc.cameras[0].events.threshold_pos
    checked = 0
    for p in vals[np.argsort(-cnt)][:5]:
        sel = np.nonzero(pix == p)[0][:10]
        R, _ = cam.pose(ev.t_ns[sel] * 1e-9)
        L = torch.log(tex.intensity(torch.as_tensor(R, dtype=torch.float32) @ d_c[p]) + 1e-3).numpy()
        pol = ev.polarity[sel]
        same = (pol[1:] == pol[:-1]) & pol[1:]
        steps = np.diff(L)[same]
        if steps.size >= 2:  # one pixel has one C+: all its positive steps are equal, near the mean threshold
            assert np.ptp(steps) < 0.01 and abs(steps.mean() - thr) < 0.15
            checked += 1
    assert checked >= 2


def test_render_steps_bound_the_image_motion():
    sc = _small()
    (_, _), cams, _ = prepare(sc, 0)
    cam = cams["cam0"]
    t = texture_render_steps(cam, 0.5, 0.6, 0.3, 2e-3)
    R, _ = cam.pose(t)
    xy, ok = cam.rays
    d = torch.cat([xy, torch.ones_like(xy[:, :1])], 1)[ok].double()
    d = d[:: max(1, d.shape[0] // 500)]
    # image motion of the scene at infinity between steps: project the step k ray of each pixel at step k+1
    p = torch.einsum("kji,kjl,pl->kpi", torch.as_tensor(R[1:]), torch.as_tensor(R[:-1]), d)
    uv, good = cam.model.project(p)
    uv0, _ = cam.model.project(d)
    motion = (uv - uv0[None]).norm(dim=-1)[good]
    assert float(motion.max()) <= 0.9 * 0.3 + 1e-6


def test_texture_config_round_trip_and_validation():
    sc = _small()
    d = scenario_to_dict(sc)
    assert d["scene"] == "texture" and d["texture"]["sharpness"] == sc.texture.sharpness
    back = scenario_from_dict(d)
    assert back.scene == "texture" and back.texture == sc.texture
    bad = scenario_to_dict(sc)
    bad["scene"] = "forest"
    with pytest.raises(ConfigError, match="scene"):
        simulate(scenario_from_dict(bad), render=False)
    bad = scenario_to_dict(sc)
    bad["texture"]["low"] = 0.9
    with pytest.raises(ConfigError, match="texture.low"):
        simulate(scenario_from_dict(bad), render=False)
    bad = scenario_to_dict(sc)
    bad["texture"]["colour"] = 1
    with pytest.raises(ConfigError, match="colour"):
        scenario_from_dict(bad)
    bad = scenario_to_dict(sc)
    bad["cameras"][0]["kind"] = "frame"
    with pytest.raises(ConfigError, match="event cameras only"):
        simulate(scenario_from_dict(bad), render=False)
