"""``ekalibr-torch --help``: the config groups, every key with its default and the one-line comment it is
declared with in the YAML config tree (the comments are the documentation; ``config_keys`` reads them)."""
from __future__ import annotations

import re
from pathlib import Path

_KEY = re.compile(r"^(?P<indent>\s*)(?P<key>[A-Za-z_][\w\-]*):(?P<value>[^#]*?)\s*(?:#\s?(?P<doc>.*))?$")
_COMMENT = re.compile(r"^(?P<indent>\s*)#\s?(?P<doc>.*)$")


def config_keys(path: Path) -> list[tuple[str, str, str]]:
    """(dotted key, default as written, doc) for every key of one YAML config file, nested keys included.

    A comment line indented under a key's comment continues that key's doc; the Hydra ``defaults`` list and
    the ``hydra`` section are left out (they are shown as groups)."""
    out: list[list[str]] = []
    stack: list[tuple[int, str]] = []
    skip_indent = None
    last_doc_col = None
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        m = _KEY.match(line)
        if m is None or line.lstrip().startswith("#") or line.lstrip().startswith("-"):
            c = _COMMENT.match(line)
            if c and out and last_doc_col is not None and len(c.group("indent")) >= last_doc_col - 2:
                out[-1][2] = (out[-1][2] + " " + c.group("doc").strip()).strip()
            continue
        indent = len(m.group("indent"))
        if skip_indent is not None:
            if indent > skip_indent:
                continue
            skip_indent = None
        while stack and stack[-1][0] >= indent:
            stack.pop()
        key = m.group("key")
        if not stack and key in ("defaults", "hydra"):
            skip_indent = indent
            last_doc_col = None
            continue
        dotted = ".".join([k for _, k in stack] + [key])
        value = m.group("value").strip()
        doc = (m.group("doc") or "").strip()
        out.append([dotted, value, doc])
        last_doc_col = line.find("#") if doc else None
        if value == "":
            stack.append((indent, key))
    return [tuple(r) for r in out]


def dataclass_keys(cls) -> list[tuple[str, str, str]]:
    """(field, default, doc) of a config dataclass, the doc taken from its docstring's ``Attributes:`` section
    (first sentence), so the keys are documented once, where they are declared."""
    import dataclasses
    import inspect

    doc = inspect.getdoc(cls) or ""
    docs: dict[str, str] = {}
    current = None
    for line in doc.split("Attributes:", 1)[-1].splitlines():
        m = re.match(r"^\s{4}([a-z_][\w, ]*):\s*(.*)$", line)
        if m:
            current = [n.strip() for n in m.group(1).split(",")]
            for n in current:
                docs[n] = m.group(2).strip()
        elif current and line.strip():
            for n in current:
                docs[n] += " " + line.strip()
    out = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else "(required)"
        text = re.sub(r"``", "", docs.get(f.name, ""))
        first = re.split(r"(?<=\.)\s", text, maxsplit=1)[0]
        out.append((f.name, "null" if default is None else str(default).lower() if isinstance(default, bool)
                    else str(default), first))
    return out


def frontend_fields() -> set[str]:
    import dataclasses

    from ekalibr_torch.events import FrontEndConfig

    return {f.name for f in dataclasses.fields(FrontEndConfig)}


def normalise_overrides(argv: list[str]) -> list[str]:
    """Front-end options are first-class keys: ``stages.frontend.decay_s=0.015`` becomes Hydra's add-or-override
    ``++stages.frontend.decay_s=0.015`` (the YAML keeps ``frontend: {}``, the defaults live in FrontEndConfig)."""
    fields = None
    out = []
    for a in argv:
        if a.startswith("stages.frontend.") and "=" in a:
            if fields is None:  # FrontEndConfig fields, the mode and the modes' own sections
                from ekalibr_torch.pipeline.frontend_modes import MODES

                fields = frontend_fields() | {"mode", *MODES[1:]}
            if a.split("=", 1)[0].split(".")[2] in fields:
                a = "++" + a
        out.append(a)
    return out


def _defaults(root: Path) -> dict[str, str]:
    import yaml

    d = yaml.safe_load((root / "config.yaml").read_text())
    out = {}
    for item in d.get("defaults", []):
        if isinstance(item, dict):
            out.update({k: (str(v) if v is not None else "null") for k, v in item.items()})
    return out


def _first_comment(path: Path) -> str:
    for line in path.read_text().splitlines():
        s = line.strip()
        if s.startswith("#"):
            return s.lstrip("#").strip()
        if s:
            break
    return ""


def help_text(root: Path, version: str) -> str:
    """The help page (plain text)."""
    lines = [f"ekalibr-torch {version}: event/frame camera + IMU calibration (eKalibr in PyTorch)", "",
             "usage: ekalibr-torch [GROUP=OPTION ...] [KEY=VALUE ...] [--multirun] [--cfg job] [--version]",
             "       (Hydra overrides; --hydra-help for Hydra's own flags). Outputs go to a new run directory.", "",
             "Config groups (GROUP=OPTION; * = default):"]
    defaults = _defaults(root)
    groups = sorted(p.name for p in root.iterdir() if p.is_dir())
    for g in groups:
        opts = sorted(p.stem for p in (root / g).glob("*.yaml"))
        lines.append(f"  {g}: " + ", ".join(("*" if defaults.get(g) == o else "") + o for o in opts))
        for o in opts:
            doc = _first_comment(root / g / f"{o}.yaml")
            if doc:
                lines.append(f"      {o:<32} {doc[:100]}")
    lines += ["", "Keys (KEY=VALUE; the defaults of the default options):"]
    sections = [("", root / "config.yaml")]
    for g in groups:
        opt = defaults.get(g)
        if opt and opt != "null" and (root / g / f"{opt}.yaml").exists():
            sections.append((g, root / g / f"{opt}.yaml"))
    for prefix, path in sections:
        lines.append(f"  [{prefix or 'top level'}]  ({path.relative_to(root)})")
        for key, value, doc in config_keys(path):
            full = f"{prefix}.{key}" if prefix else key
            left = f"    {full}={value}" if value else f"    {full}:"
            lines.append(f"{left:<52} {doc}" if doc else left)
    from ekalibr_torch.events import FrontEndConfig

    lines.append("  [stages.frontend]  (event front end: ekalibr_torch.events.FrontEndConfig; no '+' needed)")
    for key, value, doc in dataclass_keys(FrontEndConfig):
        left = f"    stages.frontend.{key}={value}"
        lines.append(f"{left:<52} {doc}")
    lines += ["", "Examples:",
              "  ekalibr-torch                                   # simulated stereo event rig, 2 IMUs (~1 min)",
              "  ekalibr-torch data.detections=truth data.intrinsics=truth   # skip the front end (fast)",
              "  ekalibr-torch data=euroc_april                  # EuRoC AprilGrid detections + IMU",
              "  ekalibr-torch quiet=true                        # console quiet; <run>/app.log keeps everything",
              "  ekalibr-torch-export RUN_DIR --to openvins      # VIO configs from a finished run"]
    return "\n".join(lines) + "\n"


def print_help(root: Path, version: str) -> None:
    print(help_text(Path(root), version), end="")
