"""The import graph of the packages, read from the source (every import, a function's own
and a type checker's included): no circle anywhere, and the layers one way (vision <-
hardware <- app; app's core never imports its edge: the web edge app/api, and what starts
or drives the station from outside, the command line, the server and the benches)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vision", "hardware", "app")
EDGE = ("app.api", "app.cli", "app.serve", "app.bench")


def _edge(name: str) -> bool:
    return any(name == e or name.startswith(e + ".") for e in EDGE)


def modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def graph() -> dict[str, set[str]]:
    """Each module -> the modules of the packages it imports (``from a import b`` is ``a.b``
    when that is a module, else ``a``)."""
    known = modules()
    edges: dict[str, set[str]] = {}
    for name, path in known.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    targets.add(full if full in known else node.module)
        edges[name] = {t for t in targets if t in known and t != name}
    return edges


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_circle_finder_finds_a_circle():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_itself_round_a_circle():
    edges = graph()
    assert len(edges) > 50  # the walk found the packages
    assert circles(edges) == []


def test_the_layers_import_one_way():
    edges = graph()
    wrong = []
    for name, targets in edges.items():
        for t in targets:
            layer, other = name.split(".")[0], t.split(".")[0]
            if PACKAGES.index(other) > PACKAGES.index(layer):
                wrong.append(f"{name} -> {t}")
            if layer == "app" and not _edge(name) and _edge(t):
                wrong.append(f"{name} -> {t} (the core importing its edge)")
    assert wrong == []
