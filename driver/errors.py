"""Errors the arm driver raises, each saying what was expected and what arrived.

The tree (after python-can's ``exceptions.py``)::

    ArmError                                  anything the driver reports
     ├── ArmConnectionError                   port cannot be opened or vanished (cable pulled)
     ├── ArmTimeoutError (also TimeoutError)  the device stopped answering
     ├── SignOnError                          no IMMC echo / wrong product id
     ├── ArmProtocolError                     a reply that makes no sense
     └── ArmResetError                        the device is back in sign-on state (power-cycled)

The driver raises each ``from`` its cause, so the serial exception or the
decode problem behind a fault stays visible in tracebacks and logs. Every one
of them is survivable: closing the arm and opening it again brings the session back.
"""

from __future__ import annotations


class ArmError(Exception):
    """Base class of every error the arm driver raises."""


class ArmConnectionError(ArmError):
    """The port cannot be opened, or it vanished while in use."""


class ArmTimeoutError(ArmError, TimeoutError):
    """The device stopped answering within the allowed time."""


class SignOnError(ArmError):
    """Sign-on failed: no ``IMMC`` echo, no product id, or the wrong one."""


class ArmProtocolError(ArmError):
    """The device sent a reply that makes no sense for the request."""


class ArmResetError(ArmError):
    """The device is back in its sign-on state (it was power-cycled)."""


__all__ = [
    "ArmConnectionError",
    "ArmError",
    "ArmProtocolError",
    "ArmResetError",
    "ArmTimeoutError",
    "SignOnError",
]
