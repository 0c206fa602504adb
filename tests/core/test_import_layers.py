"""The import graph of ``headprep`` runs one way and has no circles.

Every module belongs to one layer of :data:`LAYERS` (first = top; a new top-level module
must be placed in one). A module may import modules of its own layer or of a layer below;
an import of a layer above is an upward arrow and fails, and so does any circle (strongly
connected set of modules), whatever the layers. Every ``import`` counts: module level,
inside a function, under ``TYPE_CHECKING`` (an import inside a function that holds a
circle shut is still a circle).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "headprep"

# top first; each entry: the modules / packages of that layer (a package covers its modules)
LAYERS: tuple[tuple[str, ...], ...] = (
    ("headprep.cli", "headprep.__main__"),
    ("headprep.report", "headprep.infer", "headprep.export", "headprep.demo"),
    ("headprep.train",),
    ("headprep.model",),
    ("headprep.pipeline",),
    ("headprep.stages",),
    ("headprep.fit",),
    ("headprep.scan", "headprep.flame", "headprep.imaging"),
    (
        "headprep.geometry",
        "headprep.cache",
        "headprep.artifacts",
        "headprep.config_base",
        "headprep.errors",
        "headprep.out_folder",
        "headprep.tolerances",
        "headprep",
    ),
)


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The module of ``MODULES`` that a dotted name lives in (longest prefix)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str, path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(_resolve(a.name) for a in node.names if a.name.split(".")[0] == "headprep")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "headprep":
                continue
            for alias in node.names:
                full = f"{target}.{alias.name}"
                out.add(full if full in MODULES else _resolve(target))
    out.discard(None)
    out.discard(module)
    return out


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def layer_of(module: str) -> int:
    best, best_len = None, -1
    for i, layer in enumerate(LAYERS):
        for prefix in layer:
            # the root package's own __init__ only: a new top-level module needs a layer
            hit = module == prefix or (prefix != "headprep" and module.startswith(prefix + "."))
            if hit and len(prefix) > best_len:
                best, best_len = i, len(prefix)
    if best is None:
        raise KeyError(module)
    return best


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected sets of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def test_every_module_has_a_layer():
    missing = []
    for m in MODULES:
        try:
            layer_of(m)
        except KeyError:
            missing.append(m)
    assert not missing, f"modules in no layer of LAYERS (add them where they belong): {missing}"


def test_no_upward_imports():
    upward = sorted(
        f"{m} -> {t}" for m, targets in GRAPH.items() for t in targets if layer_of(t) < layer_of(m)
    )
    assert not upward, "imports that run up the layers:\n" + "\n".join(upward)


def test_no_import_circles():
    circles = _cycles(GRAPH)
    assert not circles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in circles)


def test_the_checker_sees_a_circle_and_an_upward_arrow():
    """The checks can fail: a made-up graph with a circle and an upward arrow is caught."""
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert layer_of("headprep.stages.render") > layer_of("headprep.train.stage1")
    assert layer_of("headprep.geometry.frames") == layer_of("headprep.errors")
    with pytest.raises(KeyError):
        layer_of("headprep.some_new_module")


@pytest.mark.parametrize("name", ["headprep.stages.render", "headprep.train.stage1", "headprep.cli"])
def test_the_graph_reads_real_imports(name):
    """A few known arrows are in the graph (the parser is not blind)."""
    assert GRAPH[name], name
