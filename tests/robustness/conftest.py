"""Shared inputs of the bad-input suite: a 4 s simulated detections folder (data=detections layout) written once,
copies of it to corrupt, and the pipeline called in-process (a run that refuses stops before any heavy work)."""
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def compose(*overrides):
    from hydra import compose as _compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return _compose(config_name="config", overrides=list(overrides))


def run_pipeline(*overrides, out):
    from ekalibr_torch.pipeline.runner import run_pipeline as _run

    return _run(compose(*overrides), out)


@pytest.fixture(scope="session")
def sim_folder(tmp_path_factory):
    from ekalibr_torch.testing.inputs import write_detections_folder

    return write_detections_folder(tmp_path_factory.mktemp("clean") / "rig")


@pytest.fixture
def folder_copy(sim_folder, tmp_path):
    """A fresh copy of the clean folder: (SimFolder, path) to corrupt in place."""
    from ekalibr_torch.testing.inputs import SimFolder

    dst = tmp_path / "rig"
    shutil.copytree(sim_folder.path, dst)
    return SimFolder(dst, [o.replace(str(sim_folder.path), str(dst)) for o in sim_folder.overrides])


@pytest.fixture
def make_folder(tmp_path):
    """write_detections_folder into a new folder under tmp_path, with the given corruption keywords."""
    from ekalibr_torch.testing.inputs import write_detections_folder

    count = [0]

    def make(**kw):
        count[0] += 1
        return write_detections_folder(tmp_path / f"rig{count[0]}", **kw)

    return make
