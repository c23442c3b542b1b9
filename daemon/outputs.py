"""Output files: one rule for every command, checked before any work starts.

* A file that exists is refused unless the command is given ``--overwrite``;
  replacing one keeps the old file beside it as ``NAME.bak`` (one
  generation), so no result is ever lost to a repeated command line.
* The path is checked before the work (a half-hour session, a solve, a
  capture), without creating anything: a folder named as a file, a parent
  that is missing or is a file, no permission. The refusal is one line naming
  the flag and the path (:class:`OutputError`, exit 2).

``check_plot`` also checks the plotting library and the image format.
"""

from __future__ import annotations

import os
from pathlib import Path

from idcmm.calibration.fileio import atomic_write_bytes
from idcmm.daemon.errors import UsageError

BACKUP_SUFFIX = ".bak"


class OutputError(UsageError):
    """An output path that cannot be written; the message names the flag and the path."""


def _nearest_existing(folder: Path) -> Path:
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return folder


def check_folder(flag: str, folder: Path, path: Path) -> None:
    """``folder`` (the parent of ``path``) must be a folder this process can write in."""
    if folder.is_dir():
        if not os.access(folder, os.W_OK | os.X_OK):
            raise OutputError(
                f"{flag} {path}: cannot write in the folder {folder} (permission denied)"
            )
        return
    existing = _nearest_existing(folder)
    if existing.exists() and not existing.is_dir():
        raise OutputError(f"{flag} {path}: {existing} is a file, not a folder")
    raise OutputError(f"{flag} {path}: the folder {folder} does not exist")


def check_output(flag: str, path: str | Path, *, overwrite: bool) -> Path:
    """``path`` as a file this process can create, or (``overwrite``) replace; else
    :class:`OutputError`.

    Missing parent folders count as an error: a typo in a folder name is far
    likelier than a wish for new folders.
    """
    p = Path(path)
    if str(path) == "" or p.name in ("", ".", ".."):
        raise OutputError(f"{flag} {path!r}: expected a file name")
    check_folder(flag, p.parent if str(p.parent) else Path("."), p)
    if p.is_dir():
        raise OutputError(f"{flag} {p}: is a folder, expected a file name")
    if p.exists():
        if not overwrite:
            raise OutputError(
                f"{flag} {p}: exists; choose another name, or --overwrite to replace it "
                f"(the old one is kept as {p.name}{BACKUP_SUFFIX})"
            )
        if not os.access(p, os.W_OK):
            raise OutputError(f"{flag} {p}: exists and cannot be replaced (permission denied)")
    return p


def check_output_folder(flag: str, path: str | Path) -> Path:
    """``path`` as a folder to write files into: an existing folder, or one whose parent
    is a writable folder (it is made when the work starts)."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise OutputError(f"{flag} {p}: exists and is not a folder")
        check_folder(flag, p, p / "x")
        return p
    check_folder(flag, p.parent if str(p.parent) else Path("."), p)
    return p


def keep_backup(path: str | Path) -> Path | None:
    """Before ``path`` is replaced: its current content as ``NAME.bak`` (written atomically;
    the older ``.bak`` goes). Returns the backup, or None when there was nothing to keep."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        return None
    backup = p.with_name(p.name + BACKUP_SUFFIX)
    atomic_write_bytes(backup, data)
    return backup


def check_plot(flag: str, path: str | Path, *, overwrite: bool = True) -> Path:
    """:func:`check_output`, and matplotlib installed and able to write that format."""
    p = check_output(flag, path, overwrite=overwrite)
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
