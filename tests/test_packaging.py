"""The wheel ships every package of the tree.

setuptools installs only the packages that ``pyproject.toml`` lists, so a new
subpackage left out of the list works in the editable install the tests run
on and is missing from a wheel (found when ``driver/protocol/`` became a
package). This compares the list with the folders that hold an ``__init__.py``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {"driver": "idcmm.driver", "calibration": "idcmm.calibration", "daemon": "idcmm.daemon"}


def _packages_in_tree() -> set[str]:
    found = set()
    for folder, package in LAYERS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            found.add(".".join((package, *rel.parts)) if rel.parts else package)
    return found


def test_every_package_folder_is_listed_for_the_wheel() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    assert listed == _packages_in_tree()
    # each listed package resolves to an existing folder through package-dir
    dirs = config["package-dir"]
    for package in listed:
        base = max((p for p in dirs if package == p or package.startswith(p + ".")), key=len)
        folder = ROOT / dirs[base] / Path(*package[len(base) :].strip(".").split(".") or [""])
        assert (folder / "__init__.py").is_file(), package
