"""Config validation of the `ekalibr-torch` app, before any work is done.

``check_config(cfg)`` refuses, with a ConfigError naming the key, what was found and what is expected:
    * unknown keys (``+data.durationn_s=3``), with the nearest valid key (difflib) — the valid keys are those
      of the config tree's yaml files for the chosen data source (``configs/<group>/*.yaml``), so a key added
      to a yaml file is known without touching this module; a key whose default is null or ``{}`` is an open
      mapping (``data.topics``, ``data.imu_noise``, ``stages.frontend``, ...) and takes any sub-key;
    * values of the wrong type (``data.duration_s=abc``: a number expected because the default is one);
    * values out of range (durations > 0 or >= 0, iteration counts >= 1, ``dtype`` float64, ...);
    * paths that do not exist (``data.path``, ``resume_from``, a relative ``data.scenario``).
Windows inside the recording are checked by the readers / ``RigData.window`` (they know the span).

``nearest_key(key, valid)`` is shared with the app's handling of Hydra's own "Could not override" errors.
"""
from __future__ import annotations

import difflib
import math
from numbers import Number
from pathlib import Path

from ekalibr_torch.errors import ConfigError
from ekalibr_torch.pipeline.config_tree import config_dir

def _config_dir() -> Path:
    return config_dir() or Path(__file__).resolve().parents[2] / "configs"


CONFIG_DIR = _config_dir()
#: groups of the root config's defaults list whose files describe the same node (union of their keys)
_GROUPS = ("data", "stages", "output")
#: the pipeline's stages, in order (pipeline.runner)
STAGES = ("frontend", "intrinsics", "init", "batch")
#: dtypes the calibration maths runs in (the batch is float64 only: float32 failed inside its solver)
DTYPES = ("float64",)


def _load_yaml(path: Path) -> dict:
    import yaml

    try:
        return yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:  # a broken config tree is an installation problem
        raise ConfigError(f"{path}: cannot read this config file ({type(exc).__name__}: {exc})") from None


def _merge(a: dict, b: dict) -> dict:
    """Recursive union of two plain mappings (b wins on leaves)."""
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(out.get(k), dict) and isinstance(v, dict) and v else v
    return out


def _group_file(group_dir: Path, name: str, seen: tuple = ()) -> dict:
    """One group file with its in-group defaults (e.g. data/euroc_april.yaml -> detections.yaml) merged."""
    d = _load_yaml(group_dir / f"{name}.yaml")
    base: dict = {}
    for item in d.pop("defaults", None) or []:
        if isinstance(item, str) and item != "_self_" and item not in seen and (group_dir / f"{item}.yaml").exists():
            base = _merge(base, _group_file(group_dir, item, seen + (name,)))
    return _merge(base, d)


def config_schema(source: str | None = None, config_dir: Path = CONFIG_DIR) -> dict:
    """The valid config tree (plain dict of defaults) for data source ``source`` (None: every source)."""
    root = _load_yaml(config_dir / "config.yaml")
    for item in root.pop("defaults", None) or []:  # other groups (sim=NAME: a scenario) are open mappings
        if isinstance(item, dict):
            root.update({str(k).split("@")[0]: None for k in item if str(k).split("@")[0] not in _GROUPS})
    root.pop("hydra", None)
    for group in _GROUPS:
        gdir = config_dir / group
        merged: dict = {}
        for f in sorted(gdir.glob("*.yaml")) if gdir.is_dir() else []:
            d = _group_file(gdir, f.stem)
            if group == "data" and source is not None and d.get("source") != source:
                continue
            merged = _merge(merged, d)
        root[group] = merged
    return root


def data_sources(config_dir: Path = CONFIG_DIR) -> list[str]:
    """Every ``data.source`` value of the config tree's data files."""
    return sorted({str(_group_file(config_dir / "data", f.stem).get("source")) for f in
                   (config_dir / "data").glob("*.yaml")} - {"None"})


