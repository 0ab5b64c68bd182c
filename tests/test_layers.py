"""The package's layering, checked on the source (imports inside functions count: none may dodge a rule).

* ``solver`` (the physics and geometry) never imports ``snagstudio`` (the app, the command line, files).
* Inside ``solver`` no two modules import each other, directly or round a cycle, except
  ``deviation`` <-> ``registration``: ``deviation.deviation(register=True)`` registers the shape first, and
  registration's searches use ``deviation``'s closest-point structures. Splitting ``deviation.py`` into the
  closest-point structures and the measures removes it; any other cycle fails this test.
* The model (material, weave, weaves3d, ribbons, snags, mesh, elements) imports only the model and the compiled
  kernels' layer (``backend``, ``kernels``).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOLVER = ROOT / "solver"
MODEL = {"material", "weave", "weaves3d", "ribbons", "snags", "mesh", "elements"}
KERNELS = {"backend", "kernels"}
KNOWN_CYCLES = [{"deviation", "registration"}]


def _imports(path: Path) -> set[str]:
    """Top-level package names and ``solver`` modules that ``path`` imports anywhere in it."""
    out: set[str] = set()
    pkg = path.parent.name
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                out.add(parts[0])
                if parts[0] == "solver" and len(parts) > 1:
                    out.add("solver." + parts[1])
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module:
                parts = node.module.split(".")
                out.add(parts[0])
                if parts[0] == "solver":
                    out |= {"solver." + (parts[1] if len(parts) > 1 else a.name) for a in node.names}
            elif node.level == 1 and pkg == "solver":
                if node.module:
                    out.add("solver." + node.module.split(".")[0])
                else:
                    out |= {"solver." + a.name for a in node.names}
    return out


def _solver_graph() -> dict[str, set[str]]:
    mods = {p.stem for p in SOLVER.glob("*.py")}
    return {p.stem: {m.split(".", 1)[1] for m in _imports(p) if m.startswith("solver.")} & mods - {p.stem}
            for p in SOLVER.glob("*.py")}


def _cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_solver_never_imports_the_app_or_the_command_line():
    bad = {p.name for p in SOLVER.glob("*.py") if "snagstudio" in _imports(p)}
    assert not bad, f"solver modules importing snagstudio: {sorted(bad)}"


def test_no_import_cycles_in_solver():
    found = _cycles(_solver_graph())
    assert [c for c in found if c not in KNOWN_CYCLES] == [], found


def test_the_model_imports_only_the_model_and_the_kernels():
    graph = _solver_graph()
    bad = {m: sorted(graph[m] - MODEL - KERNELS) for m in MODEL if graph[m] - MODEL - KERNELS}
    assert not bad, bad


def test_the_checker_sees_imports_inside_functions(tmp_path):
    (tmp_path / "solver").mkdir()
    f = tmp_path / "solver" / "a.py"
    f.write_text("def g():\n    from .b import c\n    import snagstudio.cli\n")
    assert {"solver.b", "snagstudio"} <= _imports(f)
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [{"a", "b"}]
