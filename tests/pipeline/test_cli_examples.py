"""The CLI people can discover: every example command in the README, docs, config comments and the app's
docstring composes (the equivalent of `--cfg job`, in-process), `--help` lists every key with its default
and a one-line doc, and front-end options are first-class keys."""
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from ekalibr_torch.pipeline.cli_help import config_keys, help_text, normalise_overrides

ROOT = Path(__file__).resolve().parents[2]
SOURCES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "configs").rglob("*.yaml")),
           ROOT / "ekalibr_torch" / "pipeline" / "app.py"]


def example_commands() -> list[tuple[str, list[str]]]:
    """(where, argv after `ekalibr-torch`) of every example: lines (comment markers stripped, backslash
    continuations joined) holding `ekalibr-torch ` as a command."""
    out = []
    for path in SOURCES:
        if not path.exists():
            continue
        text = re.sub(r"\\\n\s*(#\s*)?", " ", path.read_text())
        for i, line in enumerate(text.splitlines()):
            body = line.strip().lstrip("#").strip()
            spans = re.findall(r"`([^`]+)`", body)  # prose: the commands are the inline-code spans
            for seg in [x for s in (spans or [body]) for x in s.split("&&")]:
                seg = seg.strip()
                if not seg.startswith("ekalibr-torch ") and seg != "ekalibr-torch":
                    continue
                try:
                    argv = shlex.split(seg, comments=True)
                except ValueError:
                    continue
                out.append((f"{path.relative_to(ROOT)}:{i + 1}", argv[1:]))
    return out


@pytest.fixture(scope="module", autouse=True)
def _hydra():
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        yield


def _compose(overrides):
    from hydra import compose

    return compose(config_name="config", overrides=overrides)


EXAMPLES = example_commands()


def test_examples_were_found():
    assert len(EXAMPLES) >= 20
    assert any("data=euroc_april" in " ".join(a) for _, a in EXAMPLES)


@pytest.mark.slow
@pytest.mark.parametrize("where,argv", EXAMPLES, ids=[f"{w}" for w, _ in EXAMPLES])
def test_example_composes(where, argv):
    flags = {"--multirun", "-m", "--version", "--help", "-h"}
    if any(a in ("--version", "--help", "-h") for a in argv):
        return  # answered before Hydra (tested below)
    overrides = [a for a in normalise_overrides(argv) if a not in flags and not a.startswith("--")]
    if any(a.startswith("hydra/launcher=") for a in overrides):
        plugin = next(a for a in overrides if a.startswith("hydra/launcher=")).split("=", 1)[1]
        pytest.importorskip(f"hydra_plugins.hydra_{plugin}_launcher", reason=f"Hydra {plugin} launcher not installed")
    if "--multirun" in argv or "-m" in argv:  # a sweep: compose its first value of every swept key
        overrides = [re.sub(r"=([^,\[{]*),.*$", r"=\1", a) if "," in a and "[" not in a and "{" not in a else a
                     for a in overrides]
    cfg = _compose(overrides)
    assert cfg.data.source in ("sim", "detections", "recording"), where
    assert set(cfg.stages.run) <= {"frontend", "intrinsics", "init", "batch"}, where


def test_every_config_key_is_documented():
    for path in sorted((ROOT / "configs").rglob("*.yaml")):
        if path.parent.name == "sim":  # simulator scenarios: documented by ekalibr_torch.sim.Scenario
            continue
        for key, value, doc in config_keys(path):
            assert value == "" or doc, f"{path.relative_to(ROOT)}: key {key!r} has no comment"


@pytest.mark.slow
def test_help_lists_groups_keys_defaults_and_frontend_options():
    import dataclasses

    from ekalibr_torch import __version__
    from ekalibr_torch.events import FrontEndConfig

    text = help_text(ROOT / "configs", __version__)
    for group in ("data:", "stages:", "output:", "sim:"):
        assert f"  {group}" in text
    assert re.search(r"data\.duration_s=\S+\s+seconds simulated", text)
    assert re.search(r"stages\.batch\.huber_px=3\.0\s+Huber", text)
    for f in dataclasses.fields(FrontEndConfig):
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(f"stages.frontend.{f.name}="))
        assert len(line.split(None, 1)) == 2, f"stages.frontend.{f.name} has no doc"
    out = subprocess.run([sys.executable, "-m", "ekalibr_torch.pipeline.app", "--help"], capture_output=True,
                         text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0 and "stages.frontend.decay_s=0.02" in out.stdout


def test_frontend_keys_need_no_plus():
    cfg = _compose(normalise_overrides(["stages.frontend.decay_s=0.015", "stages.frontend.ransac_inlier_ratio_thd=0.8"]))
    assert cfg.stages.frontend.decay_s == 0.015 and cfg.stages.frontend.ransac_inlier_ratio_thd == 0.8
    assert normalise_overrides(["stages.frontend.bogus=1"]) == ["stages.frontend.bogus=1"]  # Hydra refuses it


def test_sim_group_selects_a_scenario():
    from ekalibr_torch.pipeline.data_sources import resolve_scenario

    cfg = _compose(["sim=degenerate_pure_rotation"])
    scen = resolve_scenario(cfg.data.scenario, float(cfg.data.duration_s))
    assert scen.trajectory.mode == "pure_rotation" and scen.duration_s == 10.0
    assert resolve_scenario("degenerate_single_axis", 3.0).trajectory.mode == "single_axis"
    from ekalibr_torch.errors import ConfigError

    with pytest.raises(ConfigError, match="data.scenario"):
        resolve_scenario("no_such_scenario", 3.0)


def test_progress_bars_and_console_log(tmp_path, capsys):
    """The batch's iteration lines become a bar (its final state reaches the log), other lines pass through; the
    console tee keeps a bar's last redraw only."""
    from ekalibr_torch.pipeline.console import tee_console
    from ekalibr_torch.pipeline.progress import BatchProgress, set_quiet

    set_quiet(False)
    said = []
    with tee_console(tmp_path / "app.log"):
        p = BatchProgress(said.append)
        for i in range(1, 4):
            p(f"  stage 0 iteration {i}/50: cost {100 - i} (accepted, 0.1 s; 1 s in stage)")
        p("batch stage 0: converged")
        p.close()
        print("plain line")
    assert said == ["batch stage 0: converged"]
    log = (tmp_path / "app.log").read_text()
    assert "plain line" in log and "batch stage 0:" in log and "3/50" in log and "\r" not in log
    set_quiet(True)
    with tee_console(tmp_path / "quiet.log", quiet=True):
        print("only in the log")
    assert "only in the log" not in capsys.readouterr().out
    assert "only in the log" in (tmp_path / "quiet.log").read_text()
    set_quiet(False)
