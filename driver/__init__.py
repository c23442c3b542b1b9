"""idcmm.driver: the Immersion HCI protocol, the arm session and the emulator.

Modules, from the wire up:

* :mod:`.protocol`: the sans-I/O codec, ``Connection(HOST)`` and ``Connection(DEVICE)``;
* :mod:`.params`: the EEPROM's DH0.5 block as raw integers;
* :mod:`.transport`: what an arm asks of its line (``Transport``), and a pyserial port by URL;
* :mod:`.memory`: an in-memory line (two byte pipes in one process), for tests and tools;
* :mod:`.readings`: the values a session hands out (readings, pedal events, info, counters);
* :mod:`.signon`: the SDK's sign-on and what is asked right after it;
* :mod:`.arm`: :class:`Arm`, the session (sign-on, info, samples, streams);
* :mod:`.stream`, :mod:`.plausibility`: stream settings, the checks on streamed packets;
* :mod:`.errors`: the exception tree;
* :mod:`.emulator`: the device side on a pty or TCP port, with fault injection;
* :mod:`.urlhandler`: the ``emulator://`` pyserial URL, where emulated arms are built;
* :mod:`.transcript`: the text form of ``protocol_fixtures/``.

The names below are importable from the package itself; each module is only
imported when one of its names is first used, so ``import idcmm.driver.protocol``
stays free of pyserial and threads.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Arm": "arm",
    "ArmInfo": "readings",
    "ArmStats": "readings",
    "ButtonEvent": "readings",
    "JointReading": "readings",
    "ArmConnectionError": "errors",
    "ArmError": "errors",
    "ArmProtocolError": "errors",
    "ArmResetError": "errors",
    "ArmTimeoutError": "errors",
    "SignOnError": "errors",
    "DH05Block": "params",
    "Emulator": "emulator",
    "Fault": "emulator",
    "FaultInjector": "emulator",
    "JointSource": "emulator",
    "PacketRecord": "emulator",
    "StaticSource": "emulator",
    "WanderingSource": "emulator",
    "Connection": "protocol",
    "NEED_DATA": "protocol",
    "MemoryLine": "memory",
    "MemoryTransport": "memory",
    "PlausibilityFilter": "plausibility",
    "Reason": "plausibility",
    "StreamSettings": "stream",
    "SerialTransport": "transport",
    "Transport": "transport",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
