"""Point files: what ``idcmmd capture`` writes and ``frame``/``fit`` read.

The format follows the file's extension:

* ``.csv``: ``#`` comment lines (what was captured, how), then a header row
  ``n,t_ns,kind,pedal,x_mm,y_mm,z_mm,ax,ay,az,std_mm,samples,ux_mm,uy_mm,uz_mm,
  j1_deg,...,j5_deg`` and one row a point (``ux_mm...`` empty when the point
  has no uncertainty); any CSV with ``x_mm,y_mm,z_mm`` (and ``ax,ay,az``
  where a direction is needed) is read back;
* ``.xyz``: ``#`` comments, then ``x y z ax ay az`` per line, each followed
  by a comment ``# joint_deg j1 ... j5 [u_mm ux uy uz]``;
* ``.ply``: ASCII PLY with the stylus direction as the normal (``nx ny nz``)
  and the joint readings as the vertex properties ``j1_deg ... j5_deg`` (a
  PLY body has no comments); the vertex count in the header is padded to a
  fixed width and rewritten in place after every point, so the file is a
  complete PLY at every moment;
* ``.jsonl``: a first line ``{"idcmm_points": 1, ...}`` (the comments), then
  one JSON object a point, with ``joint_deg``, ``u_mm`` and the 3×3
  ``cov_mm2`` (or ``u_note``: why there is no uncertainty).

The joint readings make a capture re-processable with another calibration
(``idcmmd reprocess``, :mod:`.readings`).

Every point is flushed and fsynced before :meth:`PointWriter.add` returns:
whatever happens next (Ctrl-C, a crash, the power), the file holds every
point the operator was shown, and no half line.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from idcmm.calibration.fileio import FileFormatError

FORMATS = (".csv", ".xyz", ".ply", ".jsonl")
#: The joint readings' and the uncertainties' columns of a CSV capture.
JOINT_COLUMNS = ("j1_deg", "j2_deg", "j3_deg", "j4_deg", "j5_deg")
U_COLUMNS = ("ux_mm", "uy_mm", "uz_mm")
CSV_COLUMNS = (
    "n",
    "t_ns",
    "kind",
    "pedal",
    "x_mm",
    "y_mm",
    "z_mm",
    "ax",
    "ay",
    "az",
    "std_mm",
    "samples",
    *U_COLUMNS,
    *JOINT_COLUMNS,
)
#: Width of the PLY vertex count, rewritten in place as points arrive.
PLY_COUNT_WIDTH = 10


class PointKind(StrEnum):
    """How a captured point was taken (the ``kind`` column)."""

    PRESS = "press"  # a still pedal press
    SCAN = "scan"  # a step of --auto-mm while a pedal is held


@dataclass(frozen=True)
class CapturedPoint:
    """One point as written: where, the stylus direction, how it was taken."""

    n: int
    t_ns: int
    kind: str  # a PointKind when captured live; a re-processed file's own kind
    pedal: str
    tip_mm: tuple[float, float, float]
    axis: tuple[float, float, float]
    std_mm: float  # the 3-D scatter of the still samples (0 for a scan point)
    samples: int
    joint_deg: tuple[float, ...] | None = None  # the readings the point was made of
    u_mm: tuple[float, float, float] | None = None  # standard uncertainty per axis
    cov_mm2: tuple[tuple[float, float, float], ...] | None = None  # its 3×3 covariance
    u_note: str | None = None  # why there is no u_mm, when there is none


@dataclass
class PointSet:
    """Points read from a file; ``axes`` is None when the file has no directions."""

    path: Path
    xyz_mm: NDArray[np.float64]
    axes: NDArray[np.float64] | None
    comments: dict[str, str] = field(default_factory=dict)

    def require_axes(self, why: str) -> NDArray[np.float64]:
        if self.axes is None:
            raise FileFormatError(self.path, [("ax,ay,az", f"stylus directions needed {why}")])
        return self.axes


def format_of(path: str | Path) -> str:
    """The extension that picks the format; a ValueError names the known ones."""
    ext = Path(path).suffix.lower()
    if ext not in FORMATS:
        raise ValueError(
            f"{path}: unknown point format {ext or '(none)'!r}; use {', '.join(FORMATS)}"
        )
    return ext


def _num(v: float) -> str:
    return f"{v:.4f}"


def _dir(v: float) -> str:
    return f"{v:.7f}"


def _deg(v: float) -> str:
    return f"{v:.5f}"


def _u(v: float) -> str:
    return f"{v:.6f}"


def _header(ext: str, comments: dict[str, str]) -> tuple[str, int]:
    """A file's header, and where a PLY's vertex count starts in it (bytes; -1: none)."""
    if ext == ".jsonl":
        return json.dumps({"idcmm_points": 1, **comments}) + "\n", -1
    lines = [f"{k}: {v}" for k, v in comments.items()]
    if ext == ".ply":
        head = "ply\nformat ascii 1.0\n" + "".join(f"comment {c}\n" for c in lines)
        head += "element vertex "
        count_at = len(head.encode())
        head += "0" * PLY_COUNT_WIDTH + "\n"
        head += "".join(f"property float {p}\n" for p in ("x", "y", "z", "nx", "ny", "nz"))
        head += "".join(f"property double {p}\n" for p in JOINT_COLUMNS)
        return head + "end_header\n", count_at
    text = "".join(f"# {c}\n" for c in lines)
    if ext == ".csv":
        text += ",".join(CSV_COLUMNS) + "\n"
    else:
        text += "# x_mm y_mm z_mm ax ay az\n"
    return text, -1


def _line(ext: str, p: CapturedPoint) -> str:
    xyz = [_num(v) for v in p.tip_mm]
    axis = [_dir(v) for v in p.axis]
    joints = [_deg(v) for v in p.joint_deg] if p.joint_deg else []
    u = [_u(v) for v in p.u_mm] if p.u_mm else []
    if ext == ".csv":
        row = [str(p.n), str(p.t_ns), p.kind, p.pedal, *xyz, *axis, _num(p.std_mm)]
        row += [str(p.samples), *(u or [""] * 3), *(joints or [""] * len(JOINT_COLUMNS))]
        return ",".join(row) + "\n"
    if ext == ".jsonl":
        return json.dumps(_json_point(p)) + "\n"
    if ext == ".ply":
        return " ".join([*xyz, *axis, *(joints or ["nan"] * len(JOINT_COLUMNS))]) + "\n"
    line = " ".join([*xyz, *axis]) + "\n"
    if joints:
        line += "# joint_deg " + " ".join(joints) + (" u_mm " + " ".join(u) if u else "") + "\n"
    return line


def points_text(ext: str, comments: dict[str, str], points: Iterable[CapturedPoint]) -> str:
    """A whole point file of ``ext`` at once (``idcmmd reprocess``; capture appends)."""
    head, count_at = _header(ext, comments)
    body = [_line(ext, p) for p in points]
    if count_at >= 0:
        zero = "element vertex " + "0" * PLY_COUNT_WIDTH
        head = head.replace(zero, f"element vertex {len(body):0{PLY_COUNT_WIDTH}d}", 1)
    return head + "".join(body)


class PointWriter:
    """Appends points to a new file, each one on disk before :meth:`add` returns."""

    def __init__(self, path: str | Path, comments: dict[str, str], *, overwrite: bool = False):
        self.path = Path(path)
        self.ext = format_of(self.path)
        self.count = 0
        mode = "w" if overwrite else "x"
        self._f = open(self.path, mode, encoding="utf-8", newline="")  # noqa: SIM115
        head, self._count_at = _header(self.ext, comments)
        self._f.write(head)
        self._sync()

    def add(self, point: CapturedPoint) -> None:
        self._f.seek(0, io.SEEK_END)
        self._f.write(_line(self.ext, point))
        self._sync()
        self.count += 1
        if self._count_at >= 0:
            self._f.seek(self._count_at)
            self._f.write(f"{self.count:0{PLY_COUNT_WIDTH}d}")
            self._sync()

    def _sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> PointWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _json_point(p: CapturedPoint) -> dict[str, object]:
    doc: dict[str, object] = {
        "n": p.n,
        "t_ns": p.t_ns,
        "kind": p.kind,
        "pedal": p.pedal,
        "tip_mm": [round(v, 4) for v in p.tip_mm],
        "axis": [round(v, 7) for v in p.axis],
        "std_mm": round(p.std_mm, 4),
        "samples": p.samples,
    }
    if p.joint_deg:
        doc["joint_deg"] = [round(v, 5) for v in p.joint_deg]
    if p.u_mm is not None:
        doc["u_mm"] = [round(v, 6) for v in p.u_mm]
    if p.cov_mm2 is not None:
        doc["cov_mm2"] = [[float(f"{v:.6g}") for v in row] for row in p.cov_mm2]
    if p.u_note:
        doc["u_note"] = p.u_note
    return doc


# ------------------------------------------------------------------------ reading
def _floats(values: Iterable[str], path: Path, line: int, names: Iterable[str]) -> list[float]:
    out = []
    for name, v in zip(names, values, strict=True):
        try:
            x = float(v)
        except (TypeError, ValueError):  # TypeError: a CSV row short of this column
            raise FileFormatError(
                path, [(name, f"expected a number, got {v!r}")], line=line
            ) from None
        if not math.isfinite(x):
            raise FileFormatError(path, [(name, f"expected a finite number, got {v!r}")], line=line)
        out.append(x)
    return out


def _comment(text: str, into: dict[str, str]) -> None:
    key, sep, value = text.partition(":")
    if sep:
        into[key.strip()] = value.strip()


def _read_csv(path: Path, text: str, comments: dict[str, str]) -> tuple[list, list | None]:
    lines = text.splitlines()
    start = 0
    while start < len(lines) and (lines[start].startswith("#") or not lines[start].strip()):
        _comment(lines[start].lstrip("# "), comments)
        start += 1
    reader = csv.DictReader(lines[start:])
    fields = reader.fieldnames or []
    missing = [c for c in ("x_mm", "y_mm", "z_mm") if c not in fields]
    if missing:
        have = ", ".join(fields) or "none"
        raise FileFormatError(
            path, [("header", f"needs columns x_mm, y_mm, z_mm (missing {', '.join(missing)}; "
                              f"has {have})")], line=start + 1)  # fmt: skip
    has_axes = all(c in fields for c in ("ax", "ay", "az"))
    xyz, axes = [], []
    for i, row in enumerate(reader, start=start + 2):
        xyz.append(
            _floats((row["x_mm"], row["y_mm"], row["z_mm"]), path, i, ("x_mm", "y_mm", "z_mm"))
        )
        if has_axes:
            axes.append(_floats((row["ax"], row["ay"], row["az"]), path, i, ("ax", "ay", "az")))
    return xyz, axes if has_axes else None


def _read_columns(path: Path, rows: list[tuple[int, list[str]]]) -> tuple[list, list | None]:
    xyz, axes = [], []
    names = ("x", "y", "z", "ax", "ay", "az")
    width = None
    for line, parts in rows:
        if len(parts) not in (3, 6) or (width is not None and len(parts) != width):
            raise FileFormatError(
                path, [("", f"expected 3 or 6 numbers per line, got {len(parts)}")], line=line
            )
        width = len(parts)
        v = _floats(parts, path, line, names[: len(parts)])
        xyz.append(v[:3])
        if width == 6:
            axes.append(v[3:])
    return xyz, axes if width == 6 else None


def _read_xyz(path: Path, text: str, comments: dict[str, str]) -> tuple[list, list | None]:
    rows = []
    for i, line in enumerate(text.splitlines(), start=1):
        if line.startswith("#"):
            _comment(line.lstrip("# "), comments)
        elif line.strip():
            rows.append((i, line.replace(",", " ").split()))
    return _read_columns(path, rows)


def _read_ply(path: Path, text: str, comments: dict[str, str]) -> tuple[list, list | None]:
    """ASCII PLY: the first element must be ``vertex`` (x y z first); later ones are ignored."""
    lines = text.splitlines()
    if not lines or lines[0].strip() != "ply":
        raise FileFormatError(path, [("", "not a PLY file (no 'ply' first line)")], line=1)
    count, props, end, element = None, [], None, None
    for i, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words:
            continue
        if words[0] == "format" and words[1:2] != ["ascii"]:
            raise FileFormatError(path, [("format", "only ASCII PLY is read")], line=i)
        if words[0] == "comment":
            _comment(line.partition(" ")[2], comments)
        elif words[0] == "element":
            element = words[1] if len(words) > 1 else ""
            if count is None and element != "vertex":
                raise FileFormatError(path, [("element", "the first must be vertex")], line=i)
            if element == "vertex":
                if len(words) != 3 or not words[2].isdigit():
                    raise FileFormatError(path, [("element vertex", "expected a count")], line=i)
                count = int(words[2])
        elif words[0] == "property" and element == "vertex":
            props.append(words[-1])
        elif words[0] == "end_header":
            end = i
            break
    if count is None or end is None or props[:3] != ["x", "y", "z"]:
        raise FileFormatError(path, [("header", "needs 'element vertex N', x y z, end_header")])
    body = [(end + 1 + k, lines[end + k].split()) for k in range(min(count, len(lines) - end))]
    if len(body) < count:
        raise FileFormatError(path, [("element vertex", f"says {count}, found {len(body)}")])
    has_n = props[3:6] == ["nx", "ny", "nz"]
    rows = [(i, w[:6] if has_n else w[:3]) for i, w in body]
    return _read_columns(path, rows)


def _read_jsonl(path: Path, text: str, comments: dict[str, str]) -> tuple[list, list | None]:
    xyz, axes = [], []
    for i, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            doc = json.loads(line)
        except ValueError as exc:
            raise FileFormatError(path, [("", f"not JSON: {exc}")], line=i) from None
        if not isinstance(doc, dict):
            raise FileFormatError(path, [("", "expected a JSON object")], line=i)
        if "idcmm_points" in doc:
            comments.update({k: str(v) for k, v in doc.items() if k != "idcmm_points"})
            continue
        tip, axis = doc.get("tip_mm"), doc.get("axis")
        if not isinstance(tip, list) or len(tip) != 3:
            raise FileFormatError(path, [("tip_mm", "expected 3 numbers")], line=i)
        xyz.append(_floats(map(str, tip), path, i, ("tip_mm[0]", "tip_mm[1]", "tip_mm[2]")))
        if isinstance(axis, list) and len(axis) == 3:
            axes.append(_floats(map(str, axis), path, i, ("axis[0]", "axis[1]", "axis[2]")))
    return xyz, axes if axes and len(axes) == len(xyz) else None


READERS = {".csv": _read_csv, ".xyz": _read_xyz, ".ply": _read_ply, ".jsonl": _read_jsonl}


def read_points(path: str | Path) -> PointSet:
    """Read a point file of any of :data:`FORMATS`; a bad one is a FileFormatError."""
    p = Path(path)
    try:
        ext = format_of(p)
    except ValueError as exc:
        raise FileFormatError(p, [("", str(exc).partition(": ")[2])]) from None
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise FileFormatError(p, [("", f"cannot read: {exc.strerror or exc}")]) from None
    except UnicodeDecodeError:
        raise FileFormatError(p, [("", "not a UTF-8 text file")]) from None
    comments: dict[str, str] = {}
    xyz, axes = READERS[ext](p, text, comments)
    if not xyz:
        raise FileFormatError(p, [("", "holds no points")])
    arr = np.array(xyz, dtype=np.float64)
    ax = np.array(axes, dtype=np.float64) if axes is not None else None
    return PointSet(p, arr, ax, comments)
