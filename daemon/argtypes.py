"""Argument types for the command line: a number that is not finite, or not physically
possible, is refused by the parser in one line that names the flag and what it takes.

``type=float`` accepts ``nan`` and ``inf``, which then travel into files
(``capture --ball-radius nan`` wrote rows of ``nan``). Every number flag of
``idcmmd`` takes one of these instead::

    p.add_argument("--ball-radius", type=number("mm", minimum=0.0), default=0.0)
    p.add_argument("--rate", type=number("Hz", minimum=0.0))
    p.add_argument("--count", type=integer(minimum=1))
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _bounds(minimum: float | None, above: float | None, maximum: float | None) -> str:
    parts = []
    if minimum is not None:
        parts.append(f">= {minimum:g}")
    if above is not None:
        parts.append(f"> {above:g}")
    if maximum is not None:
        parts.append(f"<= {maximum:g}")
    return " and ".join(parts)


def number(
    unit: str,
    *,
    minimum: float | None = None,
    above: float | None = None,
    maximum: float | None = None,
) -> Callable[[str], float]:
    """A finite float within the bounds (``above``: strictly greater), in ``unit``."""
    bounds = _bounds(minimum, above, maximum)
    what = f"a finite number of {unit}" + (f" {bounds}" if bounds else "")

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if (
            not math.isfinite(value)
            or (minimum is not None and value < minimum)
            or (above is not None and value <= above)
            or (maximum is not None and value > maximum)
        ):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    parse.__name__ = f"number of {unit}"  # argparse names the type in some errors
    return parse


def integer(*, minimum: int | None = None, maximum: int | None = None) -> Callable[[str], int]:
    """An integer within the bounds."""
    bounds = _bounds(minimum, None, maximum)
    what = "an integer" + (f" {bounds}" if bounds else "")

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse


def numbers(
    unit: str, *, minimum: float | None = None, example: str = "30,80"
) -> Callable[[str], tuple[float, ...]]:
    """Comma-separated finite floats (at least one), each ``>= minimum``."""
    one = number(unit, minimum=minimum)
    what = f"comma-separated numbers of {unit} such as {example}"

    def parse(text: str) -> tuple[float, ...]:
        parts = [v for v in text.split(",") if v.strip()]
        if not parts:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        try:
            return tuple(one(v) for v in parts)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None

    parse.__name__ = f"numbers of {unit}"
    return parse


#: The common ones, named for what they hold.
seconds = number("seconds", above=0.0)
millimetres = number("mm", minimum=0.0)
positive_mm = number("mm", above=0.0)
degrees = number("degrees", minimum=0.0)
rate_hz = number("Hz", minimum=0.0)
