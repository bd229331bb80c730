"""Checks of the command line before Hydra starts (Hydra writes ``<run>/.hydra/`` before the task runs).

``preflight(argv)`` composes the config the way Hydra will, and before anything is written:
    * turns Hydra's own composition errors (a typo without ``+``, an unknown group option, a bad override)
      into one ConfigError line, with the nearest valid key;
    * validates the composed config (``validate_config.check_config``: unknown keys, types, ranges, paths);
    * protects other runs: an existing non-empty ``hydra.run.dir`` (or ``hydra.sweep.dir`` with --multirun) given
      on the command line is refused; the time-stamped default that already exists (two runs started in the same
      second) becomes ``<dir>-1``, ``<dir>-2``, ... and says so; an output folder that cannot be written is
      refused;
    * pins the run directory it checked (``hydra.run.dir=<resolved>``), so Hydra's ``${now:...}`` cannot pick
      another one a second later.
Returns the argument list to hand to Hydra.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

from ekalibr_torch.errors import ConfigError
from ekalibr_torch.pipeline.validate_config import CONFIG_DIR, _paths, check_config, config_schema, unknown_key_error

#: Hydra flags that take a value / that make the app do something other than a run (nothing to check then)
_VALUE_FLAGS = {"--config-path", "-cp", "--config-name", "-cn", "--config-dir", "-cd", "--experimental-rerun",
                "--info", "-i", "--package", "-p"}
_NO_RUN_FLAGS = {"--help", "-h", "--hydra-help", "--cfg", "-c", "--info", "-i", "--shell-completion", "-sc",
                 "--version", "--experimental-rerun"}


def _split(argv: list[str]):
    flags, overrides, skip = [], [], False
    for a in argv:
        if skip:
            flags.append(a)
            skip = False
        elif a.startswith("-") and not a.startswith("~"):
            flags.append(a)
            skip = a in _VALUE_FLAGS and "=" not in a
        else:
            overrides.append(a)
    return flags, overrides


def _quote(path: str) -> str:
    return "'" + path.replace("\\", "\\\\").replace("'", "\\'") + "'"


def _hydra_error(exc: Exception) -> ConfigError:
    """One line for Hydra's composition / override errors (with the nearest key for a typo)."""
    import re

    msg = str(exc).strip()
    m = re.search(r"Could not (?:override|append to|delete from) '([^']+)'", msg) or \
        re.search(r"Key '([^']+)' is not in struct", msg)
    if m:
        key = m.group(1)
        schema = config_schema()
        valid = _paths(schema)
        return unknown_key_error(key, valid)
    m = re.search(r"Could not find '([^/']+)/([^']+)'", msg)
    if m:
        group, opt = m.groups()
        opts = sorted(f.stem for f in (CONFIG_DIR / group).glob("*.yaml"))
        return ConfigError(f"{group}={opt}: no such option; expected one of {opts}")
    first = msg.splitlines()[0] if msg else type(exc).__name__
    return ConfigError(f"command line: {first}")


def _compose(overrides: list[str], multirun: bool):
    from hydra import compose, initialize_config_dir
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:
        raise _hydra_error(exc) from None
    # a sweep (seed=0,1,2) is checked with each of its values' first element, which shares every key
    single = []
    for o in parsed:
        if o.is_sweep_override():
            vals = list(o.sweep_string_iterator())
            single.append(f"{o.get_key_element()}={vals[0]}" if vals else o.input_line)
        else:
            single.append(o.input_line)
    try:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            return compose(config_name="config", overrides=single, return_hydra_config=True), parsed
    except Exception as exc:  # hydra.errors.*, omegaconf errors: all are about the command line here
        raise _hydra_error(exc) from None


def _writable_base(d: Path, key: str) -> None:
    p = d
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    if p.exists() and (not p.is_dir() or not os.access(p, os.W_OK | os.X_OK)):
        what = "is not a folder" if not p.is_dir() else "is not writable"
        raise ConfigError(f"{key}: cannot create the run directory {d}: {p} {what} (give another {key}=...)")


def _free_dir(d: Path, explicit: bool, key: str) -> Path:
    """``d`` if it is new or empty; refuse a non-empty one given explicitly; else the first free suffix."""
    if not (d.exists() and (not d.is_dir() or any(d.iterdir()))):
        return d
    if explicit:
        raise ConfigError(f"{key}: {d} already holds another run's files; refusing to write into it "
                          f"(give a new {key}=... ; nothing was written)")
    for i in range(1, 10_000):
        c = d.with_name(f"{d.name}-{i}")
        if not c.exists() or (c.is_dir() and not any(c.iterdir())):
            print(f"ekalibr-torch: run directory {d} exists (another run); this run writes to {c}", flush=True)
            return c
    raise ConfigError(f"{key}: no free run directory next to {d}")


def preflight(argv: list[str]) -> list[str]:
    """Check the command line ``argv`` (without the program name); return the arguments to give Hydra.

    Raises:
        ConfigError: any problem, before a file is written.
    """
    flags, overrides = _split(argv)
    if any(f.split("=")[0] in _NO_RUN_FLAGS for f in flags) or any(
            f.split("=")[0] in {"--config-path", "-cp", "--config-name", "-cn", "--config-dir", "-cd"} for f in flags):
        return argv  # help / info / another config tree: Hydra handles it, nothing is written
    multirun = "--multirun" in flags or "-m" in flags
    cfg, parsed = _compose(overrides, multirun)
    check_config(cfg)
    key = "hydra.sweep.dir" if multirun else "hydra.run.dir"
    explicit = any(o.key_or_group == key for o in parsed)
    try:
        d = Path(str(cfg.hydra.sweep.dir if multirun else cfg.hydra.run.dir)).expanduser()
    except Exception as exc:
        raise ConfigError(f"{key}: cannot resolve ({type(exc).__name__}: {exc})") from None
    d = d if d.is_absolute() else Path.cwd() / d
    _writable_base(d, key)
    free = _free_dir(d, explicit, key)
    rest = [a for a in overrides if not a.startswith(f"{key}=")]
    return flags + rest + [f"{key}={_quote(str(free))}"]


def main_preflight() -> None:
    """Rewrite ``sys.argv`` for Hydra after :func:`preflight` (exit 2 with one line on a user error)."""
    try:
        sys.argv[1:] = preflight(sys.argv[1:])
    except ConfigError as exc:
        print(f"ekalibr-torch: error: {exc}", file=sys.stderr)
        sys.exit(2)
