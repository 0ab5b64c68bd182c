"""The package's layering, a contract checked on the source.

``LAYERS`` lists the layers of :mod:`solver` from the bottom up; the names on one line are independent
layers of the same height. The rules, with imports inside functions counted like any other (none may dodge a
rule):

* a module imports only modules of its own layer and of the layers below, never one above and never an
  independent layer of the same height;
* no two modules import each other, directly or round a cycle;
* every module of ``solver`` is in a layer (a new subpackage must be placed);
* modules of ``solver`` import each other at module level only: an import inside a function is for an
  optional or heavy third-party package, never a way round the order of imports;
* ``solver`` (the physics and geometry) never imports ``snagstudio`` (the app, the command line, files).

``solver/__init__.py`` (the public API) stands above all layers and may import any of them.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOLVER = ROOT / "solver"

# bottom first; "a | b": independent layers of one height (they may not import each other). A layer is a
# subpackage of solver/ or a module at its top.
LAYERS = [
    "backend",  # which compiled extension runs (solver/_ckernels, solver/_cgeometry)
    "model",  # material, weave, snags, mesh, elements
    "numerics",  # kernels, assembly, sparse factorization
    "morph | geometry",  # the self-morphing solve; closest points, targets, registration, smoothing
    "measure",  # deviation from a target, curvature
    "design",  # inverse design: fitness, searches, executors
]
# modules still at the top of solver/ and the layer they belong to
FLAT: dict[str, str] = {}


def _modules() -> dict[str, Path]:
    """Dotted name (below ``solver``) of every module of the package: ``model.weave``, ``morph`` (a package's
    ``__init__``), ``backend``; the package's own ``__init__`` is ``""``."""
    out = {}
    for p in SOLVER.rglob("*.py"):
        parts = list(p.relative_to(SOLVER).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _resolve(name: str, mods: dict[str, Path]) -> str | None:
    """The longest module of ``mods`` that the dotted ``name`` (below ``solver``) is or lies in."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in mods:
            return ".".join(parts[:k])
    return None


def _imports(path: Path, mods: dict[str, Path] | None = None) -> set[str]:
    """What ``path`` imports anywhere in it (module level, functions, classes): top-level package names
    (``numpy``, ``snagstudio``) and ``solver.<module>`` for the modules of ``solver`` (``mods``)."""
    mods = _modules() if mods is None else mods
    parts = path.parts
    top = max((i for i, part in enumerate(parts[:-1]) if part == "solver"), default=len(parts) - 1)
    pkg = list(parts[top:-1])  # ["solver", "model"] for solver/model/mesh.py
    out: set[str] = set()

    def add(full: str):
        parts = full.split(".")
        out.add(parts[0])
        if parts[0] == "solver" and len(parts) > 1:
            m = _resolve(".".join(parts[1:]), mods)
            out.add("solver." + (m if m is not None else ".".join(parts[1:])))

    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                add(a.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            else:
                up = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(up + ([node.module] if node.module else []))
            if not base:
                continue
            # `from solver.model import weave` imports solver.model.weave; `from .mesh import X` the module
            for a in node.names:
                full = base + "." + a.name
                sub = full.split(".", 1)[1] if full.startswith("solver.") else None
                add(full if sub is not None and sub in mods else base)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: {i.split(".", 1)[1] for i in _imports(p, mods) if i.startswith("solver.")} & set(mods) - {m, ""} for m, p in mods.items()}


def _layer(module: str) -> tuple[int, str] | None:
    """(height, layer name) of a module of ``solver``, or None for one in no layer."""
    top = module.split(".")[0]
    top = FLAT.get(top, top)
    for k, line in enumerate(LAYERS):
        if top in [x.strip() for x in line.split("|")]:
            return k, top
    return None


def _cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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


def _violations(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for m, deps in sorted(graph.items()):
        lm = _layer(m)
        for d in sorted(deps):
            ld = _layer(d)
            if lm is None or ld is None:
                continue
            if ld[0] > lm[0]:
                bad.append(f"solver.{m} (layer {lm[1]}) imports solver.{d} of the higher layer {ld[1]}")
            elif ld[0] == lm[0] and ld[1] != lm[1]:
                bad.append(f"solver.{m} (layer {lm[1]}) imports solver.{d} of the independent layer {ld[1]}")
    return bad


def _lazy_solver_imports(path: Path) -> list[int]:
    """Lines of ``path`` where a function imports a module of ``solver``."""
    out = []

    def walk(node, inside):
        for c in ast.iter_child_nodes(node):
            if inside and isinstance(c, ast.ImportFrom) and (c.level or (c.module or "").split(".")[0] == "solver"):
                out.append(c.lineno)
            elif inside and isinstance(c, ast.Import) and any(a.name.split(".")[0] == "solver" for a in c.names):
                out.append(c.lineno)
            walk(c, inside or isinstance(c, (ast.FunctionDef, ast.AsyncFunctionDef)))

    walk(ast.parse(path.read_text()), False)
    return out


def test_every_module_is_in_a_layer():
    unplaced = sorted(m for m in _modules() if m and _layer(m) is None)
    assert not unplaced, f"modules in no layer of LAYERS: {unplaced}"


def test_every_subpackage_is_a_package():
    # setuptools' find_packages (pyproject.toml) installs only folders with an __init__.py
    missing = sorted(
        str(d.relative_to(ROOT)) for d in SOLVER.rglob("*") if d.is_dir() and any(d.glob("*.py")) and not (d / "__init__.py").exists()
    )
    assert not missing, f"folders of solver without __init__.py: {missing}"


def test_imports_run_down_the_layers():
    bad = _violations(_graph())
    assert not bad, "\n".join(bad)


def test_no_import_cycles_in_solver():
    found = _cycles(_graph())
    assert found == [], found


def test_solver_modules_import_each_other_at_module_level():
    bad = {str(p.relative_to(ROOT)): lines for p in SOLVER.rglob("*.py") if (lines := _lazy_solver_imports(p))}
    assert not bad, f"imports of solver modules inside functions (file: lines): {bad}"


def test_solver_never_imports_the_app_or_the_command_line():
    bad = sorted(str(p.relative_to(ROOT)) for p in SOLVER.rglob("*.py") if "snagstudio" in _imports(p))
    assert not bad, f"solver modules importing snagstudio: {bad}"


def test_the_checker_sees_what_it_must(tmp_path):
    """The checker catches imports inside functions, relative imports from a subpackage, a module imported as
    a name of its package, an upward import, an import between independent layers and a cycle."""
    pkg = tmp_path / "solver"
    (pkg / "model").mkdir(parents=True)
    (pkg / "geometry").mkdir()
    (pkg / "morph").mkdir()
    for p in (
        pkg / "__init__.py",
        pkg / "model" / "__init__.py",
        pkg / "geometry" / "__init__.py",
        pkg / "morph" / "__init__.py",
        pkg / "backend.py",
        pkg / "geometry" / "target.py",
    ):
        p.write_text("")
    f = pkg / "model" / "a.py"
    f.write_text("def g():\n    from ..geometry import target\n    from .. import backend\n    import snagstudio.cli\n")
    (pkg / "model" / "b.py").write_text("")
    mods = {
        "": pkg / "__init__.py",
        "model": pkg / "model" / "__init__.py",
        "model.a": f,
        "model.b": pkg / "model" / "b.py",
        "geometry": pkg / "geometry" / "__init__.py",
        "geometry.target": pkg / "geometry" / "target.py",
        "backend": pkg / "backend.py",
        "morph": pkg / "morph" / "__init__.py",
    }
    assert {"solver.geometry.target", "solver.backend", "snagstudio"} <= _imports(f, mods)
    assert "solver.model.b" in _imports(_write(pkg / "model" / "c.py", "from solver.model import b\n"), mods)
    assert _violations({"model.a": {"geometry.target", "backend"}}) == [
        "solver.model.a (layer model) imports solver.geometry.target of the higher layer geometry"
    ]
    assert _violations({"morph.x": {"geometry.target"}}) == [
        "solver.morph.x (layer morph) imports solver.geometry.target of the independent layer geometry"
    ]
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [{"a", "b"}]
    assert _lazy_solver_imports(f) == [2, 3]


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path
