"""Host ⇄ device transcripts: the text form of ``protocol_fixtures/``.

One chunk per line, in the order the bytes crossed the wire::

    # a comment (also after the bytes)
    > c5 49 4d 4d 43          host to device
    < 49 4d 4d 43             device to host

Bytes are hex pairs separated by spaces, so a fixture is byte-exact and still
reviewable in a diff. A malformed line is refused with the file, the line
number and what was expected.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

HOST = ">"
DEVICE = "<"


class TranscriptError(ValueError):
    """A transcript line that is not ``> hex…`` / ``< hex…``."""

    def __init__(self, path: str | Path, line: int, reason: str) -> None:
        self.path, self.line, self.reason = str(path), line, reason
        super().__init__(f"{path}:{line}: {reason}")


@dataclass(frozen=True)
class Chunk:
    direction: str  # HOST (">") or DEVICE ("<")
    data: bytes
    comment: str = ""


def parse_transcript(text: str, source: str | Path = "<transcript>") -> list[Chunk]:
    chunks = []
    for number, raw in enumerate(text.splitlines(), start=1):
        body, _, comment = raw.partition("#")
        body = body.strip()
        if not body:
            continue
        direction, _, hexpart = body.partition(" ")
        if direction not in (HOST, DEVICE):
            raise TranscriptError(source, number, f"expected '>' or '<' first, got {direction!r}")
        try:
            data = bytes.fromhex(hexpart)
        except ValueError:
            raise TranscriptError(
                source, number, "expected hex byte pairs after the direction"
            ) from None
        if not data:
            raise TranscriptError(source, number, "expected at least one byte")
        chunks.append(Chunk(direction, data, comment.strip()))
    return chunks


def load_transcript(path: str | Path) -> list[Chunk]:
    return parse_transcript(Path(path).read_text(encoding="utf-8"), path)


def format_transcript(chunks: Iterable[Chunk], header: str = "") -> str:
    lines = [f"# {h}" if h else "#" for h in header.splitlines()]
    for c in chunks:
        line = f"{c.direction} {c.data.hex(' ')}"
        lines.append(f"{line:<48} # {c.comment}" if c.comment else line)
    return "\n".join(lines) + "\n"


def side(chunks: Iterable[Chunk], direction: str) -> bytes:
    """Every byte one side sent, concatenated."""
    return b"".join(c.data for c in chunks if c.direction == direction)


__all__ = [
    "DEVICE",
    "HOST",
    "Chunk",
    "TranscriptError",
    "format_transcript",
    "load_transcript",
    "parse_transcript",
    "side",
]
