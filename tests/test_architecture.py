"""The package's import graph, read statically from the source: no module may import itself round a cycle.

A cycle makes the import order matter (one side sees the other half-initialised), hides which module is the
lower layer, and forces the late in-function imports that then look like they are needed. The walk reads every
``import`` in every module under service/speechmesh, including the ones inside functions, and resolves relative
imports and ``from package import module`` forms to the module they load.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = "speechmesh"
ROOT = Path(__file__).resolve().parents[1] / "service" / PACKAGE

# Modules allowed to import each other round a cycle, with why. Keep it tiny: each entry is a debt. A cycle is
# let through only when every module in it is listed in one entry.
ALLOWED_CYCLES: dict[frozenset[str], str] = {}


def _module_names(root: Path = ROOT) -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the package (packages by their __init__.py)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The package module that importing ``name`` loads: the name itself, or the nearest enclosing package."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def _imports(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules ``module`` imports anywhere in its source (top level or inside functions)."""
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == PACKAGE or alias.name.startswith(PACKAGE + "."):
                    target = _resolve(alias.name, modules)
                    if target:
                        found.add(target)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = module.split(".") if is_package else module.split(".")[:-1]
                base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if not (base == PACKAGE or base.startswith(PACKAGE + ".")):
                continue
            # `from pkg import name`: name may be a submodule (loads pkg.name) or an attribute of pkg.
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                target = sub if sub in modules else _resolve(base, modules)
                if target:
                    found.add(target)
    found.discard(module)
    return found


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    modules = _module_names(root)
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def tangles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan): the modules caught in cycles."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []
    counter = 0

    def strongconnect(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(comp)

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)

    return components


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle, as a closed path, through each tangle."""
    return [_shortest_cycle(graph, min(comp), comp) for comp in tangles(graph)]


def _shortest_cycle(graph: dict[str, set[str]], start: str, comp: set[str]) -> list[str]:
    """The shortest path start -> ... -> start inside one strongly connected component (breadth first)."""
    previous: dict[str, str] = {}
    frontier = [start]
    seen = {start}
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & comp):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(previous[path[-1]])
                    return [start, *reversed(path[:-1]), start] if v != start else [start, start]
                if w not in seen:
                    seen.add(w)
                    previous[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"no cycle through {start}")


def test_walk_sees_relative_function_level_and_from_package_imports(tmp_path):
    pkg = tmp_path / PACKAGE
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from .sub import b\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("from .. import c\n")
    (pkg / "c.py").write_text("import speechmesh.a\n")
    (pkg / "d.py").write_text("from speechmesh.sub.b import thing\n")
    graph = import_graph(pkg)
    assert graph[f"{PACKAGE}.a"] == {f"{PACKAGE}.sub.b"}
    assert graph[f"{PACKAGE}.sub.b"] == {f"{PACKAGE}.c"}
    assert graph[f"{PACKAGE}.c"] == {f"{PACKAGE}.a"}
    assert graph[f"{PACKAGE}.d"] == {f"{PACKAGE}.sub.b"}
    (cycle,) = find_cycles(graph)
    assert cycle[0] == cycle[-1] and set(cycle) == {f"{PACKAGE}.a", f"{PACKAGE}.sub.b", f"{PACKAGE}.c"}


def test_no_import_cycles():
    graph = import_graph()
    assert len(graph) > 50, "the walk found too few modules: is ROOT right?"
    bad = [comp for comp in tangles(graph) if not any(comp <= allowed for allowed in ALLOWED_CYCLES)]
    report = [
        f"{' -> '.join(_shortest_cycle(graph, min(comp), comp))}  (caught in it: {', '.join(sorted(comp))})"
        for comp in bad
    ]
    assert not bad, "import cycles:\n" + "\n".join(report)


# --- one glTF avatar reader ---------------------------------------------------------------------------------------

GLTF_READER = ROOT / "face" / "avatars.py"


def _reads_gltf(path: Path) -> list[str]:
    """Where a module parses glTF itself: reads ``targetNames`` or spells out the GLB magic number."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get":
            if node.args and isinstance(node.args[0], ast.Constant) and node.args[0].value == "targetNames":
                found.append(f"{path.name}:{node.lineno} reads targetNames")
        elif isinstance(node, ast.Subscript) and isinstance(node.ctx, ast.Load):
            if isinstance(node.slice, ast.Constant) and node.slice.value == "targetNames":
                found.append(f"{path.name}:{node.lineno} reads targetNames")
        elif isinstance(node, ast.Constant) and node.value in (0x46546C67, b"glTF"):
            found.append(f"{path.name}:{node.lineno} parses the GLB header")
    return found


def test_glTF_avatars_are_read_in_one_place():
    """face/avatars.py is the one glTF reader (the importers, CLI, REST and gRPC all go through it); a second
    copy of its container or target-name logic drifts from it, as exporters/avatar.py's once did."""
    assert _reads_gltf(GLTF_READER), "the check no longer sees the reader itself: update it"
    others = [hit for p in sorted(ROOT.rglob("*.py")) if p != GLTF_READER for hit in _reads_gltf(p)]
    assert not others, "glTF parsed outside face/avatars.py:\n" + "\n".join(others)


# --- one bilabial set ---------------------------------------------------------------------------------------------


def _bilabial_literals(path: Path) -> list[str]:
    """Literal collections of exactly the phones P, B and M (a set, list or tuple of strings)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, (ast.Set, ast.List, ast.Tuple)) and node.elts:
            values = [e.value for e in node.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
            if len(values) == len(node.elts) and {v.upper() for v in values} == {"P", "B", "M"}:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return found


def test_the_bilabial_phones_are_defined_once():
    """words.BILABIALS is the one set: the teacher, the closure loss and the metrics once each kept a copy."""
    from speechmesh import lipsync_metrics, words
    from speechmesh.teacher import visemes

    home = ROOT / "words.py"
    assert _bilabial_literals(home), "the check no longer sees words.BILABIALS: update it"
    others = [hit for p in sorted(ROOT.rglob("*.py")) if p != home for hit in _bilabial_literals(p)]
    assert not others, "P/B/M spelt out again (use speechmesh.words.BILABIALS):\n" + "\n".join(others)
    assert visemes.BILABIALS is words.BILABIALS and lipsync_metrics.BILABIALS is words.BILABIALS