def _paths(d: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        p = f"{prefix}{k}"
        out.append(p)
        if isinstance(v, dict) and v:
            out += _paths(v, p + ".")
    return out


def nearest_key(key: str, valid: list[str]) -> str | None:
    """The valid dotted key closest to ``key`` (same section preferred), or None when nothing is close."""
    hit = difflib.get_close_matches(key, valid, n=1, cutoff=0.6)
    if not hit:  # a typo in the last component only: compare within the section
        sec, _, last = key.rpartition(".")
        same = [v.rpartition(".")[2] for v in valid if v.rpartition(".")[0] == sec]
        m = difflib.get_close_matches(last, same, n=1, cutoff=0.5)
        hit = [f"{sec}.{m[0]}" if sec else m[0]] if m else []
    return hit[0] if hit else None


def unknown_key_error(key: str, valid: list[str], where: str = "") -> ConfigError:
    near = nearest_key(key, valid)
    hint = f"; did you mean {near!r}?" if near else ""
    sec, _, last = key.rpartition(".")
    return ConfigError(f"{sec or 'config'}: unknown key {last!r}{where}{hint} (the valid keys are in configs/)")


def _is_number(v) -> bool:
    return isinstance(v, Number) and not isinstance(v, bool)


def _walk(cfg: dict, schema: dict, prefix: str, valid: list[str]) -> None:
    for k, v in cfg.items():
        key = f"{prefix}{k}"
        if k not in schema:
            raise unknown_key_error(key, valid)
        ref = schema[k]
        if isinstance(ref, dict) and ref and isinstance(v, dict):
            _walk(v, ref, key + ".", valid)
        elif isinstance(ref, bool):
            if not isinstance(v, bool):
                raise ConfigError(f"{key}: expected true or false, got {v!r}")
        elif _is_number(ref) and v is not None and not _is_number(v):
            what = "an integer" if isinstance(ref, int) else "a number"
            raise ConfigError(f"{key}: expected {what} (default {ref!r}), got {v!r}")


# ------------------------------------------------------------------------------------------ ranges
def _num(cfg: dict, key: str, *, gt=None, ge=None, integer=False, none_ok=False, words=()):
    """Check the value at dotted ``key`` (absent keys are not checked)."""
    node = cfg
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return
        node = node[part]
    v = node
    if v is None and none_ok:
        return
    if isinstance(v, str) and v in words:
        return
    expect = ("an integer" if integer else "a number") + (f" > {gt}" if gt is not None else "") + \
        (f" >= {ge}" if ge is not None else "") + (" or null" if none_ok else "") + \
        "".join(f" or {w!r}" for w in words)
    ok = _is_number(v) and math.isfinite(float(v)) and (not integer or float(v).is_integer())
    ok = ok and (gt is None or v > gt) and (ge is None or v >= ge)
    if not ok:
        raise ConfigError(f"{key}: expected {expect}, got {v!r}")


def _choice(cfg: dict, key: str, choices, none_ok=False) -> None:
    node = cfg
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return
        node = node[part]
    if node is None and none_ok:
        return
    if node not in choices:
        raise ConfigError(f"{key}: expected one of {list(choices)}, got {node!r}")


def resolve_scenario(value, cwd: Path | None = None) -> str:
    """Path of a ``data.scenario`` file: as given (absolute or relative to the working directory), else
    relative to configs/sim/ (``degenerate_pure_rotation`` or ``degenerate_pure_rotation.yaml``) or the
    checkout. "default"/null stay as they are."""
    if value in (None, "default"):
        return value
    cwd = Path.cwd() if cwd is None else cwd
    p = Path(str(value)).expanduser()
    cands = [p if p.is_absolute() else cwd / p]
    if not p.is_absolute():
        cands += [CONFIG_DIR / "sim" / p, CONFIG_DIR / "sim" / f"{p}.yaml", CONFIG_DIR.parent / p]
    for c in cands:
        if c.is_file():
            return str(c)
    raise ConfigError(f"data.scenario: {value!r} is not a file (looked in {[str(c.parent) for c in cands]}); "
                      f"expected 'default', a path to a scenario YAML or a name of configs/sim/ "
                      f"({sorted(f.stem for f in (CONFIG_DIR / 'sim').glob('*.yaml'))})")


def check_values(cfg: dict) -> None:
    """Types and ranges of the keys the pipeline reads (a plain resolved dict of the whole config)."""
    data = cfg.get("data") or {}
    source = data.get("source")
    if source not in data_sources():
        raise ConfigError(f"data.source: expected one of {data_sources()}, got {source!r}")
    _num(cfg, "seed", integer=True)
    _choice(cfg, "dtype", DTYPES)
    dev = cfg.get("device")
    if dev not in (None, "auto", "cpu"):  # (torch is imported only to check another device)
        import torch

        try:
            d = torch.device(str(dev))
        except (RuntimeError, ValueError):
            raise ConfigError(f"device: expected 'cpu', 'cuda' or 'cuda:N', got {dev!r}") from None
        if d.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"device={dev}: no CUDA device is available here; use device=cpu")
    # data
    if source == "sim":
        if not isinstance(data.get("scenario"), dict):  # (a mapping: the sim=NAME group, already composed)
            resolve_scenario(data.get("scenario"))
        _num(cfg, "data.duration_s", gt=0)
        _num(cfg, "data.detection_noise_px", ge=0)
        _choice(cfg, "data.detections", ("events", "truth"))
        _choice(cfg, "data.intrinsics", ("estimate", "truth"))
    else:
        _num(cfg, "data.duration_s", ge=0)  # 0 = to the end of the recording
        _num(cfg, "data.begin_s", ge=0)
        _choice(cfg, "data.intrinsics", ("estimate", "file"))
        path = data.get("path")
        if source == "detections" and path is not None and not Path(str(path)).is_dir():
            raise ConfigError(f"data.path: {path} is not a folder (expected detections CSV + board_points.csv + IMU CSV)")
        if path is not None and not Path(str(path)).exists():
            raise ConfigError(f"data.path: {path} does not exist")
    for k in ("gyro_noise_density", "accel_noise_density"):
        _num(cfg, f"data.{k}", gt=0, none_ok=True)
    _num(cfg, "data.max_drop_fraction", ge=0, none_ok=True)
    if data.get("imu_units") not in (None, "SENSOR_IMU"):  # (the io package imports torch: only when needed)
        from ekalibr_torch.io._common import IMU_CONVENTIONS

        _choice(cfg, "data.imu_units", tuple(IMU_CONVENTIONS), none_ok=True)
    for k in ("cameras", "imus"):
        v = data.get(k)
        if v is not None and not isinstance(v, bool) and not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
            if source != "sim":
                raise ConfigError(f"data.{k}: expected a list of sensor names, got {v!r}")
    # stages
    for s in ("init", "batch"):
        _num(cfg, f"stages.{s}.knot_dt_s", gt=0, words=("auto",))
    _num(cfg, "stages.batch.max_iterations", integer=True, ge=1)
    _num(cfg, "stages.batch.stages", integer=True, ge=1)
    _num(cfg, "stages.batch.huber_px", gt=0)
    _num(cfg, "stages.batch.time_offset_padding_s", ge=0)
    _num(cfg, "stages.batch.camera_sigma_px", gt=0, none_ok=True)
    _num(cfg, "stages.batch.imu_rate_hz", gt=0)
    _num(cfg, "stages.batch.bias_knot_dt_s", ge=0)
    _num(cfg, "stages.batch.noise_reestimation_rounds", integer=True, ge=0)
    for k in ("segment_max_gap_s", "segment_min_length_s", "rough_knot_dt_s", "knot_dt_s"):
        _num(cfg, f"stages.multi_camera.{k}", gt=0, none_ok=True)
    run = (cfg.get("stages") or {}).get("run")
    if not isinstance(run, list):
        raise ConfigError(f"stages.run: expected a list of stages, e.g. [frontend, intrinsics, init, batch], got {run!r}")
    bad = [s for s in run if s not in STAGES]
    if bad:
        raise ConfigError(f"stages.run: unknown stage(s) {bad}; known stages are {list(STAGES)}")
    # output
    for k in ("detection_image_every", "frontend_image_every"):
        _num(cfg, f"output.{k}", integer=True, ge=1)
    rf = cfg.get("resume_from")
    if rf is not None and not Path(str(rf)).is_dir():
        raise ConfigError(f"resume_from: {rf} is not a directory (expected a previous run directory)")


