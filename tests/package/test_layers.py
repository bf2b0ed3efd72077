"""The package's import structure: no cycles, and no module imports one above it.

Every ``freealign`` module belongs to the first of :data:`LAYERS` whose name is a prefix of
its own (the most specific name wins). A module may import modules of its own layer or of
layers listed before it, never of a later one. Imports are read from the source (top level
and inside functions alike), so the check needs none of the optional extras installed.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import freealign

PACKAGE = Path(freealign.__file__).parent

LAYERS = (
    "freealign._version",
    "freealign._validation",
    "freealign._text",
    "freealign._rng",
    "freealign._segments",
    "freealign._extras",
    "freealign._weights",
    "freealign._numba",
    "freealign.kernel",
    "freealign.geometry",
    "freealign.graph",
    "freealign.mass",
    "freealign.acceptance",
    "freealign.scoring",
    "freealign.pose",
    "freealign.noise",
    "freealign.prior",
    "freealign.reasons",
    "freealign.align",
    "freealign.own_box",
    "freealign.datasets",
    "freealign.streams",
    "freealign.gnn",
    "freealign.temporal",
    "freealign.fusion",
    "freealign.interop",
    "freealign.baselines",
    "freealign.evaluation",
    "freealign.sim",
    "freealign.evaluation.grid",
    "freealign.evaluation.splits",
    "freealign.fusion.systems",
    "freealign.gnn.data",
    "freealign.gnn.calibrate",
    "freealign.gnn.train",
    "freealign.baselines.pcagm_train",
    "freealign.live",
    "freealign.plotting",
    "freealign.cli",
    "freealign.__main__",
    "freealign",
)
"""From the bottom up: the core in the order of the method, then the subpackages."""


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, name: str) -> set[str]:
    """The ``freealign`` modules ``path`` imports (``from freealign.x import y`` counts as
    ``freealign.x.y`` when that is a module, else ``freealign.x``)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)
    modules = _all_modules()
    return {m for m in found if m in modules and m != name}


def _all_modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _layer(name: str) -> int:
    best = max((layer for layer in LAYERS if name == layer or name.startswith(layer + ".")),
               key=len)
    return LAYERS.index(best)


def _graph() -> dict[str, set[str]]:
    return {name: _imports(path, name) for name, path in _all_modules().items()}


def test_every_module_has_a_layer():
    for name in _all_modules():
        assert any(name == layer or name.startswith(layer + ".") for layer in LAYERS), name


def test_no_module_imports_one_above_it():
    # a package's __init__ may re-export what its own modules define
    upward = sorted(
        f"{name} (layer {LAYERS[_layer(name)]}) imports {dep} (layer {LAYERS[_layer(dep)]})"
        for name, deps in _graph().items() for dep in deps
        if _layer(dep) > _layer(name) and not dep.startswith(name + "."))
    assert upward == []


def test_no_import_cycles():
    graph = _graph()
    # edges from a package to its own modules are re-exports, not dependencies of the modules
    graph = {n: {d for d in deps if not d.startswith(n + ".")} for n, deps in graph.items()}
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                cycles.append(" -> ".join([*path[path.index(dep):], dep]))
            elif dep not in state:
                visit(dep, [*path, dep])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert cycles == []


def test_the_checker_sees_an_upward_import(tmp_path):
    bad = tmp_path / "freealign" / "geometry.py"
    bad.parent.mkdir()
    bad.write_text("from freealign.align import align\n\ndef f():\n    import freealign.cli\n")
    global PACKAGE
    saved = PACKAGE
    try:
        PACKAGE = tmp_path / "freealign"
        (PACKAGE / "align.py").write_text("")
        (PACKAGE / "cli.py").write_text("")
        assert _imports(bad, "freealign.geometry") == {"freealign.align", "freealign.cli"}
    finally:
        PACKAGE = saved


def test_import_freealign_stays_light():
    """``import freealign`` (the core: align, the trackers) pulls in numpy and scipy's core,
    not the heavy modules only some calls need (scipy.optimize alone took 0.34 s); the speed
    benchmark times it (issue target 0.5 s)."""
    heavy = ("scipy.optimize", "scipy.spatial", "matplotlib", "torch", "shapely", "numba")
    code = ("import sys, freealign\n"
            f"print([m for m in {heavy!r} if m in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], check=True, timeout=60,
                         capture_output=True, text=True)
    assert out.stdout.strip() == "[]", out.stdout
