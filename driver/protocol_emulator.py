"""pyserial URL handler ``emulator://``: an in-process emulated arm behind one URL.

``serial.serial_for_url("emulator://?seed=1")`` (and so ``Arm("emulator://")``)
starts an :class:`~idcmm.driver.emulator.Emulator` on a pseudo-terminal and
returns a real pyserial port on its slave; closing the port stops the
emulator. pyserial finds this module because :mod:`.transport` adds
``idcmm.driver`` to ``serial.protocol_handler_packages`` (pyserial imports
``<package>.protocol_<scheme>``).

Options: ``seed=N`` (motion and faults), ``source=wander|static`` (default
``wander``: a slowly moving arm with a pedal press every 5 s), ``baud=B``
(pacing rate). Unknown options are refused with the URL form in the message.
"""

from __future__ import annotations

import urllib.parse
from typing import Any

import serial

from .emulator import Emulator, StaticSource, WanderingSource

URL_FORM = "emulator://[?seed=N][&source=wander|static][&baud=B]"


def parse_url(url: str) -> dict[str, Any]:
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "emulator" or parts.netloc or parts.path not in ("", "/"):
        raise ValueError(f"expected a URL of the form {URL_FORM}, got {url!r}")
    opts: dict[str, Any] = {"seed": None, "source": "wander", "baud": 115200}
    for key, values in urllib.parse.parse_qs(parts.query, keep_blank_values=True).items():
        value = values[-1]
        if key in ("seed", "baud"):
            if not value.isdigit():
                raise ValueError(f"{key} must be an integer in {url!r} ({URL_FORM})")
            opts[key] = int(value)
        elif key == "source":
            if value not in ("wander", "static"):
                raise ValueError(f"source must be wander or static in {url!r} ({URL_FORM})")
            opts[key] = value
        else:
            raise ValueError(f"unknown option {key!r} in {url!r}; expected {URL_FORM}")
    return opts


def serial_class_for_url(url: str) -> tuple[str, type[serial.Serial]]:
    """pyserial's hook: start the emulator, hand back its pty and a closing-aware class."""
    opts = parse_url(url)
    source = WanderingSource(opts["seed"]) if opts["source"] == "wander" else StaticSource()
    emulator = Emulator(source, seed=opts["seed"], baudrate=opts["baud"])
    path = emulator.serve_pty()

    class EmulatedSerial(serial.Serial):
        """The pty's pyserial port; closing it stops the emulator behind it."""

        def close(self) -> None:
            super().close()
            emulator.stop()

    return path, EmulatedSerial
