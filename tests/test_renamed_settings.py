"""Renamed settings and record fields keep their former names working, with a DeprecationWarning that names
the new one, and refuse both names at once (ekalibr_torch._deprecated)."""
import dataclasses

import numpy as np
import pytest

from ekalibr_torch.align import InitConfig
from ekalibr_torch.data.result import Extrinsic
from ekalibr_torch.errors import ConfigError


@pytest.mark.parametrize("old,new,value", [("estimate_time_offsets", "optimize_time_offsets", False),
                                           ("time_padding_s", "time_offset_padding_s", 0.25),
                                           ("pnp_min_points", "min_pnp_points", 11),
                                           ("handeye_min_pairs", "min_handeye_pairs", 20)])
def test_init_config_former_names(old, new, value):
    with pytest.warns(DeprecationWarning, match=rf"InitConfig: '{old}' is deprecated, use '{new}'"):
        cfg = InitConfig(**{old: value})
    assert getattr(cfg, new) == value and cfg == InitConfig(**{new: value})
    assert getattr(InitConfig(), new) != value  # (the value really came through the former name)
    with pytest.warns(DeprecationWarning, match=new):
        assert getattr(cfg, old) == value
    assert getattr(dataclasses.replace(cfg, knot_dt_s=0.1), new) == value
    with pytest.raises(ConfigError, match=rf"both '{old}' \(deprecated\) and '{new}'"):
        InitConfig(**{old: value, new: value})
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(cfg, old, value)  # frozen stays frozen under either name


def test_extrinsic_former_names():
    R = np.diag([1.0, -1.0, -1.0])
    with pytest.warns(DeprecationWarning, match="'dt_s_to_br' is deprecated, use 'dt_sensor_to_br'"):
        e = Extrinsic(R_br_sensor=R, p_br_sensor=[0.1, 0.2, 0.3], dt_s_to_br=0.004)
    assert e.dt_sensor_to_br == 0.004
    with pytest.warns(DeprecationWarning, match="p_br_sensor"):
        np.testing.assert_array_equal(e.p_br_s, [0.1, 0.2, 0.3])
    with pytest.warns(DeprecationWarning, match="R_br_sensor"):
        e.R_br_s = np.eye(3)
    np.testing.assert_array_equal(e.R_br_sensor, np.eye(3))
    with pytest.warns(DeprecationWarning, match="T_br_sensor"):
        np.testing.assert_array_equal(e.T_br_s(), e.T_br_sensor())
