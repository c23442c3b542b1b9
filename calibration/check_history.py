"""The interim checks' history, and what it says about the calibration in force.

Each check appends one JSON line (:func:`history_record`, format
``idcmm-check/1``): when, the calibration checked (digest and source), the
session checked, the verdict, the figure furthest out with its U, what to
do. A check evaluated again is found by :func:`find_check` and not appended
twice. A line torn by a crash is skipped on reading.

:func:`calibration_health` is what the daemon's status and ``idcmmd watch``
show: the calibration's age, its latest check, and whether to recalibrate:
when its latest check found the arm drifted, or when no check of it passed
(nor was it made) within the configured period.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timedelta
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from idcmm.calibration.check import CheckResult

HISTORY_FORMAT = "idcmm-check/1"
#: The history's and the positions' reference's names, beside the calibration file checked.
HISTORY_NAME = "checks.jsonl"
REFERENCE_NAME = "check-reference.json"


class Verdict(StrEnum):
    """What a check found."""

    CONSISTENT = "consistent"
    DRIFTED = "drifted"


def history_beside(calibration: Path) -> Path:
    """Where the checks of the calibration file ``calibration`` are kept: beside it."""
    return calibration.with_name(HISTORY_NAME)


def history_record(
    result: CheckResult,
    *,
    now: datetime,
    calibration: Mapping[str, Any],
    session: str,
    session_created: str | None = None,
) -> dict[str, Any]:
    """One line of the history file; ``session`` and ``session_created`` (its header's time)
    name the check's readings, so that evaluating them again is known as the same check."""
    named = {} if session_created is None else {"session_created": session_created}
    return {
        "format": HISTORY_FORMAT,
        "time": now.isoformat(),
        "verdict": str(result.verdict),
        "calibration": dict(calibration),
        "session": session,
        **named,
        **result.to_json(),
    }


def find_check(checks: list[dict[str, Any]], record: Mapping[str, Any]) -> dict[str, Any] | None:
    """The check of ``checks`` that ``record`` repeats: the same session (file and creation
    time) checked against the same calibration; ``None`` when it is a new check."""

    def key(doc: Mapping[str, Any]) -> tuple[Any, ...]:
        cal = doc.get("calibration")
        digest = cal.get("digest") if isinstance(cal, Mapping) else None
        return doc.get("session"), doc.get("session_created"), digest

    mine = key(record)
    return next((c for c in reversed(checks) if key(c) == mine), None)


def append_history(path: Path, record: Mapping[str, Any]) -> None:
    """Append one check to the history (JSON lines; the folder is made if missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", encoding="utf-8") as f:
        f.write(json.dumps(record, separators=(",", ":")) + "\n")
        f.flush()


def history_problem(path: Path) -> str | None:
    """Why ``path`` cannot take a check's line: it holds something other than checks
    (``None``: it is missing, empty, or a history; a torn last line is a crash's)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        return f"cannot be read ({exc})"
    expected = f"expected a check history ({HISTORY_FORMAT} JSON lines)"
    try:
        whole = json.loads(text)
    except ValueError:
        whole = None
    if isinstance(whole, dict) and whole.get("format") not in (None, HISTORY_FORMAT):
        return f"this is an {whole['format']} file, {expected}"
    lines = text.splitlines()
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            doc = json.loads(line)
        except ValueError:
            if i == len(lines) and not text.endswith("\n"):
                continue
            return f"line {i} is not JSON, {expected}"
        kind = doc.get("format") if isinstance(doc, dict) else None
        if kind != HISTORY_FORMAT:
            what = f"an {kind} document" if isinstance(kind, str) else "no check"
            return f"line {i} is {what}, {expected}"
    return None


def read_history(path: Path) -> list[dict[str, Any]]:
    """Every readable check of the history, oldest first (a torn last line is skipped)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError:
        return []
    out = []
    for line in text.splitlines():
        try:
            doc = json.loads(line)
        except ValueError:
            continue
        if isinstance(doc, dict) and doc.get("format") == HISTORY_FORMAT:
            out.append(doc)
    return out


def last_check(path: Path) -> dict[str, Any] | None:
    """The latest check of the history, if any."""
    checks = read_history(path)
    return checks[-1] if checks else None


def last_passed(path: Path) -> dict[str, Any] | None:
    """The latest consistent check of the history, if any."""
    checks = [c for c in read_history(path) if c.get("verdict") == Verdict.CONSISTENT]
    return checks[-1] if checks else None


@dataclass(frozen=True)
class CalibrationHealth:
    """The calibration's age, its latest check, and why to recalibrate (``None``: no need)."""

    age_days: float | None
    last_check_time: str | None
    last_check_verdict: str | None
    last_check_worst: str | None
    recalibrate: str | None


def _when(doc: Mapping[str, Any]) -> datetime | None:
    try:
        return datetime.fromisoformat(str(doc["time"]))
    except (KeyError, ValueError):
        return None


def _worst(doc: Mapping[str, Any]) -> str | None:
    worst = doc.get("worst")
    if not isinstance(worst, Mapping) or "what" not in worst:
        return None
    unit = "deg" if "value_deg" in worst else "mm"
    value, u = worst.get(f"value_{unit}"), worst.get(f"U_{unit}")
    if not isinstance(value, int | float) or not isinstance(u, int | float):
        return str(worst["what"])
    sign = "°" if unit == "deg" else " mm"
    return f"{worst['what']} {value:+.4f}{sign} (U {u:.4f}{sign})"


def calibration_health(
    checks: list[dict[str, Any]],
    *,
    digest: str,
    calibrated: datetime | None,
    now: datetime,
    period_days: float,
) -> CalibrationHealth:
    """What ``checks`` (oldest first) say of the calibration ``digest``, made at ``calibrated``.

    Only that calibration's checks count. Recalibrate when its latest check
    found the arm drifted, or when neither a passed check nor the calibration
    itself is younger than ``period_days``.
    """
    mine = [c for c in checks if (c.get("calibration") or {}).get("digest") == digest]
    last = mine[-1] if mine else None
    age = None if calibrated is None else (now - calibrated) / timedelta(days=1)
    reason = None
    if last is not None and last.get("verdict") == Verdict.DRIFTED:
        reason = f"the check of {last.get('time')} found the arm drifted: {_worst(last)}"
    else:
        passed = [t for c in mine if c.get("verdict") == Verdict.CONSISTENT if (t := _when(c))]
        fresh = [t for t in (*passed, calibrated) if t is not None]
        if not fresh or now - max(fresh) > timedelta(days=period_days):
            reason = f"no check passed within {period_days:g} days (run idcmmd check)"
    return CalibrationHealth(
        age_days=age,
        last_check_time=None if last is None else str(last.get("time")),
        last_check_verdict=None if last is None else str(last.get("verdict")),
        last_check_worst=None if last is None else _worst(last),
        recalibrate=reason,
    )
