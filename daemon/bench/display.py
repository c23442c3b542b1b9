"""The technician's side of a bench flow: prompts, progress and the keys typed meanwhile.

:class:`Display` writes prompts and a progress line to a terminal (rewritten
in place) or to a log (plain lines, each once); it asks yes/no questions,
which ``--yes`` answers with their defaults. :class:`KeyInput` reads ``u``
(undo) and ``q`` (quit) typed on the terminal while the flow waits for the
pedal.
"""

from __future__ import annotations

import os
import queue
import select
import sys
import threading
from typing import Any, TextIO


class Display:
    """Prompts and progress for a terminal, degrading to plain lines for logs and CI.

    On a terminal the progress line is rewritten in place; otherwise each
    progress update is a line of its own, printed only when it changes.
    ``assume_yes`` answers every question with its default (``--yes``).
    """

    def __init__(
        self,
        out: TextIO | None = None,
        *,
        tty: bool | None = None,
        assume_yes: bool = False,
        answers: TextIO | None = None,
    ) -> None:
        self.out = out if out is not None else sys.stdout
        self.tty = bool(tty if tty is not None else isatty(self.out))
        self.assume_yes = assume_yes
        self.answers = answers if answers is not None else sys.stdin
        self._status = ""

    def _clear_status(self) -> None:
        if self.tty and self._status:
            self.out.write("\r\x1b[K")
        self._status = "" if self.tty else self._status

    def line(self, text: str = "") -> None:
        self._clear_status()
        self.out.write(text + "\n")
        self.out.flush()

    def status(self, text: str) -> None:
        """The progress line: in place on a terminal, a plain line (when changed) otherwise."""
        if text == self._status:
            return
        if self.tty:
            self.out.write("\r\x1b[K" + text)
        else:
            self.out.write(text + "\n")
        self._status = text
        self.out.flush()

    def ask(self, question: str, default: bool) -> bool:
        """A yes/no question; ``--yes`` (or end of input) takes the default."""
        hint = "[Y/n]" if default else "[y/N]"
        if self.assume_yes:
            self.line(f"{question} {hint} {'yes' if default else 'no'} (--yes)")
            return default
        self._clear_status()
        self.out.write(f"{question} {hint} ")
        self.out.flush()
        reply = self.answers.readline()
        if not reply:
            self.out.write("\n")
            return default
        reply = reply.strip().lower()
        return default if not reply else reply in ("y", "yes", "j", "ja", "o", "oui")


def isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class KeyInput:
    """Lines typed on a terminal while the flow waits for the pedal: ``u`` undo, ``q`` quit.

    Reads ``stdin`` on a daemon thread only when it is a terminal and the
    flow is interactive; otherwise :meth:`poll` always returns ``None``.
    """

    def __init__(self, stream: TextIO | None = None, *, enabled: bool = True) -> None:
        self._queue: queue.Queue[str] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        stream = stream if stream is not None else sys.stdin
        if enabled and isatty(stream):
            self._stream = stream
            self._thread = threading.Thread(target=self._run, name="guide-keys", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        fd = self._stream.fileno()
        while not self._stop.is_set():
            ready, _, _ = select.select([fd], [], [], 0.2)
            if not ready:
                continue
            line = os.read(fd, 256).decode(errors="replace")
            if not line:
                return
            for word in line.split():
                self._queue.put(word.lower())

    def poll(self) -> str | None:
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
