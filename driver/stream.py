"""Stream settings: the REPORT_MOTION a session runs, as one typed value.

The daemon's configuration (``[stream]`` in idcmmd.toml) converts to it; the
arm keeps it to know which packets to expect and to restart the stream after a
keep-alive round trip.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class StreamSettings:
    """REPORT_MOTION at a fixed rate (``min_change_counts`` 0) or on change.

    At a fixed rate the device sends one packet per ``delay_ms`` (0: as fast as
    the line allows) and the button mask is not sent, because any non-zero
    trigger byte turns fixed-rate mode off; every packet carries the buttons
    anyway. On change, a packet follows a change of ``min_change_counts`` on any
    of the five joints, or a click of a button in ``button_mask``. ``timer``
    asks for the device timer in every packet (header 0xA3 rather than 0x83).
    """

    delay_ms: int = 0
    timer: bool = True
    min_change_counts: int = 0
    button_mask: int = 0x03

    def __post_init__(self) -> None:
        if not 0 <= self.delay_ms <= 0xFFFF:
            raise ValueError(f"delay_ms must be 0…65535, got {self.delay_ms}")
        if not 0 <= self.min_change_counts <= 0xFFFF:
            raise ValueError(f"min_change_counts must be 0…65535, got {self.min_change_counts}")
        if not 0 <= self.button_mask <= 0x7F:
            raise ValueError(f"button_mask must be 0…127, got {self.button_mask}")

    @property
    def fixed_rate(self) -> bool:
        return self.min_change_counts == 0

    @property
    def command(self) -> int:
        """The standard command the stream reports (bit 7 clear, as the host sends it)."""
        return 0x23 if self.timer else 0x03


__all__ = ["StreamSettings"]
