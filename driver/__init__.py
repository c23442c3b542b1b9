"""idcmm.driver: the Immersion HCI protocol, the arm session and the emulator.

Modules, from the wire up:

* :mod:`.protocol`: the sans-I/O codec, ``Connection(HOST)`` and ``Connection(DEVICE)``;
* :mod:`.params`: the EEPROM's DH0.5 block as raw integers;
* :mod:`.transport`: a pyserial port opened by URL;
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
    "ArmInfo": "arm",
    "ArmStats": "arm",
    "ButtonEvent": "arm",
    "JointReading": "arm",
    "ArmConnectionError": "errors",
    "ArmError": "errors",
    "ArmProtocolError": "errors",
    "ArmResetError": "errors",
    "ArmTimeoutError": "errors",
    "SignOnError": "errors",
    "DH05Block": "params",
    "Emulator": "emulator",
    "FaultInjector": "emulator",
    "JointSource": "emulator",
    "PacketRecord": "emulator",
    "StaticSource": "emulator",
    "WanderingSource": "emulator",
    "Connection": "protocol",
    "NEED_DATA": "protocol",
    "PlausibilityFilter": "plausibility",
    "StreamSettings": "stream",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
