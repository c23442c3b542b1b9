"""The command line's own streams: a closed stdout is the end of the output, not an error.

``idcmmd watch | head -1`` closes the pipe after one line. Python would raise
``BrokenPipeError`` at the next write, wherever that happens to be (between
writing a file and saying so, inside a capture loop that then reports the
point file as failed). :func:`guarded` wraps ``sys.stdout`` and
``sys.stderr`` for the length of a command: a write to a stream whose reader
has gone is discarded, and :func:`stdout_closed` says so, so that a command
whose product is its output (``watch``) ends, and one whose product is a file
finishes it. The descriptor is pointed at ``/dev/null`` at once, so the
interpreter's last flush is quiet too. Commands write their files before they
print what they wrote.
"""

from __future__ import annotations

import contextlib
import errno
import io
import os
import sys
from collections.abc import Iterator
from typing import Any, TextIO


class GuardedStream:
    """A text stream whose writes end quietly when its reader goes away."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream
        #: the reader closed its end: everything written since is discarded
        self.reader_gone = False

    def write(self, text: str) -> int:
        if not self.reader_gone:
            try:
                return self._stream.write(text)
            except OSError as exc:
                self._lost(exc)
        return len(text)

    def flush(self) -> None:
        if not self.reader_gone:
            try:
                self._stream.flush()
            except OSError as exc:
                self._lost(exc)

    def _lost(self, exc: OSError) -> None:
        if exc.errno not in (errno.EPIPE, errno.ECONNRESET):
            raise exc
        self.reader_gone = True
        with contextlib.suppress(OSError, ValueError, io.UnsupportedOperation):
            fd = self._stream.fileno()
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, fd)  # what is still buffered goes nowhere, quietly
            os.close(devnull)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


@contextlib.contextmanager
def guarded() -> Iterator[None]:
    """``sys.stdout`` and ``sys.stderr`` guarded for the body; the originals back afterwards."""
    out, err = sys.stdout, sys.stderr
    sys.stdout = GuardedStream(out)
    sys.stderr = GuardedStream(err)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            sys.stdout.flush()
        sys.stdout, sys.stderr = out, err


def stdout_closed() -> bool:
    """Whether the reader of stdout has gone (a pipe into ``head`` that ended)."""
    out = sys.stdout
    return isinstance(out, GuardedStream) and out.reader_gone
