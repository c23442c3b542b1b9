"""The command line's one error path: what a command raises when it cannot go on.

A command never prints its own error and returns a status: it raises one of
these, and :func:`idcmm.daemon.cli.main` prints ``idcmmd COMMAND: message``
on stderr (one line) and exits with the error's status::

    CommandError            exit 1 unless a subclass says otherwise
    ├── UsageError          exit 2: bad usage, configuration or input (retrying cannot help)
    │   ├── config.ConfigError
    │   └── outputs.OutputError
    └── Failure             exit 1: the work was tried and failed (an arm, a network, a solve)
        └── config.ZenohUnreachable

A file refused on load (:class:`~idcmm.calibration.fileio.FileFormatError`) is
bad input too: ``main`` exits 2 for it. Ctrl-C exits 130.
"""

from __future__ import annotations

from typing import ClassVar


class CommandError(Exception):
    """A command cannot go on; the message is one line for the user.

    ``usage``: the command's usage text, printed first (a command named
    without what it needs). ``after``: a line printed after the message (how
    to finish work that is safe on disk).
    """

    exit_status: ClassVar[int] = 1

    def __init__(self, message: str, *, usage: str | None = None, after: str | None = None) -> None:
        super().__init__(message)
        self.usage = usage
        self.after = after


class UsageError(CommandError, ValueError):
    """Bad usage, configuration or input: exit 2."""

    exit_status = 2


class Failure(CommandError):
    """The work was tried and failed (no arm answers, nothing reachable): exit 1."""

    exit_status = 1
