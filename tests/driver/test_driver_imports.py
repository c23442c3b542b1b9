"""The driver's modules import downwards only: no cycle, no upper layer, no pyserial in its values.

Every import counts, deferred ones and those under ``TYPE_CHECKING`` too (a
cycle that only the type checker follows is still two modules that each need
the other to be understood).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

DRIVER = Path(__file__).resolve().parents[2] / "driver"


def _module(path: Path) -> str:
    rel = path.relative_to(DRIVER).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(("idcmm.driver", *parts))


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, relative imports resolved (``from . import x`` as ``.x``)."""
    name = _module(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")
                up = up[: len(up) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


def _graph() -> dict[str, set[str]]:
    modules = {_module(p): p for p in DRIVER.rglob("*.py")}
    return {m: {i for i in _imports(p) if i in modules and i != m} for m, p in modules.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (a package's ``__init__`` aside), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if graph.get(n) is None:
                continue
            if state.get(n) == 1:
                return [*stack[stack.index(n) :], n]
            if n not in state and (found := visit(n)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_no_module_of_the_driver_imports_another_in_a_cycle() -> None:
    graph = _graph()
    # a package's __init__ re-exports its modules: importing the package is importing them
    graph = {
        m: {n for n in deps if not (m.startswith(n + ".") and n != m)} for m, deps in graph.items()
    }
    assert _cycle(graph) is None
    # the two cycles the read state and the submitted faults removed
    assert "idcmm.driver.protocol._connection" not in graph["idcmm.driver.protocol._readers"]
    assert "idcmm.driver.emulator._emulator" not in graph["idcmm.driver.emulator._faults"]


def test_a_cycle_is_found_when_there_is_one() -> None:
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_the_driver_imports_no_upper_layer() -> None:
    for path in DRIVER.rglob("*.py"):
        upper = {i for i in _imports(path) if i.startswith(("idcmm.calibration", "idcmm.daemon"))}
        assert not upper, f"{path.relative_to(DRIVER)} imports {sorted(upper)}"


def test_the_values_the_codec_and_the_memory_line_need_no_pyserial() -> None:
    code = (
        "import sys\n"
        "import idcmm.driver.readings, idcmm.driver.protocol, idcmm.driver.memory\n"
        "import idcmm.driver.plausibility, idcmm.driver.stream\n"
        "print('serial' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
