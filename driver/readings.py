"""The values an arm session hands out: readings, pedal events, what the arm is, counters.

Plain values with no I/O and no pyserial, so that whoever consumes a stream
(the daemon's listeners, the calibration's collection, a test) can name them
without opening a port. :class:`~.arm.Arm` makes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

from .params import DH05Block


class JointReading(NamedTuple):
    """One decoded packet: what the encoders said and when it arrived.

    A named tuple (immutable, fields by name), not a dataclass: one is made
    for every packet, 720 a second, and a tuple is made in a fifth of the time.
    """

    seq: int  # host-side sequence number, +1 per decoded packet
    t: float  # time.monotonic() when the packet's last byte was read
    t_device: int | None  # 14-bit device timer ticks when requested, else None
    counts: tuple[int, ...]  # raw encoder counts as received (6 fields on a 5-DOF arm)
    joint_deg: tuple[float, float, float, float, float]  # (count & max)·360/cpr
    buttons: int  # bit 0 right/single pedal, bit 1 left pedal


@dataclass(frozen=True, slots=True)
class ButtonEvent:
    """A pedal pressed or released, emitted before the reading that carried it."""

    seq: int
    t: float
    button: int  # bit index (0 = right/single pedal, 1 = left)
    pressed: bool
    buttons: int  # the new full bitmask


@dataclass(frozen=True)
class ArmInfo:
    """Everything sign-on and the info queries learned about the arm."""

    product_id: str
    product_name: str
    model_name: str
    serial: str
    comment: str
    param_format: str
    version: str
    counts_per_rev: tuple[int, ...]
    supported_buttons: int
    dh05: DH05Block | None

    def identity(self) -> dict[str, str]:
        """The identity strings, e.g. for a calibration file's ``arm`` section."""
        return {"product": self.product_name, "model": self.model_name, "serial": self.serial}


@dataclass(slots=True)
class ArmStats:
    """Counters since the ``Arm`` was made (they survive closing and opening again)."""

    packets: int = 0
    decode_errors: int = 0
    bytes_in: int = 0
    #: streamed packets refused as implausible, and by reason
    #: (``framing``, ``buttons``, ``timer``, ``spike``: :class:`~.plausibility.Reason`)
    implausible: int = 0
    implausible_by: dict[str, int] = field(default_factory=dict)


__all__ = ["ArmInfo", "ArmStats", "ButtonEvent", "JointReading"]
