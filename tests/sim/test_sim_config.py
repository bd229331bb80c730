"""Scenario description: the default rig, YAML configs, and refusal of impossible configurations."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from ekalibr_torch.data.board import BoardType
from ekalibr_torch.errors import ConfigError
from ekalibr_torch.sim import (CameraSpec, ImuSpec, Scenario, default_scenario, load_scenario, prepare,
                               scenario_from_dict, scenario_to_dict, simulate)

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "sim"


def test_default_scenario_is_a_davis346_stereo_rig():
    sc = default_scenario()
    assert sc.duration_s == 30.0
    assert [c.kind for c in sc.cameras] == ["event", "event"]
    for c in sc.cameras:
        assert (c.width, c.height, c.model) == (346, 260, "pinhole_radtan")
        assert 280 < c.fx < 320 and 280 < c.fy < 320
        assert 1e-3 <= abs(c.dt_cj_to_br) <= 0.05
        assert np.abs(c.p_br_cj).max() > 0 and abs(c.q_br_cj_wxyz[0]) < 1
    assert len(sc.imus) == 2
    for m in sc.imus:
        assert m.rate_hz == 200.0 and m.accel_noise_density == 1.86e-3 and m.gyro_noise_density == 1.87e-4
    other = sc.imus[1]
    assert np.abs(other.p_br_bi).max() > 0 and 1e-3 <= abs(other.dt_bi_to_br) <= 0.05
    b = sc.board
    assert (b.type, b.cols, b.rows, b.spacing, b.radius_rate) == (BoardType.ASYMMETRIC_GRID, 4, 11, 0.05, 2.5)
    assert b.radius == pytest.approx(0.02)


def test_yaml_configs_mirror_the_dataclasses():
    assert scenario_to_dict(load_scenario(CONFIGS / "default.yaml")) == scenario_to_dict(default_scenario())
    import yaml

    from ekalibr_torch.sim._blinking import BlinkingScenario, blinking_from_dict

    for path in sorted(CONFIGS.glob("*.yaml")):
        if (yaml.safe_load(path.read_text()) or {}).get("kind") == "blinking":  # sim._blinking's own layout
            assert isinstance(blinking_from_dict(yaml.safe_load(path.read_text())), BlinkingScenario)
            continue
        sc = load_scenario(path)
        assert isinstance(sc, Scenario)
        assert scenario_to_dict(scenario_from_dict(scenario_to_dict(sc))) == scenario_to_dict(sc)


def _with(sc: Scenario, **changes) -> Scenario:
    return dataclasses.replace(sc, **changes)


def _imu(**kw):
    return ImuSpec(**{"name": "imu", **kw})


def _cam(**kw):
    return CameraSpec(**{"name": "cam", "width": 64, "height": 48, "fx": 60.0, "fy": 60.0, "cx": 31.5,
                         "cy": 23.5, **kw})


@pytest.mark.parametrize("make, field", [
    (lambda: Scenario(imus=[_imu(rate_hz=-200.0)]), "imus[0].rate_hz"),
    (lambda: Scenario(imus=[_imu(gyro_noise_density=-1e-4)]), "imus[0].gyro_noise_density"),
    (lambda: Scenario(imus=[_imu(accel_random_walk=-1.0)]), "imus[0].accel_random_walk"),
    (lambda: Scenario(imus=[_imu(), _imu(p_br_bi=(0.1, 0, 0))]), "imus[1].name"),
    (lambda: Scenario(imus=[_imu()], cameras=[_cam(name="imu")]), "cameras[0].name"),
    (lambda: Scenario(imus=[_imu(p_br_bi=(0.1, 0, 0))]), "imus[0]"),
    (lambda: Scenario(imus=[_imu()], cameras=[_cam(kind="thermal")]), "cameras[0].kind"),
    (lambda: Scenario(imus=[_imu()], cameras=[_cam(dist=(0.1, 0.2))]), "cameras[0].dist"),
    (lambda: Scenario(imus=[_imu()], cameras=[_cam(dt_cj_to_br=2.0)]), "cameras[0].dt_cj_to_br"),
    (lambda: Scenario(imus=[_imu()], duration_s=-1.0), "duration_s"),
    (lambda: Scenario(imus=[_imu()], reference_imu="nope"), "reference_imu"),
    (lambda: Scenario(), "imus/cameras"),
])
def test_impossible_configurations_raise_config_error_naming_the_field(make, field):
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]")):
        simulate(make(), seed=0)


def test_bad_nested_values_are_refused():
    d = scenario_to_dict(default_scenario(1.0))
    d["board"]["type"] = "hexagon"
    with pytest.raises(ConfigError, match="board.type"):
        scenario_from_dict(d)
    d = scenario_to_dict(default_scenario(1.0))
    d["cameras"][0]["events"]["threshold_pos"] = -0.1
    with pytest.raises(ConfigError, match=r"cameras\[0\].events.threshold_pos"):
        simulate(scenario_from_dict(d))
    d = scenario_to_dict(default_scenario(1.0))
    d["trajectory"]["mode"] = "teleport"
    with pytest.raises(ConfigError, match="trajectory.mode"):
        simulate(scenario_from_dict(d))
    d = scenario_to_dict(default_scenario(1.0))
    d["cameras"][1]["frames"]["rate_hz"] = 0.0
    d["cameras"][1]["kind"] = "frame"
    with pytest.raises(ConfigError, match=r"cameras\[1\].frames.rate_hz"):
        simulate(scenario_from_dict(d))
    with pytest.raises(ConfigError, match="cameras\\[0\\].colour"):
        scenario_from_dict({"cameras": [{"name": "c", "colour": 1}]})


def test_board_never_visible_fails_before_simulating():
    sc = default_scenario(1.0)
    # the second camera looks backwards (180 deg about the body y axis)
    sc.cameras[1].q_br_cj_wxyz = (0.0, 0.0, 1.0, 0.0)
    with pytest.raises(ConfigError, match=r"cameras\[1\].*never visible"):
        prepare(sc, seed=0)
