"""Runs never touch another run's directory, result files get the mode of the rest of the run, and the app ends
with one line and a documented exit code: 0 ok, 2 user error, 3 internal error (traceback in the log), 130
interrupted (issue 17: a second run into the same hydra.run.dir replaced .hydra/ before refusing)."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ekalibr_torch.errors import ConfigError
from ekalibr_torch.pipeline.preflight import preflight

ROOT = Path(__file__).resolve().parents[2]
APP = [sys.executable, "-m", "ekalibr_torch.pipeline.app"]


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


@pytest.mark.slow
def test_second_run_into_a_used_run_dir_is_refused_before_hydra_writes(tmp_path):
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text("the first run's config\n")
    (run / "ekalibr_param.yaml").write_text("the first run's result\n")
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*")}
    proc = subprocess.run([*APP, f"hydra.run.dir={run}", "data.duration_s=3"], capture_output=True, text=True,
                          timeout=120, env=_env(), cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "already holds another run's files" in proc.stderr
    assert {p: p.stat().st_mtime_ns for p in run.rglob("*")} == before  # nothing rewritten, nothing added
    assert (run / ".hydra" / "config.yaml").read_text() == "the first run's config\n"


def test_time_stamped_default_dir_gets_a_suffix_and_says_so(tmp_path, monkeypatch, capsys):
    """Two runs started in the same second share Hydra's default outputs/<date>/<time>: the second one writes
    to <time>-1 and prints where."""
    monkeypatch.chdir(tmp_path)
    first = preflight(["data.duration_s=3"])
    d = Path(next(a for a in first if a.startswith("hydra.run.dir=")).split("=", 1)[1].strip("'"))
    d.mkdir(parents=True)
    (d / "report.txt").write_text("x")
    with pytest.MonkeyPatch.context() as m:  # the same second
        import ekalibr_torch.pipeline.preflight as pf

        m.setattr(pf, "_compose", lambda ov, mr, _c=pf._compose: _c(ov + [f"hydra.run.dir={d}"], mr)[:1] + (
            [o for o in _c(ov, mr)[1] if o.key_or_group != "hydra.run.dir"],))
        second = preflight(["data.duration_s=3"])
    assert f"hydra.run.dir='{d.with_name(d.name + '-1')}'" in second
    assert f"this run writes to {d.with_name(d.name + '-1')}" in capsys.readouterr().out


def test_run_dir_below_a_file_or_a_read_only_folder_is_refused(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ConfigError, match=r"hydra\.run\.dir: cannot create the run directory .*afile is not a folder"):
        preflight([f"hydra.run.dir={tmp_path / 'afile' / 'run'}"])
    if os.geteuid() == 0:
        pytest.skip("root can write into read-only folders")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(ConfigError, match=r"ro is not writable"):
            preflight([f"hydra.run.dir={ro / 'run'}"])
    finally:
        ro.chmod(0o755)


def test_result_files_get_the_mode_of_other_new_files(tmp_path):
    from ekalibr_torch._atomic import atomic_write_text

    atomic_write_text(tmp_path / "result.yaml", "a: 1\n")
    (tmp_path / "plain.yaml").write_text("a: 1\n")  # what Hydra's .hydra/*.yaml get
    assert (tmp_path / "result.yaml").stat().st_mode == (tmp_path / "plain.yaml").stat().st_mode


@pytest.mark.slow
def test_internal_error_is_one_line_with_the_log_holding_the_traceback(tmp_path):
    code = ("import sys, ekalibr_torch.pipeline.app as a\n"
            "def boom(cfg, out):\n    raise ZeroDivisionError('deep inside')\n"
            "a.run = boom\n"
            f"sys.argv = ['ekalibr-torch', 'hydra.run.dir={tmp_path / 'run'}']\n"
            "a.main()\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=_env(),
                          cwd=tmp_path)
    assert proc.returncode == 3
    err = proc.stderr.strip()
    assert "\n" not in err and "Traceback" not in err + proc.stdout
    assert err.startswith("ekalibr-torch: internal error: ZeroDivisionError: deep inside (traceback in ")
    log = Path(err.split("(traceback in ")[1].split(";")[0])
    assert log.is_file() and "Traceback" in log.read_text() and "deep inside" in log.read_text()


@pytest.mark.slow
def test_ctrl_c_ends_with_one_line(tmp_path):
    code = ("import sys, time, ekalibr_torch.pipeline.app as a\n"
            "def slow(cfg, out):\n    print('started', flush=True)\n    time.sleep(60)\n"
            "a.run = slow\n"
            f"sys.argv = ['ekalibr-torch', 'hydra.run.dir={tmp_path / 'run'}']\n"
            "a.main()\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), cwd=tmp_path)
    assert proc.stdout.readline().strip() == "started"
    time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert err.strip().count("\n") == 0 and "interrupted" in err and "Traceback" not in err + out
