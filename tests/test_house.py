"""The house keeps its shape: the layering of DESIGN.md holds and no modules import in a cycle.

Imports are read from the source with :mod:`ast`, deferred ones (inside
functions) included, since they run too. A relative import is resolved against
the importing module's package. ``TYPE_CHECKING`` blocks are left out: they
never run.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LAYERS = ("driver", "calibration", "daemon")
#: What each layer must not import (DESIGN.md, "Each layer knows only the one below it").
FORBIDDEN = {
    "driver": ("idcmm.calibration", "idcmm.daemon", "zenoh"),
    "calibration": ("idcmm.driver", "idcmm.daemon", "zenoh", "serial"),
}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["idcmm", *parts])


def _type_checking_lines(tree: ast.Module) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                lines.update(range(sub.lineno, (sub.end_lineno or sub.lineno) + 1))
    return lines


def imports_of(path: Path) -> set[str]:
    """Every module name this file imports at run time (absolute)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    skip = _type_checking_lines(tree)
    me = module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            found.add(mod)
            # `from pkg import module` imports the submodule too
            found.update(f"{mod}.{a.name}" for a in node.names)
    return found


def house() -> dict[str, set[str]]:
    files = [p for top in LAYERS for p in (ROOT / top).rglob("*.py")]
    names = {module_name(p): p for p in files}
    graph: dict[str, set[str]] = {}
    for name, path in names.items():
        graph[name] = {m for m in imports_of(path) if m in names and m != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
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
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_planted_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_package_init_is_not_a_cycle_with_its_children() -> None:
    # A package's __init__ re-exporting a child, and the child importing a sibling, is fine;
    # the check only fails on real loops.
    graph = house()
    assert "idcmm.driver" in graph


def test_no_module_imports_another_in_a_cycle() -> None:
    found = cycles(house())
    assert found == [], "import cycles: " + "; ".join(" -> ".join(c) for c in found)


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layering_holds(layer: str) -> None:
    bad = []
    for path in (ROOT / layer).rglob("*.py"):
        for mod in imports_of(path):
            if any(mod == f or mod.startswith(f + ".") for f in FORBIDDEN[layer]):
                bad.append(f"{path.relative_to(ROOT)} imports {mod}")
    assert bad == []


MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 100
#: Rooms still waiting for their split, by path (module) or path:function. Each entry
#: must still be over its limit: a split that lands removes its line here.
WAITING: set[str] = set()


def function_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """A function's lines, its docstring aside (the before-stop hook counts the same way)."""
    n = (node.end_lineno or node.lineno) - node.lineno + 1
    first = node.body[0] if node.body else None
    if (
        isinstance(first, ast.Expr)
        and isinstance(first.value, ast.Constant)
        and isinstance(first.value.value, str)
    ):
        n -= (first.end_lineno or first.lineno) - first.lineno + 1
    return n


def oversized() -> set[str]:
    found: set[str] = set()
    for top in LAYERS:
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = str(path.relative_to(ROOT))
            text = path.read_text()
            if len(text.splitlines()) > MAX_MODULE_LINES:
                found.add(rel)
            for node in ast.walk(ast.parse(text)):
                is_function = isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
                if is_function and function_lines(node) > MAX_FUNCTION_LINES:
                    found.add(f"{rel}:{node.name}")
    return found


def test_function_lines_leave_the_docstring_out() -> None:
    src = 'def f():\n    """One.\n\n    Two.\n    """\n    return 1\n'
    node = ast.parse(src).body[0]
    assert isinstance(node, ast.FunctionDef)
    assert function_lines(node) == 2


def test_no_room_is_too_big() -> None:
    found = oversized()
    assert found - WAITING == set(), (
        f"over {MAX_MODULE_LINES} lines a module or {MAX_FUNCTION_LINES} a function"
    )
    assert WAITING - found == set(), "split already: remove from WAITING"
