"""Output paths checked before any work starts, so that bench work is never lost to a typo.

A calibration session takes the technician half an hour; a report that cannot
be written at its end must be refused before the first prompt, in one line
that names the flag and the path. ``check_output`` checks that a file can be
created (or replaced) at a path without creating it; ``check_plot`` also
checks the plotting library and the image format.
"""

from __future__ import annotations

import os
from pathlib import Path


class OutputError(ValueError):
    """An output path that cannot be written; the message names the flag and the path."""


def check_output(flag: str, path: str | Path, *, exclusive: bool = False) -> Path:
    """``path`` as a file this process can create or replace; raises :class:`OutputError`.

    ``exclusive``: the file must not exist yet (a new session never replaces one).
    Missing parent folders count as an error: a typo in a folder name is far
    likelier than a wish for new folders.
    """
    p = Path(path)
    if str(path) == "" or p.name in ("", ".", ".."):
        raise OutputError(f"{flag} {path!r}: expected a file name")
    if p.is_dir():
        raise OutputError(f"{flag} {p}: is a folder, expected a file name")
    if p.exists():
        if exclusive:
            raise OutputError(f"{flag} {p}: exists already")
        if not os.access(p, os.W_OK):
            raise OutputError(f"{flag} {p}: exists and cannot be replaced (permission denied)")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.exists():
        raise OutputError(f"{flag} {p}: the folder {parent} does not exist")
    if not parent.is_dir():
        raise OutputError(f"{flag} {p}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{flag} {p}: cannot write in the folder {parent} (permission denied)")
    return p


def check_plot(flag: str, path: str | Path) -> Path:
    """:func:`check_output`, and matplotlib installed and able to write that format."""
    p = check_output(flag, path)
    try:
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
    except ImportError:
        raise OutputError(
            f"{flag} needs matplotlib, which is not installed: the plot extra, "
            "pip install '.[plot]' in the idcmm checkout"
        ) from None
    kinds = FigureCanvasAgg.get_supported_filetypes()
    suffix = p.suffix.lower().lstrip(".")
    if suffix not in kinds:
        raise OutputError(
            f"{flag} {p}: cannot draw a {p.suffix or 'file without extension'}; "
            f"name a .png, .svg or .pdf file (any of {', '.join(sorted(kinds))})"
        )
    return p
