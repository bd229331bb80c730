"""The package layering of docs/architecture.md, checked on the source: every import of every module (module
level, function-local and TYPE_CHECKING ones alike, parsed with ast, nothing imported) goes to the same or a
lower layer, the packages import each other without a cycle, and the heavy optional libraries stay in the one
package allowed to import them. A failure names the importing module, the line and the rule it breaks.
"""
from __future__ import annotations

import ast
from functools import lru_cache
from pathlib import Path


PACKAGE = Path(__file__).resolve().parents[1] / "ekalibr_torch"

#: layer of every top-level unit of ekalibr_torch (docs/architecture.md): a unit imports only units of its own
#: or a lower layer. Units of one layer may import each other, but the package graph has no cycle.
LAYERS: dict[str, int] = {
    # 0: plain utilities every layer may use (errors, device/thread policy, atomic files, torch.func helpers)
    "<root>": 0, "errors": 0, "_device": 0, "_threads": 0, "_functorch": 0, "_atomic": 0, "_deprecated": 0,
    "_jit": 0, "_sort": 0,
    "lie": 1,
    "spline": 2,
    "sensors": 3, "data": 3,
    # 4: what reads, detects, initialises and solves; each takes data/sensors objects
    "optim": 4, "align": 4, "events": 4, "frames": 4, "io": 4, "refine": 4, "target": 4,
    # 5: the procedures that compose layer 4, and the simulator (it writes its recordings through io)
    "calib": 5, "sim": 5,
    # 6: consumers of everything below: visualisation / reports and the user-test helpers
    "viz": 6, "testing": 6,
    # 7: the Hydra application
    "pipeline": 7,
}

#: third-party packages only one unit may import (DESIGN.md: Hydra only in pipeline, rerun/matplotlib only in viz;
#: no pypose anywhere: lie/ is the SO(3) library)
ONLY_IN = {"hydra": {"pipeline"}, "omegaconf": {"pipeline"}, "rerun": {"viz"}, "matplotlib": {"viz"}, "pypose": set()}


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "<root>"


@lru_cache(maxsize=None)
def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


@lru_cache(maxsize=None)
def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(module: str, path: Path, module_level_only: bool = False) -> list[tuple[str, int]]:
    """(imported absolute name, line) of every import statement of the file (anywhere in it, or only the
    module-level statements); ``from a import b`` gives both "a" and "a.b" (b may be a module)."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    nodes = _tree(path).body if module_level_only else ast.walk(_tree(path))
    found = []
    for node in nodes:
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the importing package
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((name, node.lineno))
            found += [(f"{name}.{alias.name}", node.lineno) for alias in node.names]
    return found


def _find_cycle(edges: dict) -> list | None:
    """One cycle [a, b, ..., a] of the directed graph {node: successors}, or None (depth-first search)."""
    state: dict = {}  # 1 on the stack, 2 done
    stack: list = []

    def visit(u):
        state[u] = 1
        stack.append(u)
        for v in sorted(edges.get(u, ())):
            if state.get(v) == 1:
                return stack[stack.index(v):] + [v]
            if state.get(v) is None and (found := visit(v)):
                return found
        stack.pop()
        state[u] = 2
        return None

    for u in sorted(edges):
        if state.get(u) is None and (found := visit(u)):
            return found
    return None


@lru_cache(maxsize=None)
def _graph():
    """{unit: {imported unit: [(module, line, imported module)]}} over ekalibr_torch's own imports."""
    graph: dict[str, dict[str, list]] = {}
    units = {_unit(m) for m in _modules()}
    for module, path in _modules().items():
        for name, line in _imports(module, path):
            if name != "ekalibr_torch" and not name.startswith("ekalibr_torch."):
                continue
            src, dst = _unit(module), _unit(name)
            if dst not in units:  # "from ekalibr_torch import __version__": a name of the root package
                dst = "<root>"
            if src != dst:
                graph.setdefault(src, {}).setdefault(dst, []).append((module, line, name))
    return graph


def test_every_unit_has_a_layer():
    units = {_unit(m) for m in _modules()}
    missing = sorted(units - set(LAYERS))
    assert not missing, f"ekalibr_torch units without a layer in tests/test_layers.py / docs/architecture.md: {missing}"


