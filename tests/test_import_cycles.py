"""No import circle in the ``hcg`` package, none hidden in a function body.

An AST scan of every module under ``client-py/hcg`` (the generated ``hcg/v1`` stubs excepted)
reads every ``import`` and ``from ... import`` of an ``hcg`` module, at the top of the file, in
function bodies and under ``if TYPE_CHECKING`` alike, and builds two graphs:

- modules: ``a -> b`` when ``a`` imports ``b``. Relative imports are resolved against ``a``'s
  package; ``from hcg.x import y`` is an edge to ``hcg.x.y`` when ``y`` is a submodule, else
  to ``hcg.x`` (its ``__init__``). A package's ``__init__`` is a module like any other
  (``hcg`` itself, ``hcg.train``, ...): ``import hcg`` or ``from hcg import make_vec`` (a
  re-export) is an edge to ``hcg``, whose own imports (``hcg.client``, ``hcg.envs``) are its
  edges, so a circle through a re-export shows as a circle through that ``__init__``. The
  parent packages Python runs on the way to ``hcg.x.y`` are not edges (every module would
  otherwise close a circle with an ``__init__`` that re-exports it).
- units: the top-level parts of ``hcg`` (``hcg.train``, ``hcg.cli``, ``hcg.runtime``, ...;
  nested packages belong to theirs; ``hcg/__init__`` is the unit ``hcg``), ``A -> B`` when a
  module of ``A`` imports one of ``B``; edges inside a unit are ignored.

Either graph with a circle fails the test, naming it. Imports of other modules (torch, ray,
h5py, grpc) are not edges: lazily importing an optional extra stays allowed. Function-level
imports of ``hcg`` modules are allowed only in ``hcg/cli``, whose commands load the extras'
modules (torch, h5py, ray) only when they run.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "client-py" / "hcg"
SKIP = ("v1",)  # generated gRPC stubs
LAZY_ALLOWED = ("hcg.cli",)


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def read_sources(root: Path) -> dict[str, tuple[str, bool]]:
    """Module name -> (source, is a package ``__init__``) for every module under ``root``."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).parts
        if rel[0] in SKIP:
            continue
        out[module_name(path, root)] = (path.read_text(), path.name == "__init__.py")
    return out


def resolve(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute module a (possibly relative) ``from`` names."""
    if level == 0:
        return name or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def imports(
    module: str, source: str, is_package: bool, known: set[str]
) -> Iterable[tuple[str, int, bool]]:
    """(imported hcg module, line, inside a function) for each import in ``source``."""
    tree = ast.parse(source)
    functions = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            functions.update(id(n) for n in ast.walk(node) if n is not node)
    for node in ast.walk(tree):
        lazy = id(node) in functions
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == "hcg" or alias.name.startswith("hcg."):
                    yield alias.name, node.lineno, lazy
        elif isinstance(node, ast.ImportFrom):
            base = resolve(module, is_package, node.level, node.module)
            if base != "hcg" and not base.startswith("hcg."):
                continue
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                yield (sub if sub in known else base), node.lineno, lazy


def unit(module: str) -> str:
    return ".".join(module.split(".")[:2])


def graphs(sources: dict[str, tuple[str, bool]]):
    """The module graph, the unit graph, and every function-level hcg import."""
    known = set(sources)
    modules: dict[str, set[str]] = {m: set() for m in sources}
    units: dict[str, set[str]] = {}
    lazy = []
    for m, (source, is_package) in sources.items():
        for target, line, in_function in imports(m, source, is_package, known):
            if target == m:
                continue
            modules[m].add(target)
            if unit(m) != unit(target):
                units.setdefault(unit(m), set()).add(unit(target))
            if in_function:
                lazy.append((m, line, target))
    return modules, units, lazy


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle per strongly connected component with more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(circle_in(graph, set(component)))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def circle_in(graph: dict[str, set[str]], component: set[str]) -> list[str]:
    """A shortest circle through the component's first node, as a path that ends where it
    starts (breadth-first inside the component)."""
    start = min(component)
    parents = {start: None}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph.get(v, ())):
            if w == start:
                path = [v]
                while parents[path[-1]] is not None:
                    path.append(parents[path[-1]])
                return [start, *reversed(path[:-1]), start] if len(path) > 1 else [start, v, start]
            if w in component and w not in parents:
                parents[w] = v
                queue.append(w)
    return sorted(component)


def describe(found: list[list[str]]) -> str:
    return "\n".join(" -> ".join(c) for c in found)


def components(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every module of each circle's strongly connected component, to name all that take part."""
    out = []
    for circle in cycles(graph):
        reach = {circle[0]}
        frontier = [circle[0]]
        while frontier:
            v = frontier.pop()
            for w in graph.get(v, ()):
                if w not in reach:
                    reach.add(w)
                    frontier.append(w)
        back = {v for v in reach if circle[0] in reach_from(graph, v)}
        out.append(sorted(back | {circle[0]}))
    return out


def reach_from(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, frontier = {start}, [start]
    while frontier:
        for w in graph.get(frontier.pop(), ()):
            if w not in seen:
                seen.add(w)
                frontier.append(w)
    return seen


def test_no_module_circle():
    modules, _, _ = graphs(read_sources(PACKAGE))
    found = cycles(modules)
    assert not found, (
        f"import circles between hcg modules:\n{describe(found)}\n"
        f"each circle's whole component: {components(modules)}"
    )


def test_no_package_circle():
    _, units, _ = graphs(read_sources(PACKAGE))
    found = cycles(units)
    assert not found, (
        f"import circles between hcg's packages:\n{describe(found)}\n"
        f"each circle's whole component: {components(units)}"
    )


def test_function_level_hcg_imports_only_in_the_cli():
    _, _, lazy = graphs(read_sources(PACKAGE))
    hidden = [
        f"{m}:{line} imports {target}"
        for m, line, target in lazy
        if not any(m == p or m.startswith(p + ".") for p in LAZY_ALLOWED)
    ]
    assert not hidden, "hcg imports inside functions (move them to the top):\n" + "\n".join(hidden)


def test_the_scan_finds_circles_hidden_in_function_bodies():
    """The scanner itself: a circle closed by a function-level relative import, one closed
    through a package's re-export, and the package circle they make."""
    sources = {
        "hcg": ("from hcg.b import thing\n", True),
        "hcg.a": ("", True),
        "hcg.a.x": ("from hcg.b import y\n", False),
        "hcg.a.z": ("import numpy\n", False),
        "hcg.b": ("", True),
        "hcg.b.y": ("def f():\n    from ..a import x\n", False),
        "hcg.c": ("import hcg\n", False),
        "hcg.b.w": ("from hcg.c import nothing\n", False),
    }
    modules, units, lazy = graphs(sources)
    assert modules["hcg.b.y"] == {"hcg.a.x"} and modules["hcg.a.x"] == {"hcg.b.y"}
    assert modules["hcg"] == {"hcg.b"} and modules["hcg.a.z"] == set()
    assert lazy == [("hcg.b.y", 2, "hcg.a.x")]
    assert describe(cycles(modules)) == "hcg.a.x -> hcg.b.y -> hcg.a.x"
    assert units["hcg.a"] == {"hcg.b"} and units["hcg.b"] == {"hcg.a", "hcg.c"}
    assert describe(cycles(units)) == "hcg -> hcg.b -> hcg.c -> hcg"
    assert components(units) == [["hcg", "hcg.a", "hcg.b", "hcg.c"]]
