"""The package's import graph: no circles, and dependencies point one way
(service -> jobs -> engine). Every import counts, function-local ones included, since a
circle hidden behind a local import is still a circle."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = {"engine": "gimbal_mc.engine", "jobs": "gimbal_mc.jobs", "service": "gimbal_mc.service"}
LAYER = {"gimbal_mc.engine": 0, "gimbal_mc.jobs": 1, "gimbal_mc.service": 2}


def modules() -> dict[str, Path]:
    out = {}
    for folder, package in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([package, *parts])] = path
    return out


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The gimbal_mc modules ``name`` imports (``from X import y`` counts X.y when that is
    a module, else X)."""
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imports_of(name, path, known) for name, path in mods.items()}


def _package_of(module: str) -> str:
    return ".".join(module.split(".")[:2])


def test_no_import_circles():
    g = graph()
    # a package's __init__ re-exporting its own modules is not a circle between modules
    edges = {m: {t for t in ts if not (t == _package_of(m) or (m == _package_of(m) and t.startswith(m + ".")))}
             for m, ts in g.items()}
    index, low, stack, on, circles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    assert circles == [], f"import circles: {circles}"


def test_dependencies_point_one_way():
    wrong = [(m, t) for m, ts in graph().items() for t in ts
             if LAYER[_package_of(t)] > LAYER[_package_of(m)]]
    assert wrong == [], f"imports against service -> jobs -> engine: {wrong}"
