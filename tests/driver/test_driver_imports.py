"""What the driver's rooms keep apart, beyond the house's rules (``tests/test_house.py``).

The house test follows the imports that run; these also look at the type
checker's (a cycle only ``TYPE_CHECKING`` follows is still two modules that
each need the other to be read), and at what importing the values costs.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

DRIVER = Path(__file__).resolve().parents[2] / "driver"


def _imported_names(path: Path) -> set[str]:
    """Every module name ``path`` mentions in an import, ``TYPE_CHECKING`` blocks included."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            found.add("." * node.level + (node.module or ""))
    return found


def test_the_readers_and_the_faults_know_nothing_of_who_uses_them() -> None:
    # the two cycles issue 20 found: readers that wrote a Connection's privates, and a
    # FaultInjector that called the emulator's methods by name
    assert "._connection" not in _imported_names(DRIVER / "protocol" / "_readers.py")
    assert "._emulator" not in _imported_names(DRIVER / "emulator" / "_faults.py")
    assert _imported_names(DRIVER / "emulator" / "_faults.py") <= {
        "__future__",
        "enum",
        "random",
        "time",
        "collections.abc",
        "typing",
    }


def test_the_values_the_codec_and_the_memory_line_need_no_pyserial() -> None:
    code = (
        "import sys\n"
        "import idcmm.driver.readings, idcmm.driver.protocol, idcmm.driver.memory\n"
        "import idcmm.driver.plausibility, idcmm.driver.stream, idcmm.driver.signon\n"
        "print('serial' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