def test_no_import_goes_to_a_higher_layer():
    bad: dict = {}
    for src, targets in _graph().items():
        for dst, sites in targets.items():
            if src in LAYERS and dst in LAYERS and LAYERS[dst] > LAYERS[src]:  # (no layer: the test above)
                for m, line, name in sites:  # one line per statement ("from a import b" also lists a.b)
                    bad.setdefault((m, line), f"{m}:{line} imports {name} (layer {LAYERS[dst]} '{dst}' above "
                                              f"layer {LAYERS[src]} '{src}')")
    assert not bad, "upward imports:\n" + "\n".join(bad.values())


def test_no_import_cycle_between_packages():
    graph = _graph()
    cycle = _find_cycle({src: set(t) for src, t in graph.items()})
    assert cycle is None, "import cycle " + " -> ".join(cycle) + " (" + "; ".join(
        f"{a}->{b} at {graph[a][b][0][0]}:{graph[a][b][0][1]}" for a, b in zip(cycle, cycle[1:])) + ")"


#: packages whose modules still need each other through function-local imports (docs/architecture.md): only
#: their module-level imports are checked for cycles; every other package has no cycle at all
FUNCTION_LOCAL_CYCLES_LEFT: set = set()  # none left


def _module_edges(module_level_only) -> dict:
    """{module: modules of the same package it imports} (re-exports of a package __init__ do not count)."""
    mods = _modules()
    edges: dict[str, set] = {}
    for module, path in mods.items():
        package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
        for name, _ in _imports(module, path, module_level_only=module_level_only(module)):
            if name in mods and name != module and mods[name].name != "__init__.py" and name.rsplit(".", 1)[0] == package:
                edges.setdefault(module, set()).add(name)
    return edges


def test_no_import_cycle_between_modules_of_a_package():
    """Inside a package the modules need each other without a cycle either, function-local imports included (a
    cycle behind a function-local import is still two modules that cannot be understood one without the other).
    The packages of FUNCTION_LOCAL_CYCLES_LEFT are checked at module level only (the top-level statements: an
    import-time cycle breaks whichever module is imported first; ``if TYPE_CHECKING:`` blocks never run)."""
    cycle = _find_cycle(_module_edges(lambda m: _unit(m) in FUNCTION_LOCAL_CYCLES_LEFT))
    assert cycle is None, "module import cycle " + " -> ".join(cycle)


def test_optional_heavy_libraries_stay_in_their_package():
    bad: dict = {}
    for module, path in _modules().items():
        for name, line in _imports(module, path):
            top = name.split(".")[0]
            if top in ONLY_IN and _unit(module) not in ONLY_IN[top]:
                bad.setdefault((module, line), f"{module}:{line} imports {name} (only {sorted(ONLY_IN[top])} may)")
    assert not bad, "\n".join(bad.values())


def test_the_checker_sees_function_local_and_relative_imports_and_cycles(tmp_path):
    """The checker itself: a function-local and a relative import are both found, and a cycle is found (else the
    tests above are blind)."""
    pkg = tmp_path / "ekalibr_torch" / "io"
    pkg.mkdir(parents=True)
    f = pkg / "x.py"
    f.write_text("def f():\n    from ekalibr_torch.calib import result\n\nfrom ..pipeline import app\n")
    names = {n for n, _ in _imports("ekalibr_torch.io.x", f)}
    assert {"ekalibr_torch.calib", "ekalibr_torch.pipeline"} <= names
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b", "c"}, "b": {"c"}}) is None


def test_reading_and_drawing_results_does_not_load_the_solver():
    """io (readers, result files, exports) and viz import without loading calib or optim (they once did, through
    the result record's old home in calib): a subprocess, so modules other tests imported do not count."""
    import subprocess
    import sys

    code = ("import sys, ekalibr_torch.io, ekalibr_torch.io.calib_files, ekalibr_torch.io.export, ekalibr_torch.viz\n"
            "print(sorted({m.split('.')[1] for m in sys.modules if m.startswith('ekalibr_torch.')}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=PACKAGE.parent).stdout
    loaded = set(ast.literal_eval(out.strip().splitlines()[-1]))
    assert "io" in loaded and "viz" in loaded, loaded  # the probe itself works
    assert not loaded & {"calib", "optim", "align", "pipeline"}, loaded
