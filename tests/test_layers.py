"""The library's layers run one way (issue 19): every import of every facejax module, including imports
inside functions, points down or sideways in this order, there are no import cycles, and no module
reaches into another module's private names."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "facejax"

# Bottom to top. The top-level utilities (atomic writes, shared checks, checkpoints, the training loop)
# know no layer, so every layer may use them.
LAYERS = ("core", "nn", "geometry", "render", "models", "retarget", "data", "synth", "app")
CORE = {"facejax", "facejax.atomic", "facejax.checks", "facejax.io", "facejax.train"}
APP = {"facejax.cli", "facejax.demo", "facejax.__main__"}


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(ROOT.rglob("*.py")):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


MODULES = _modules()


def layer(module: str) -> str:
    if module in CORE:
        return "core"
    if module in APP:
        return "app"
    part = module.split(".")[1]
    assert part in LAYERS, f"{module} is in no layer: add its package to LAYERS in this test"
    return part


def _resolve(module: str, is_pkg: bool, node) -> list[str]:
    """The facejax modules an import statement loads (the deepest existing module of each name)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            pkg = module.split(".") if is_pkg else module.split(".")[:-1]
            pkg = pkg[:len(pkg) - (node.level - 1)]
            base = ".".join(pkg + ([node.module] if node.module else []))
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
    out = []
    for n in names:
        while n and n not in MODULES:
            n = n.rpartition(".")[0]
        if n.startswith("facejax"):
            out.append(n)
    return out


def _imports() -> dict[str, set[str]]:
    edges = {}
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text(), str(path))
        found = set()
        for node in ast.walk(tree):                     # ast.walk sees imports inside functions too
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                found.update(_resolve(name, path.name == "__init__.py", node))
        found.discard(name)
        edges[name] = found
    return edges


@pytest.fixture(scope="module")
def edges() -> dict[str, set[str]]:
    """The import graph of the library, parsed once for the tests that read it (not at import time)."""
    return _imports()


def test_the_walk_sees_the_library(edges):
    # Guards the test itself: the walk finds the layers and resolves relative and nested imports.
    assert {layer(m) for m in MODULES} == set(LAYERS)
    assert "facejax.geometry.mesh" in edges["facejax.geometry.laplacian"]
    assert "facejax.models.sdfm" in edges["facejax.synth.training_data"]


def test_imports_follow_the_layer_order(edges):
    rank = {name: i for i, name in enumerate(LAYERS)}
    bad = sorted(f"{m} ({layer(m)}) imports {t} ({layer(t)})"
                 for m, ts in edges.items() for t in ts if rank[layer(t)] > rank[layer(m)])
    assert not bad, "imports against the layer order:\n" + "\n".join(bad)


def test_general_layers_know_no_face_model(edges):
    bad = sorted(f"{m} imports {t}" for m, ts in edges.items() if layer(m) in ("geometry", "render", "models", "retarget")
                 for t in ts if layer(t) in ("data", "synth"))
    assert not bad, "\n".join(bad)


def test_retarget_uses_geometry_only(edges):
    bad = sorted(f"{m} imports {t}" for m, ts in edges.items() if layer(m) == "retarget"
                 for t in ts if layer(t) not in ("core", "nn", "geometry", "retarget"))
    assert not bad, "\n".join(bad)


def test_no_import_cycles(edges):
    # Tarjan's strongly connected components over the module graph.
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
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
                cycles.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def _private_uses(name: str, path: Path) -> list[str]:
    """``from facejax.x import _y`` and ``alias._y`` on an imported facejax module, where ``_y`` is not a
    private submodule (``geometry/_igl.py`` is a package's own adapter, meant for its siblings)."""
    tree = ast.parse(path.read_text(), str(path))
    aliases, out = {}, []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            targets = _resolve(name, path.name == "__init__.py", node)
            for a, t in zip(node.names, targets):
                if t in MODULES and t.rpartition(".")[2] == a.name:       # imported a module
                    aliases[a.asname or a.name] = t
                elif a.name.startswith("_") and t != name:
                    out.append(f"{name}: from {t} import {a.name}")
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.asname and a.name in MODULES:
                    aliases[a.asname] = a.name
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and node.attr.startswith("_") and not node.attr.startswith("__")):
            target = aliases[node.value.id]
            if f"{target}.{node.attr}" not in MODULES:
                out.append(f"{name}: {target}.{node.attr}")
    return out


def test_no_module_calls_another_modules_private_names():
    bad = sorted(u for name, path in MODULES.items() for u in _private_uses(name, path))
    assert not bad, "private names used across modules (make them public where they belong):\n" + "\n".join(bad)


@pytest.mark.parametrize("source, expected", [
    ("from facejax.geometry import rigid\nrigid._procrustes(1)", ["m: facejax.geometry.rigid._procrustes"]),
    ("from facejax.geometry.rigid import _procrustes", ["m: from facejax.geometry.rigid import _procrustes"]),
    ("from facejax.geometry import _igl\n_igl.cotmatrix(1)", []),
])
def test_private_name_detector(tmp_path, source, expected):
    p = tmp_path / "m.py"
    p.write_text(source)
    assert _private_uses("m", p) == expected
