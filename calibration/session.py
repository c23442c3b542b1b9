"""The session file (``idcmm-session/1``): paired fixture insertions, as JSON lines.

A session is what a technician spends an hour collecting, so every record is
appended and fsynced the moment it is made: a crash loses at most the record
being written. The first line is a header (fixture, arm, the arm's encoder
counts per revolution when known, creation time); each later line is one record:

* ``insertion`` — the stylus in hole 0 or 1 of the fixture at location *j*:
  the mean sensor readings over a still window, their standard deviation and
  the sample count. A location is complete when both holes are recorded.
  ``validation: true`` marks locations kept out of training.
* ``repeat`` — the same fields, for repeated measurements of one fixed
  location (the paper measured the hole distance 16 times to set SPSA's C).
* ``spat`` — one articulation of the single-point articulation test
  (``idcmmd verify``): the stylus tip seated at place *p*, the arm in its
  articulation *k*; same measurement fields. A later ``spat`` record for the
  same (place, articulation) replaces the earlier one.
* ``undo`` — cancels the latest earlier record of the named kind, location
  and hole (the operator pressed "undo"); for ``spat`` the location is the
  place, ``articulation`` names the articulation and the hole is 0.
* ``refusal`` — a reading the guided flow refused at the prompt (a wrong
  hole, a ball out of its seat): which step (named as an ``undo`` names it),
  the reason and what was read. It changes no measurement; it is kept so
  that a resumed session still counts it and the report names it.

A later ``insertion`` for the same (location, hole) replaces the earlier one,
so re-measuring a location is an append, never an edit. Reading validates
every line; a torn *last* line (a crash mid-write) is reported and skipped,
any other bad line is refused with its line number.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from idcmm.calibration.fileio import (
    FileFormatError,
    declared_format,
    fsync_directory,
    problems_from,
)

SESSION_FORMAT: Literal["idcmm-session/1"] = "idcmm-session/1"

FiveFloats = Annotated[list[float], Field(min_length=5, max_length=5)]
#: A joint reading is an angle within a turn (the arm reports 0 … 360°); a record
#: may hold one turn either side of that, never more (1e308 is no angle).
JOINT_LIMIT_DEG = 720.0
FiveAngles = Annotated[
    list[Annotated[float, Field(ge=-JOINT_LIMIT_DEG, le=JOINT_LIMIT_DEG)]],
    Field(min_length=5, max_length=5),
]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class SessionFixture(_Strict):
    hole_distance_mm: float = Field(gt=0.0)
    bounds_mm: tuple[float, float]

    @model_validator(mode="after")
    def _bounds_hold_d(self) -> SessionFixture:
        lo, hi = self.bounds_mm
        if not lo <= self.hole_distance_mm <= hi:
            raise ValueError(
                f"hole_distance_mm {self.hole_distance_mm} lies outside bounds_mm [{lo}, {hi}]"
            )
        return self


CountsPerRev = Annotated[list[Annotated[int, Field(ge=1)]], Field(min_length=5, max_length=5)]


class SessionHeader(_Strict):
    format: Literal["idcmm-session/1"]
    fixture: SessionFixture
    arm: dict[str, Any] = Field(default_factory=dict)
    #: Each joint's encoder counts per revolution (joints 1–5), as the arm reports them:
    #: the resolution of every reading. Optional, so that older sessions stay valid
    #: (the solver then assumes a 3DX's and says so); omitted from the file when unknown.
    counts_per_rev: CountsPerRev | None = Field(default=None, exclude_if=lambda v: v is None)
    created: datetime
    #: Free-form settings of whoever wrote the session (simulator seed, plan, ...).
    meta: dict[str, Any] = Field(default_factory=dict)


class _Measurement(_Strict):
    location: int = Field(ge=0)
    hole: Literal[0, 1]
    joint_deg: FiveAngles
    joint_std_deg: FiveFloats
    samples: int = Field(ge=1)
    t: datetime

    @model_validator(mode="after")
    def _std_nonnegative(self) -> _Measurement:
        if any(s < 0 for s in self.joint_std_deg):
            raise ValueError("joint_std_deg must be non-negative")
        return self


class InsertionRecord(_Measurement):
    kind: Literal["insertion"]
    validation: bool = False


class RepeatRecord(_Measurement):
    kind: Literal["repeat"]


class SpatRecord(_Strict):
    """One articulation of the single-point articulation test (``idcmmd verify``)."""

    kind: Literal["spat"]
    place: int = Field(ge=0)
    articulation: int = Field(ge=0)
    joint_deg: FiveAngles
    joint_std_deg: FiveFloats
    samples: int = Field(ge=1)
    t: datetime

    @model_validator(mode="after")
    def _std_nonnegative(self) -> SpatRecord:
        if any(s < 0 for s in self.joint_std_deg):
            raise ValueError("joint_std_deg must be non-negative")
        return self


class UndoRecord(_Strict):
    kind: Literal["undo"]
    undo: Literal["insertion", "repeat", "spat"]
    location: int = Field(ge=0)
    hole: Literal[0, 1]
    t: datetime
    #: Only for ``undo: "spat"`` (``location`` is then the place); absent otherwise.
    articulation: int | None = Field(default=None, ge=0, exclude_if=lambda v: v is None)

    @model_validator(mode="after")
    def _articulation_for_spat(self) -> UndoRecord:
        if (self.undo == "spat") != (self.articulation is not None):
            raise ValueError("`articulation` is required for undo 'spat' and only there")
        return self


class RefusalRecord(_Strict):
    kind: Literal["refusal"]
    refused: Literal["insertion", "repeat", "spat"]
    location: int = Field(ge=0)
    hole: Literal[0, 1]
    #: Only for ``refused: "spat"`` (``location`` is then the place); absent otherwise.
    articulation: int | None = Field(default=None, ge=0, exclude_if=lambda v: v is None)
    reason: str
    joint_deg: FiveAngles
    t: datetime

    @model_validator(mode="after")
    def _articulation_for_spat(self) -> RefusalRecord:
        if (self.refused == "spat") != (self.articulation is not None):
            raise ValueError("`articulation` is required for refused 'spat' and only there")
        return self


AnyRecord = InsertionRecord | RepeatRecord | SpatRecord | UndoRecord | RefusalRecord
Record = Annotated[AnyRecord, Field(discriminator="kind")]
_RECORD = TypeAdapter(Record)


def now() -> datetime:
    return datetime.now(UTC)


@dataclass
class Session:
    """A session as read: the header, the effective records, and what was skipped."""

    path: str
    header: SessionHeader
    insertions: dict[tuple[int, int], InsertionRecord] = field(default_factory=dict)
    repeats: list[RepeatRecord] = field(default_factory=list)
    #: Single-point articulation records by (place, articulation).
    spat: dict[tuple[int, int], SpatRecord] = field(default_factory=dict)
    #: Readings refused at the prompt, in file order (they change no measurement).
    refusals: list[RefusalRecord] = field(default_factory=list)
    #: Every measurement and undo read, in file order (including undone and replaced ones).
    log: list[AnyRecord] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    digest: str = ""

    def apply(self, record: AnyRecord) -> None:
        if isinstance(record, RefusalRecord):
            self.refusals.append(record)
            return
        self.log.append(record)
        if isinstance(record, InsertionRecord):
            self.insertions[(record.location, record.hole)] = record
        elif isinstance(record, RepeatRecord):
            self.repeats.append(record)
        elif isinstance(record, SpatRecord):
            self.spat[(record.place, record.articulation)] = record
        elif record.undo == "spat":
            self.spat.pop((record.location, record.articulation or 0), None)
        elif record.undo == "insertion":
            self.insertions.pop((record.location, record.hole), None)
        else:
            for i in range(len(self.repeats) - 1, -1, -1):
                r = self.repeats[i]
                if (r.location, r.hole) == (record.location, record.hole):
                    del self.repeats[i]
                    break

    def history(self, kind: str, location: int, index: int) -> int:
        """How many records and refusals the log holds of one step, undone ones included.

        ``kind`` is ``insertion``, ``repeat`` or ``spat``; ``index`` the hole,
        or for ``spat`` (``location`` the place) the articulation.
        """
        n = 0
        for f in self.refusals:
            at = f.articulation if f.refused == "spat" else f.hole
            n += (f.refused, f.location, at) == (kind, location, index)
        for r in self.log:
            if isinstance(r, SpatRecord):
                n += kind == "spat" and (r.place, r.articulation) == (location, index)
            elif isinstance(r, InsertionRecord | RepeatRecord):
                n += (r.kind, r.location, r.hole) == (kind, location, index)
        return n

    @property
    def hole_distance_mm(self) -> float:
        return self.header.fixture.hole_distance_mm

    def complete_locations(self, *, validation: bool | None = None) -> list[int]:
        """Locations with both holes recorded, sorted; optionally only (non-)validation ones."""
        out = []
        for loc in sorted({loc for loc, _ in self.insertions}):
            pair = (self.insertions.get((loc, 0)), self.insertions.get((loc, 1)))
            if pair[0] is None or pair[1] is None:
                continue
            if validation is not None and (pair[0].validation or pair[1].validation) != validation:
                continue
            out.append(loc)
        return out

    def incomplete_locations(self) -> list[int]:
        locs = {loc for loc, _ in self.insertions}
        return sorted(loc for loc in locs if len({h for l2, h in self.insertions if l2 == loc}) < 2)

    def pairs(
        self, locations: Iterable[int] | None = None, *, validation: bool | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
        """Readings of hole 0 and hole 1, each (M, 5), and the location ids (M,)."""
        locs = (
            list(locations)
            if locations is not None
            else self.complete_locations(validation=validation)
        )
        q0 = np.array([self.insertions[(j, 0)].joint_deg for j in locs], dtype=np.float64)
        q1 = np.array([self.insertions[(j, 1)].joint_deg for j in locs], dtype=np.float64)
        return q0.reshape(-1, 5), q1.reshape(-1, 5), np.array(locs, dtype=np.int64)

    def pair_std(
        self, locations: Iterable[int] | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Per-insertion joint standard deviations for hole 0 and hole 1, each (M, 5)."""
        locs = list(locations) if locations is not None else self.complete_locations()
        s0 = np.array([self.insertions[(j, 0)].joint_std_deg for j in locs], dtype=np.float64)
        s1 = np.array([self.insertions[(j, 1)].joint_std_deg for j in locs], dtype=np.float64)
        return s0.reshape(-1, 5), s1.reshape(-1, 5)

    def spat_readings(self) -> dict[int, tuple[list[int], NDArray[np.float64]]]:
        """Single-point articulation readings by place: (articulation ids, readings (n, 5))."""
        out: dict[int, tuple[list[int], NDArray[np.float64]]] = {}
        for place in sorted({p for p, _ in self.spat}):
            arts = sorted(a for p, a in self.spat if p == place)
            q = np.array([self.spat[(place, a)].joint_deg for a in arts], dtype=np.float64)
            out[place] = (arts, q.reshape(-1, 5))
        return out

    def repeat_pairs(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Repeated measurements paired in order: the k-th hole-0 with the k-th hole-1.

        A repeat series of one hole only (the stylus re-seated in one hole) gives
        hole-1 rows of length zero; callers then use the hole-0 rows alone.
        """
        r0 = [r.joint_deg for r in self.repeats if r.hole == 0]
        r1 = [r.joint_deg for r in self.repeats if r.hole == 1]
        return np.array(r0, dtype=np.float64).reshape(-1, 5), np.array(
            r1, dtype=np.float64
        ).reshape(-1, 5)


def _parse_line(path: str, lineno: int, text: str, adapter: Any) -> Any:
    try:
        return adapter.validate_json(text)
    except ValidationError as exc:
        raise FileFormatError(path, problems_from(exc), line=lineno) from None


def read_session(path: str | Path) -> Session:
    """Read and validate a session file; see the module docstring for the rules."""
    p = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise FileFormatError(p, [("", f"cannot read: {exc.strerror or exc}")]) from exc
    lines = data.split(b"\n")
    torn_tail = not data.endswith(b"\n")
    if torn_tail:
        tail = lines.pop()  # the part after the last newline (empty file: b"")
    else:
        lines.pop()  # the empty string after the final newline
        tail = b""
    if not lines:
        if tail:
            raise FileFormatError(p, [("", "the header line is torn (the file has no newline)")])
        raise FileFormatError(p, [("", "empty file: expected an idcmm-session/1 header line")])
    try:
        head_text = lines[0].decode("utf-8")
    except UnicodeDecodeError:
        raise FileFormatError(p, [("", "not UTF-8 text")], line=1) from None
    try:
        header = SessionHeader.model_validate_json(head_text)
    except ValidationError as exc:
        declared = declared_format(data)
        if declared is not None and declared != SESSION_FORMAT:  # a calibration given as one
            expected = f"expected a session ({SESSION_FORMAT} JSON lines)"
            raise FileFormatError(
                p, [("format", f"this is an {declared} file, {expected}")], line=1
            ) from None
        raise FileFormatError(p, problems_from(exc), line=1) from None
    session = Session(path=p, header=header)
    bad: list[tuple[int, FileFormatError]] = []
    for lineno, raw in enumerate(lines[1:], start=2):
        if not raw.strip():
            continue
        try:
            record = _parse_line(p, lineno, raw.decode("utf-8", errors="strict"), _RECORD)
        except UnicodeDecodeError:
            bad.append((lineno, FileFormatError(p, [("", "not UTF-8 text")], line=lineno)))
            continue
        except FileFormatError as exc:
            bad.append((lineno, exc))
            continue
        session.apply(record)
    if bad:
        first = bad[0][1]
        numbers = ", ".join(str(n) for n, _ in bad)
        raise FileFormatError(
            p, [*first.problems, ("", f"bad record lines: {numbers}")], line=bad[0][0]
        )
    if tail.strip():
        session.warnings.append(
            f"{p}:{len(lines) + 1}: last line is incomplete (interrupted write); skipped"
        )
    good = data[: len(data) - len(tail)] if torn_tail else data
    session.digest = hashlib.sha256(good).hexdigest()[:16]
    return session


def _record_line(record: BaseModel) -> bytes:
    doc = json.loads(record.model_dump_json())
    if "kind" in doc:  # kind first: a person reading the file sees what each line is
        doc = {"kind": doc.pop("kind"), **doc}
    return (json.dumps(doc, separators=(",", ":"), allow_nan=False) + "\n").encode("utf-8")


class SessionWriter:
    """Appends records to a session file, each one on disk (fsync) before it returns.

    ``SessionWriter.create`` starts a new file (refusing to overwrite one);
    ``SessionWriter.resume`` reopens an existing one, first cutting off a torn
    last line so that the next record starts on a line of its own.
    """

    def __init__(self, path: str | Path, fd: int, session: Session) -> None:
        self.path = Path(path)
        self._fd = fd
        self.session = session

    @classmethod
    def create(
        cls,
        path: str | Path,
        *,
        hole_distance_mm: float,
        bounds_mm: tuple[float, float],
        arm: dict[str, Any] | None = None,
        meta: dict[str, Any] | None = None,
        counts_per_rev: Iterable[int] | None = None,
    ) -> SessionWriter:
        """A new session file; ``counts_per_rev`` is the arm's encoder resolution (5 joints)."""
        header = SessionHeader(
            format=SESSION_FORMAT,
            fixture=SessionFixture(hole_distance_mm=hole_distance_mm, bounds_mm=bounds_mm),
            arm=arm or {},
            counts_per_rev=None if counts_per_rev is None else [int(c) for c in counts_per_rev],
            created=now(),
            meta=meta or {},
        )
        target = Path(path)
        fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        os.write(fd, _record_line(header))
        os.fsync(fd)
        fsync_directory(target.parent if str(target.parent) else Path("."))
        return cls(target, fd, Session(path=str(target), header=header))

    @classmethod
    def resume(cls, path: str | Path) -> SessionWriter:
        session = read_session(path)
        target = Path(path)
        fd = os.open(target, os.O_RDWR | os.O_APPEND)
        size = os.fstat(fd).st_size
        if size:
            os.lseek(fd, -1, os.SEEK_END)
            last = os.read(fd, 1)
            if last != b"\n":
                data = target.read_bytes()
                os.ftruncate(fd, data.rfind(b"\n") + 1)
                os.fsync(fd)
        return cls(target, fd, session)

    def append(self, record: AnyRecord) -> None:
        """Write one record and make it durable before returning."""
        os.write(self._fd, _record_line(record))
        os.fsync(self._fd)
        self.session.apply(record)

    def insertion(
        self,
        *,
        location: int,
        hole: int,
        joint_deg: Iterable[float],
        joint_std_deg: Iterable[float],
        samples: int,
        validation: bool = False,
        kind: Literal["insertion", "repeat"] = "insertion",
    ) -> InsertionRecord | RepeatRecord:
        """Build, validate and append an insertion (or repeat) record."""
        fields: dict[str, Any] = {
            "kind": kind,
            "location": location,
            "hole": hole,
            "joint_deg": [float(v) for v in joint_deg],
            "joint_std_deg": [float(v) for v in joint_std_deg],
            "samples": int(samples),
            "t": now(),
        }
        if kind == "insertion":
            fields["validation"] = validation
        record = _RECORD.validate_python(fields, strict=False)
        assert isinstance(record, InsertionRecord | RepeatRecord)
        self.append(record)
        return record

    def undo(self, *, kind: Literal["insertion", "repeat"], location: int, hole: int) -> None:
        if hole not in (0, 1):
            raise ValueError(f"`hole` must be 0 or 1, got {hole!r}")
        self.append(
            UndoRecord(
                kind="undo", undo=kind, location=location, hole=0 if hole == 0 else 1, t=now()
            )
        )

    def spat(
        self,
        *,
        place: int,
        articulation: int,
        joint_deg: Iterable[float],
        joint_std_deg: Iterable[float],
        samples: int,
    ) -> SpatRecord:
        """Build, validate and append a single-point articulation record."""
        record = _RECORD.validate_python(
            {
                "kind": "spat",
                "place": place,
                "articulation": articulation,
                "joint_deg": [float(v) for v in joint_deg],
                "joint_std_deg": [float(v) for v in joint_std_deg],
                "samples": int(samples),
                "t": now(),
            },
            strict=False,
        )
        assert isinstance(record, SpatRecord)
        self.append(record)
        return record

    def undo_spat(self, *, place: int, articulation: int) -> None:
        """Cancel the latest ``spat`` record of (place, articulation)."""
        self.append(
            UndoRecord(
                kind="undo", undo="spat", location=place, hole=0, articulation=articulation, t=now()
            )
        )

    def refusal(
        self,
        *,
        refused: Literal["insertion", "repeat", "spat"],
        location: int,
        index: int,
        reason: str,
        joint_deg: Iterable[float],
    ) -> RefusalRecord:
        """Append a refusal of one step's reading (``index``: the hole, or the articulation)."""
        spat = refused == "spat"
        if not spat and index not in (0, 1):
            raise ValueError(f"`index` (the hole) must be 0 or 1, got {index!r}")
        record = RefusalRecord(
            kind="refusal",
            refused=refused,
            location=location,
            hole=0 if spat or index == 0 else 1,
            articulation=index if spat else None,
            reason=reason,
            joint_deg=[float(v) for v in joint_deg],
            t=now(),
        )
        self.append(record)
        return record

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
