"""AEDAT4: the aedat package (the default decoder) and our numpy decoder give the same RigData on the real files;
a broken file still gets our typed error with its byte offset."""
from __future__ import annotations

import numpy as np
import pytest
from ekio_helpers import assert_rig_equal

from ekalibr_torch.errors import DataFormatError
from ekalibr_torch.io import read_aedat4

pytest.importorskip("aedat")
FILES = ("davis346-aestream/davis.aedat4", "davis346-faery/davis346.aedat4", "dvxplorer-tonic/sample.aedat4")


@pytest.mark.parametrize("rel", FILES)
def test_package_and_ours_agree_on_real_files(shared_data, rel):
    f = shared_data / rel
    if not f.exists():
        pytest.skip(f"{f} is absent")
    a, b = read_aedat4(f, decoder="package"), read_aedat4(f, decoder="ours")
    assert_rig_equal(a, b)
    for k in a.frames:
        assert np.array_equal(a.frames[k].exposure_ns, b.frames[k].exposure_ns)
    assert a.load_log.keys() == b.load_log.keys()


def test_package_failure_reports_our_offset(shared_data, tmp_path):
    f = shared_data / FILES[1]
    if not f.exists():
        pytest.skip(f"{f} is absent")
    data = f.read_bytes()
    cut = tmp_path / "half.aedat4"
    cut.write_bytes(data[:len(data) // 2])
    with pytest.raises(DataFormatError, match=r"half\.aedat4.*byte \d+"):
        read_aedat4(cut, decoder="package")
    with pytest.raises(DataFormatError, match="decoder must be"):
        read_aedat4(f, decoder="rust")
