"""The package's structure: no import cycle among its modules (function-local imports count),
and no private name imported from another module (a module boundary in the wrong place)."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "knee_contact"


def _modules() -> dict[str, Path]:
    mods = {}
    for f in PKG.rglob("*.py"):
        parts = f.relative_to(PKG.parent).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return mods


def _imports(mods: dict[str, Path]) -> tuple[dict[str, set[str]], list[str]]:
    """Each module's imports of package modules (anywhere in it), and private names imported."""
    edges: dict[str, set[str]] = {m: set() for m in mods}
    private = []
    for m, f in mods.items():
        here = m.split(".") if f.name == "__init__.py" else m.split(".")[:-1]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                edges[m] |= {a.name for a in node.names if a.name in mods}
            elif isinstance(node, ast.ImportFrom):
                base = here[: len(here) - node.level + 1] if node.level else []
                target = ".".join(base + ([node.module] if node.module else []))
                for a in node.names:
                    if f"{target}.{a.name}" in mods:
                        edges[m].add(f"{target}.{a.name}")
                    elif target in mods:
                        edges[m].add(target)
                        if a.name.startswith("_") and not a.name.startswith("__"):
                            private.append(f"{m} imports {a.name} from {target}")
        edges[m].discard(m)
    return edges, private


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_checker_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_among_the_package_modules():
    edges, _ = _imports(_modules())
    assert sum(map(len, edges.values())) > 50  # the graph was read
    assert _cycles(edges) == []


def test_no_private_name_is_imported_from_another_module():
    _, private = _imports(_modules())
    assert private == []


def _defined_names(mods: dict[str, Path]) -> dict[str, list[str]]:
    """Every class, function, method and module-level constant defined in the package: name ->
    where ('module' or 'module.Class'). Configuration keys (dataclass fields, the YAML's
    vocabulary: ``surrogate6``, ``ros.service6``) are the users' names and not code paths."""
    out: dict[str, list[str]] = {}
    for m, f in mods.items():
        tree = ast.parse(f.read_text())
        for node in tree.body:
            where = m
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                out.setdefault(node.name, []).append(where)
            if isinstance(node, ast.ClassDef):
                for sub in node.body:
                    if isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        out.setdefault(sub.name, []).append(f"{m}.{node.name}")
            if isinstance(node, (ast.Assign, ast.AnnAssign)):
                for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                    if isinstance(t, ast.Name):
                        out.setdefault(t.id, []).append(where)
    return out


def _twins(names: dict[str, list[str]]) -> list[str]:
    """Names ending in 6 beside a planar name, the same without the 6 (``wrench6``/``wrench``,
    ``MODEL_SECTIONS6``/``MODEL_SECTIONS``)."""
    found = []
    for n in names:
        if n.endswith("6") and n[:-1].rstrip("_") in names:
            found.append(f"{n} ({', '.join(names[n])}) beside {n[:-1].rstrip('_')}")
    return sorted(found)


def test_the_twin_checker_finds_a_twin():
    assert _twins({"wrench": ["a"], "wrench6": ["b"], "POSE6": ["c"]}) == ["wrench6 (b) beside wrench"]


def test_no_planar_and_six_dof_twins():
    """One code path for both: where a name ends in 6, no planar name stands beside it."""
    names = _defined_names(_modules())
    assert len(names) > 300  # the package was read
    assert _twins(names) == []
