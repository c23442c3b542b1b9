"""File errors, atomic writes and JSON-safe values, shared by every file the project writes.

A bad file is refused with its name, the field path and what was expected
(:class:`FileFormatError`); a file that matters is written to a temporary
file, fsynced and renamed, so a crash leaves the old file or the new one.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from pathlib import Path
from typing import Any

from pydantic import ValidationError


class FileFormatError(ValueError):
    """A file that idcmm refuses to use, with where and why.

    ``problems`` is a list of ``(field_path, reason)``; ``line`` is set for
    line-oriented files (sessions).
    """

    def __init__(
        self, path: str | Path, problems: list[tuple[str, str]], *, line: int | None = None
    ) -> None:
        self.path = str(path)
        self.problems = problems
        self.line = line
        where = f"{self.path}:{line}" if line is not None else self.path
        text = "; ".join(f"{field}: {reason}" if field else reason for field, reason in problems)
        super().__init__(f"{where}: {text}")


def _field_path(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def problems_from(error: ValidationError) -> list[tuple[str, str]]:
    """Turn a pydantic error into ``(field path, reason)`` pairs a user can act on."""
    out = []
    for e in error.errors(include_url=False):
        loc = tuple(p for p in e["loc"] if not (isinstance(p, str) and p.startswith("function-")))
        reason = e["msg"]
        if "input" in e and e["type"] not in ("missing", "json_invalid"):
            shown = repr(e["input"])
            reason += f" (got {shown if len(shown) <= 60 else shown[:57] + '...'})"
        out.append((_field_path(loc), reason))
    return out


def declared_format(text: str | bytes) -> str | None:
    """The ``format`` a JSON document (or a JSON-lines file's header) declares
    (``idcmm-frame/1`` …), or None: how a reader tells a file of another kind (a frame
    given as a calibration) from a broken one."""
    raw = text.encode() if isinstance(text, str) else text
    for candidate in (raw, raw.split(b"\n", 1)[0]):
        try:
            doc = json.loads(candidate)
        except ValueError:
            continue
        declared = doc.get("format") if isinstance(doc, dict) else None
        return declared if isinstance(declared, str) else None
    return None


def atomic_write_text(path: str | Path, text: str) -> None:
    """Replace ``path`` by ``text`` so that a crash leaves either the old or the new file."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` so that a crash leaves either the old or the new file.

    An error names ``path``, never the temporary file next to it.
    """
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    # One fixed temporary name per target: a writer killed mid-write leaves at
    # most this one file, which the next write reuses.
    tmp = folder / f".{target.name}.tmp"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(target)) from exc
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.filename == str(tmp):
            raise OSError(exc.errno, exc.strerror, str(target)) from exc
        raise
    fsync_directory(folder)


def fsync_directory(folder: Path) -> None:
    """Make a rename in ``folder`` durable (no-op where directories cannot be opened)."""
    try:
        dfd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


def jsonable(obj: Any) -> Any:
    """Plain JSON types only: numpy scalars and arrays converted, tuples listed, NaN to None.

    Duck-typed (``tolist``, ``item``), so that this module needs no numpy.
    """
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist") and hasattr(obj, "shape"):  # an array (or a numpy scalar)
        return jsonable(obj.tolist())
    if hasattr(obj, "item") and not isinstance(obj, str | bytes):
        return jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