def check_frontend_keys(given: dict, fields: list[str]) -> None:
    """``stages.frontend`` keys against the front end's config fields (nearest field named)."""
    for k in given:
        if k not in fields:
            raise unknown_key_error(f"stages.frontend.{k}", [f"stages.frontend.{f}" for f in fields],
                                    " (a field of the front end's FrontEndConfig)")


def check_config(cfg) -> None:
    """Validate a composed config (an omegaconf DictConfig or a plain dict) before any work is done.

    Raises:
        ConfigError: the first problem found, naming the key, what was found and what is expected.
    """
    if not isinstance(cfg, dict):
        from omegaconf import OmegaConf

        try:  # the hydra node (run dirs with ${now:...}, ${hydra.job.num}) is not the app's config
            cfg = {k: (OmegaConf.to_container(cfg[k], resolve=True) if OmegaConf.is_config(cfg[k]) else cfg[k])
                   for k in cfg if k != "hydra"}
        except Exception as exc:  # an interpolation that cannot be resolved (${oops})
            raise ConfigError(f"config: cannot resolve the configuration ({type(exc).__name__}: {exc})") from None
    cfg = {k: v for k, v in cfg.items() if k != "hydra"}
    source = (cfg.get("data") or {}).get("source")
    schema = config_schema(source if source in data_sources() else None)
    valid = _paths(schema)
    fe_defaults = {}
    if isinstance(schema.get("stages"), dict) and "frontend" in schema["stages"]:
        fe_defaults = schema["stages"]["frontend"] or {}
        schema["stages"]["frontend"] = None  # open here: its keys are the front end's fields (checked below)
    _walk(cfg, schema, "", valid)
    check_values(cfg)
    fe = (cfg.get("stages") or {}).get("frontend")
    if isinstance(fe, dict) and set(fe) - set(fe_defaults):  # keys beyond the yaml's (imports torch: only then)
        import dataclasses

        from ekalibr_torch.events import FrontEndConfig
        from ekalibr_torch.pipeline.frontend_modes import split_frontend_config

        _, given, _ = split_frontend_config(fe)  # (mode and the blinking front end's keys are checked there)
        check_frontend_keys(given, [f.name for f in dataclasses.fields(FrontEndConfig)])
