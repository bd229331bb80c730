"""Config mistakes are refused before anything runs or is written, naming the key, what was given and what is
expected (issue 17: typos with + were ignored, data.duration_s=-5 used the whole recording, abc / float17 gave
tracebacks). Checked through the app's preflight, which composes the config exactly as Hydra will."""
import pytest

from ekalibr_torch.errors import ConfigError
from ekalibr_torch.pipeline.preflight import preflight


def _refused(tmp_path, *args):
    with pytest.raises(ConfigError) as e:
        preflight([f"hydra.run.dir={tmp_path / 'run'}", *args])
    assert not (tmp_path / "run").exists()  # nothing written
    return str(e.value)


@pytest.mark.parametrize("arg,nearest", [("+data.durationn_s=3", "data.duration_s"),
                                         ("data.durationn_s=3", "data.duration_s"),
                                         ("+stages.batch.max_iter=1", "stages.batch.max_iterations"),
                                         ("+stages.frontend.decay=0.01", "decay_s"),
                                         ("+seeed=1", "seed")])
def test_unknown_keys_name_the_nearest_valid_key(tmp_path, arg, nearest):
    msg = _refused(tmp_path, arg)
    assert "unknown key" in msg and f"did you mean '{nearest}" in msg or f"did you mean 'stages.frontend.{nearest}" in msg


@pytest.mark.slow
@pytest.mark.parametrize("args,pattern", [
    (["data.duration_s=abc"], r"data\.duration_s: expected a number.*got 'abc'"),
    (["stages.batch.max_iterations=abc"], r"stages\.batch\.max_iterations: expected an integer.*'abc'"),
    (["stages.batch.max_iterations=0"], r"max_iterations: expected an integer >= 1"),
    (["dtype=float17"], r"dtype: expected one of \['float64'\], got 'float17'"),
    (["dtype=float32"], r"dtype: expected one of \['float64'\], got 'float32'"),
    (["data.duration_s=-5"], r"data\.duration_s: expected a number > 0, got -5"),
    (["data=recording", "data.path=.", "data.duration_s=-5"], r"data\.duration_s: expected a number >= 0"),
    (["data=recording", "data.path=.", "data.begin_s=-1"], r"data\.begin_s: expected a number >= 0"),
    (["stages.batch.knot_dt_s=0"], r"knot_dt_s: expected a number > 0 or 'auto'"),
    (["stages.batch.knot_dt_s=fast"], r"knot_dt_s: expected a number > 0 or 'auto', got 'fast'"),
    (["output.plots=maybe"], r"output\.plots: expected true or false"),
    (["data=nosuch"], r"data=nosuch: no such option; expected one of \[.*'sim'"),
    (["data.duration_s=[1"], r"command line: "),
    (["stages.run=[bogus]"], r"stages\.run: unknown stage"),
    (["resume_from=/nonexistent/run"], r"resume_from: /nonexistent/run is not a directory"),
    (["data=detections", "data.path=/nonexistent"], r"data\.path: /nonexistent is not a folder"),
    (["data.scenario=no_such_scenario.yaml"], r"data\.scenario: 'no_such_scenario\.yaml' is not a file"),
    (["data=detections", "data.path=.", "data.imu_units=SENSOR_IMU_KG"], r"data\.imu_units: expected one of"),
])
def test_bad_values_are_refused_up_front(tmp_path, args, pattern):
    import re

    msg = _refused(tmp_path, *args)
    assert re.search(pattern, msg), msg


def test_relative_scenario_resolves_from_another_directory(tmp_path, monkeypatch):
    """A configs/sim/ scenario given by name or by its checkout-relative path works from any directory."""
    from ekalibr_torch.pipeline.validate_config import CONFIG_DIR, resolve_scenario

    monkeypatch.chdir(tmp_path)
    want = str(CONFIG_DIR / "sim" / "degenerate_pure_rotation.yaml")
    assert resolve_scenario("degenerate_pure_rotation") == want
    assert resolve_scenario("configs/sim/degenerate_pure_rotation.yaml") == want
    args = preflight([f"hydra.run.dir={tmp_path / 'ok'}", "data.scenario=degenerate_pure_rotation"])
    assert any(a.startswith("hydra.run.dir=") for a in args)


@pytest.mark.slow
def test_valid_configs_pass(tmp_path):
    """The shipped configs and ordinary overrides are not refused (no false alarms)."""
    for args in (["seed=3", "stages=init_only"], ["data.detections=truth", "+stages.frontend.decay_s=0.02"],
                 ["data=recording", "data.path=.", "data.topics={/a: DVS_EVENT}", "data.imu_noise={x: [1, 2]}"],
                 ["data=euroc_april", "data.path=.", "data.begin_s=10", "data.duration_s=20"]):
        out = preflight([f"hydra.run.dir={tmp_path / 'ok'}", *args])
        # passed on to Hydra untouched, the (free, not yet existing) run folder last
        assert out == [*args, f"hydra.run.dir='{tmp_path / 'ok'}'"] and not (tmp_path / "ok").exists()
