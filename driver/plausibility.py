"""Plausibility of streamed packets: what no arm can send, refused before it becomes a reading.

HCI packets carry no checksum, so a damaged packet can be well formed. The
filter is pure: it is fed each streamed packet with the host time it arrived
and whether the byte after it was a header, keeps the previous packet as its
reference, and says why a packet is implausible (or ``None``). It reads no
port and no clock, so it is tested with hand-worked numbers.

* *framing*: the byte after the packet is payload, not a header (a packet that
  lost bytes, padded with the next one's payload);
* *buttons*: a button the arm does not have is pressed;
* *timer*: the device timer ran ahead of the host's clock by more than
  :data:`TIMER_SLACK_S` since the previous packet;
* *spike*: a joint moved farther than ``max_joint_speed_dps`` allows in the
  time since the previous packet (at least the packet's wire time), plus
  :data:`SPIKE_MARGIN_COUNTS`.

A flip in the low bits of a count that stays within one packet's plausible
motion cannot be told from motion.
"""

from __future__ import annotations

from collections.abc import Sequence

from .protocol import LAYOUTS

#: The fastest a hand turns any joint of the arm: two turns a second, a flick of
#: the stylus (base and shoulder move far slower). One packet time (1.39 ms) at
#: that speed is 1.0°: 45.5 counts at 16384 counts/rev, 22.8 at 8192, 11.4 at 4096.
MAX_JOINT_SPEED_DPS = 720.0
#: Counts a joint may move beyond that speed (the encoder's rounding).
SPIKE_MARGIN_COUNTS = 1
#: How far the device timer may run ahead of the host's clock between two packets:
#: the host stamps a packet when it reads it, so one read late shortens the next
#: interval by that lateness. 20 ms = 18 ticks; a flip of timer bit 5 or above shows.
TIMER_SLACK_S = 0.02
#: One tick of the 14-bit device timer (900 Hz, facts sheet §2), and its wrap (18.2 s).
TIMER_TICK_S = 1.0 / 900.0
TIMER_WRAP_S = 0x4000 * TIMER_TICK_S
#: The reasons :meth:`PlausibilityFilter.check` gives.
REASONS = ("framing", "buttons", "timer", "spike")


class PlausibilityFilter:
    """Refuses streamed packets no arm can send; one per stream (:meth:`reset` between).

    ``counts_per_rev`` and ``supported_buttons`` come from GET_MAXES (0 buttons:
    any allowed); ``baudrate`` gives a packet's wire time, the least time
    between two packets.
    """

    __slots__ = ("_buttons_ok", "_byte_s", "_rates", "_ref", "max_joint_speed_dps")

    def __init__(
        self,
        counts_per_rev: Sequence[int],
        *,
        supported_buttons: int,
        baudrate: int,
        max_joint_speed_dps: float = MAX_JOINT_SPEED_DPS,
    ) -> None:
        if not max_joint_speed_dps > 0:
            raise ValueError(f"max_joint_speed_dps must be positive, got {max_joint_speed_dps}")
        if baudrate <= 0:
            raise ValueError(f"baudrate must be positive, got {baudrate}")
        self.max_joint_speed_dps = float(max_joint_speed_dps)
        turns_per_s = self.max_joint_speed_dps / 360.0
        #: plausible counts per second, per joint (five: the sixth field is not a joint)
        self._rates = tuple(turns_per_s * c for c in tuple(counts_per_rev)[:5])
        self._buttons_ok = supported_buttons or 0x7F
        self._byte_s = 10.0 / baudrate
        self._ref: tuple[float, int | None, tuple[int, ...]] | None = None

    def reset(self) -> None:
        """A new stream: the next packet has no reference to be compared with."""
        self._ref = None

    def check(
        self,
        command: int,
        buttons: int,
        timer: int | None,
        counts: tuple[int, ...],
        t: float,
        framed: bool = True,
    ) -> str | None:
        """Why the packet (header ``command``, arrived at host time ``t``) is implausible, or None.

        Every packet that is framed becomes the reference for the next one,
        refused or not: after a damaged packet the arm is where the next
        genuine one says.
        """
        if not framed:
            return "framing"  # bytes of two packets: not a reference for the next one
        ref = self._ref
        self._ref = (t, timer, counts)
        if buttons & ~self._buttons_ok:
            return "buttons"
        if ref is None:
            return None
        t0, timer0, counts0 = ref
        host_dt = t - t0
        dt = LAYOUTS[command & 0x3F][0] * self._byte_s  # the wire time: a minimum
        if host_dt > TIMER_WRAP_S / 2:  # a quiet stream: the timer may have wrapped
            dt = host_dt
        elif timer is not None and timer0 is not None:
            elapsed = ((timer - timer0) & 0x3FFF) * TIMER_TICK_S
            if elapsed > host_dt + TIMER_SLACK_S:
                return "timer"
            if elapsed > dt:
                dt = elapsed
        elif host_dt > dt:
            dt = host_dt
        for c, c0, rate in zip(counts, counts0, self._rates, strict=False):  # 6 fields, 5 rates
            d = (c - c0) & 0x3FFF
            if d > 0x2000:
                d = 0x4000 - d
            if d > rate * dt + SPIKE_MARGIN_COUNTS:
                return "spike"
        return None


__all__ = [
    "MAX_JOINT_SPEED_DPS",
    "REASONS",
    "SPIKE_MARGIN_COUNTS",
    "TIMER_SLACK_S",
    "TIMER_TICK_S",
    "TIMER_WRAP_S",
    "PlausibilityFilter",
]
