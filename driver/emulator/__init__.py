"""The emulated arm: the device side of the HCI codec on a real pty or TCP port.

* :mod:`._device`: the device model on ``Connection(DEVICE)``: what the arm
  answers (sign-on, identity, replies, streams), told the time;
* :mod:`._emulator`: :class:`Emulator`, that device served on a line by one
  thread, with the clock, the pacing and the journal;
* :mod:`._lines`: the pseudo-terminal and TCP ends of the line;
* :mod:`._faults`: :class:`FaultInjector`, what a bad cable or a power cut does (:class:`Fault`);
* :mod:`._sources`: the joint sources the driver ships (static, wandering), and
  :class:`OffsetSource`, any source with its joints' zeros moved.

Build emulated arms by URL (``emulator://?preset=NAME``, see
:mod:`idcmm.driver.urlhandler.protocol_emulator`): that is the one place that
picks a preset's joint source, identity and parameter block.
"""

from ._device import IDENTITY_MAX_BYTES, check_identity
from ._emulator import DEFAULT_COUNTS_PER_REV, DEFAULT_IDENTITY, Emulator, PacketRecord
from ._faults import Fault, FaultInjector
from ._sources import JointSource, OffsetSource, StaticSource, WanderingSource

__all__ = [
    "DEFAULT_COUNTS_PER_REV",
    "DEFAULT_IDENTITY",
    "IDENTITY_MAX_BYTES",
    "Emulator",
    "Fault",
    "FaultInjector",
    "JointSource",
    "OffsetSource",
    "PacketRecord",
    "StaticSource",
    "WanderingSource",
    "check_identity",
]
