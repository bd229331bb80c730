"""Packaging: the wheel carries the Hydra configs and runs from an empty folder in a fresh venv (no checkout on
the path); `--version` reports the package version, which is declared in one place."""
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_wheel_installs_and_calibrates_in_a_fresh_venv(tmp_path):
    spec = importlib.util.spec_from_file_location("check_install", ROOT / "scripts" / "check_install.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.check(tmp_path)
    assert res["wheel_install_ok"] is True
    import ekalibr_torch

    assert res["version"] == f"ekalibr-torch {ekalibr_torch.__version__}"
    assert (tmp_path / "empty" / "run" / "ekalibr_param.yaml").exists()
    assert "outputs written to" in (tmp_path / "empty" / "run" / "app.log").read_text()


def test_version_from_one_place():
    import ekalibr_torch

    text = (ROOT / "pyproject.toml").read_text()
    assert 'dynamic = ["version"]' in text and 'attr = "ekalibr_torch.__version__"' in text
    out = subprocess.run([sys.executable, "-m", "ekalibr_torch.pipeline.app", "--version"], capture_output=True,
                         text=True, cwd=ROOT, timeout=60).stdout
    assert out.strip() == f"ekalibr-torch {ekalibr_torch.__version__}"


def test_config_dir_found_in_both_layouts(tmp_path, monkeypatch):
    """A source tree finds <checkout>/configs; an installed package finds ekalibr_torch/configs first."""
    from ekalibr_torch.pipeline import app, config_tree

    assert app.config_dir() == ROOT / "configs"
    fake_pkg = tmp_path / "site" / "ekalibr_torch"
    (fake_pkg / "pipeline").mkdir(parents=True)
    (fake_pkg / "configs").mkdir()
    (fake_pkg / "configs" / "config.yaml").write_text("seed: 0\n")
    monkeypatch.setattr(config_tree, "__file__", str(fake_pkg / "pipeline" / "config_tree.py"))
    assert config_tree.config_dir() == fake_pkg / "configs"
