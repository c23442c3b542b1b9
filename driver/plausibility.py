"""Plausibility of streamed packets: what no arm can send, refused before it becomes a reading.

HCI packets carry no checksum, so a damaged packet can be well formed. The
filter is pure: it is fed each streamed packet with the host time it arrived
and whether the byte after it was a header, keeps what it needs of the
packets before, and says why a packet is implausible (or ``None``). It reads
no port and no clock, so it is tested with hand-worked numbers.

* *framing*: the byte after the packet is payload, not a header (a packet that
  lost bytes, padded with the next one's payload);
* *buttons*: a button the arm does not have is pressed;
* *timer*: the device timer says the packet was sent more than
  :data:`TIMER_SLACK_S` later than it can have been, given when the recent
  accepted packets arrived, or than the packet after it in the same read
  (see below);
* *spike*: a joint moved farther than ``max_joint_speed_dps`` allows in the
  time since the previous packet (at least the packet's wire time), plus
  :data:`SPIKE_MARGIN_COUNTS`.

The timer check. The host stamps a packet when it *reads* it, which may be
late (the daemon starved of CPU) but never early. So the offset
``v = t_host - t_device`` of a genuine packet is its transit time plus its
lateness, and the smallest offset of the recent accepted packets is the
earliest arrival they allow. A packet whose offset is below that minimum by
more than the slack claims a device time later than it can have been sent:
its timer is damaged. A flip of bit 5 or above moves it ≥ 35 ms ahead; a flip
that sets it back behind the packets before it (at 720 packets/s any flip of
bit 2 or above) reads as ~18 s ahead, the 14-bit timer wrapping. Lateness only
raises an offset, so a late read costs no genuine packet, neither itself nor
the next. The timer is unwrapped from the accepted packets before it, so a
damaged packet is not the reference for the next one. The minimum slides over
two blocks of :data:`TIMER_BLOCK_S` (O(1) a packet) so that it follows the
device clock's drift. Two consecutive refusals that agree with each other mean
the reference was wrong (a first packet read late): it starts afresh at them.
A stream quiet for half the timer's wrap starts afresh too; its spike check
then takes host time. A packet read late by L would hide a forward flip of up
to L plus the slack, so there is a one-packet look-ahead inside a read: when
the next packet came in the same read, a timer more than the slack later than
that successor's is refused, the successor being one the reference vouches for
(not behind the last accepted packet, nor further past it than two steps of
the stream, host time and the slack allow). A flip goes back at the successor,
a device pause does not, so the look-ahead costs no genuine packet (unless the
successor itself is damaged, right after a pause) and no latency: it waits for
nothing. What it cannot see: a flipped packet that is the last of its read,
which is the one read least late.

A flip in the low bits of a count that stays within one packet's plausible
motion cannot be told from motion, nor a flip of timer bits 0–4 from jitter.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence

from .protocol import LAYOUTS

#: The fastest a hand turns any joint of the arm: two turns a second, a flick of
#: the stylus (base and shoulder move far slower). One packet time (1.39 ms) at
#: that speed is 1.0°: 45.5 counts at 16384 counts/rev, 22.8 at 8192, 11.4 at 4096.
MAX_JOINT_SPEED_DPS = 720.0
#: Counts a joint may move beyond that speed (the encoder's rounding).
SPIKE_MARGIN_COUNTS = 1
#: How much earlier than the recent packets allow a packet's timer may say it was
#: sent: the timer's tick (1.1 ms) and the spread of the line's transit time fit many
#: times over. 20 ms = 18 ticks; a flip of timer bit 5 (32 ticks) or above shows.
TIMER_SLACK_S = 0.02
#: One tick of the 14-bit device timer (900 Hz, facts sheet §2), and its wrap (18.2 s).
TIMER_TICK_S = 1.0 / 900.0
TIMER_WRAP_S = 0x4000 * TIMER_TICK_S
#: The timer reference is the smallest offset over the current block of this much host
#: time and the previous one (0.5-1 s of packets). Long enough to hold an on-time packet
#: through a starved daemon's late reads; short enough that a crystal's drift against the
#: host clock (100 ppm: 0.1 ms in a second) stays far inside the slack, either way.
TIMER_BLOCK_S = 0.5


class Reason(enum.StrEnum):
    """Why :meth:`PlausibilityFilter.check` refused a packet (a ``str``: it keys counters)."""

    FRAMING = "framing"
    BUTTONS = "buttons"
    TIMER = "timer"
    SPIKE = "spike"


#: The reasons :meth:`PlausibilityFilter.check` gives.
REASONS = tuple(Reason)
_FRAMING, _BUTTONS, _TIMER, _SPIKE = REASONS
_SLACK_TICKS = TIMER_SLACK_S / TIMER_TICK_S

_INF = float("inf")


class PlausibilityFilter:
    """Refuses streamed packets no arm can send; one per stream (:meth:`reset` between).

    ``counts_per_rev`` and ``supported_buttons`` come from GET_MAXES (0 buttons:
    any allowed); ``baudrate`` gives a packet's wire time, the least time
    between two packets.
    """

    __slots__ = (
        "_b_dev",
        "_b_t",
        "_block_end",
        "_buttons_ok",
        "_byte_s",
        "_c_dev",
        "_c_v",
        "_counts0",
        "_dev0",
        "_l_dev",
        "_l_step",
        "_l_t",
        "_rates",
        "_t0",
        "_v_floor",
        "_v_last",
        "_v_min",
        "max_joint_speed_dps",
    )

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
        self.reset()

    def reset(self) -> None:
        """A new stream: the next packet has no reference to be compared with."""
        # the previous framed packet, refused or not: the spike check's reference
        self._t0 = -_INF  # none yet: no time limits a first packet's motion
        self._counts0: tuple[int, ...] = ()
        self._dev0: int | None = None  # the device time (ticks) the next one counts from
        # The last accepted packet, and the base the timer is unwrapped from: of the last
        # two accepted, the one with the earlier device time. Arrival and device time in
        # ticks (always the packet's timer modulo the wrap).
        self._l_t = 0.0
        self._l_dev = 0
        self._l_step = 0  # its device time since the accepted packet before it (ticks)
        self._b_t: float | None = None
        self._b_dev = 0
        # the offsets: the last accepted one, this block's minimum, the floor below which
        # a packet is refused (the lesser of this block's and the last one's, less the slack)
        self._v_last = self._v_min = self._v_floor = _INF
        self._block_end = 0.0
        # the previous packet, when it was refused as timer (``_c_v`` None otherwise)
        self._c_dev = 0
        self._c_v: float | None = None

    def check(
        self,
        command: int,
        buttons: int,
        timer: int | None,
        counts: tuple[int, ...],
        t: float,
        framed: bool = True,
        next_timer: int | None = None,
    ) -> Reason | None:
        """Why the packet (header ``command``, arrived at host time ``t``) is implausible, or None.

        ``next_timer`` is the timer of the packet after it when that one came
        in the same read (the look-ahead; None when it did not). Every packet
        that is framed becomes the spike check's reference for the next one,
        refused or not: after a damaged packet the arm is where the next
        genuine one says. Only accepted packets move the timer reference.
        """
        if not framed:
            return _FRAMING  # bytes of two packets: not a reference for the next one
        t0 = self._t0
        counts0 = self._counts0
        dev0 = self._dev0
        self._t0 = t
        self._counts0 = counts
        c_v = self._c_v
        self._c_v = None
        timed = timer is not None
        dev = 0  # the device time in ticks, unwrapped from the base
        v = 0.0  # the offset: host time less device time
        judged = False  # the timer is checked against a reference older than this packet
        if timer is not None:
            b_t = self._b_t
            if b_t is None or t - b_t > TIMER_WRAP_S / 2:
                # a new stream, or a quiet one whose timer may have wrapped: host time
                # is all there is, and this packet's timer starts the reference
                dev = timer
                v = t - dev * TIMER_TICK_S
                self._anchor(t, dev, v, v)
                dev0 = None  # counted from another base: the spike check takes host time
            else:
                dev = self._b_dev + ((timer - self._b_dev) & 0x3FFF)
                v = t - dev * TIMER_TICK_S
                judged = True
        if buttons & ~self._buttons_ok:
            self._dev0 = self._l_dev if timed else None
            return _BUTTONS
        if judged and v < self._v_floor:
            if self._timer_refused(t, dev, v, c_v):
                # When this one was sent is unknown, but after the last accepted packet:
                # its successor counts the time since that one.
                self._dev0 = self._l_dev
                return _TIMER
            judged = False  # the reference starts afresh at this packet
        elif judged and next_timer is not None and self._ahead_of_next(t, dev, next_timer):
            self._dev0 = self._l_dev
            return _TIMER
        self._dev0 = dev if timed else None
        # (Ternaries, not if statements, below: the same work, and the method stays
        # within the complexity limit without the cost of a call.)
        dt = LAYOUTS[command & 0x3F][0] * self._byte_s  # the wire time: a minimum
        if timed and dev0 is not None:
            elapsed = (dev - dev0) * TIMER_TICK_S
            # nor more than the host's time and the slack: a timer ahead by less than
            # the timer check sees (a late read hides as much) does not loosen this one
            cap = t - t0 + TIMER_SLACK_S
            elapsed = elapsed if elapsed < cap else cap
            dt = elapsed if elapsed > dt else dt
        else:  # host time (infinite for a first packet, which has no counts to compare)
            dt = t - t0 if t - t0 > dt else dt
        for c, c0, rate in zip(counts, counts0, self._rates, strict=False):  # 6 fields, 5 rates
            d = (c - c0) & 0x3FFF  # the joint moved d or 0x4000 - d counts, the lesser
            limit = rate * dt + SPIKE_MARGIN_COUNTS
            if d > limit and 0x4000 - d > limit:
                return _SPIKE
        if judged:
            # Accepted: the base becomes the earlier of this and the last accepted. A timer
            # a few ticks ahead (bits 0-4 flipped, within the slack) is accepted; were it
            # the base, the genuine packets after it would read as gone back. Likewise the
            # minimum takes the larger offset of two consecutive accepted packets: such a
            # packet lowers nothing, a genuine shift (two packets alike) moves it at once.
            if dev < self._l_dev:
                self._b_t = t
                self._b_dev = dev
            else:
                self._b_t = self._l_t
                self._b_dev = self._l_dev
            self._l_t = t
            self._l_step = dev - self._l_dev
            self._l_dev = dev
            pair = v if v > self._v_last else self._v_last
            self._v_last = v
            if t >= self._block_end:  # a new block: the last one's minimum, then forgotten
                floor = self._v_min
                self._v_min = pair
                self._block_end = t + TIMER_BLOCK_S
                self._v_floor = (pair if pair < floor else floor) - TIMER_SLACK_S
            elif pair < self._v_min:
                self._v_min = pair
                low = pair - TIMER_SLACK_S
                self._v_floor = low if low < self._v_floor else self._v_floor
        return None

    def _ahead_of_next(self, t: float, dev: int, next_timer: int) -> bool:
        """Is this packet's timer later than its successor's, which the reference vouches for?

        A genuine packet is sent before the next one; a forward flip puts it
        after. The successor is believed when it lies after the last accepted
        packet by no more than two of the stream's steps (the last accepted
        one's), host time since then and the slack: where this packet should
        have been but for the flip. A successor flipped back behind the last
        accepted packet unwraps ~18 s ahead, and one after a device pause
        before this packet lies far past it, so neither costs this packet.
        """
        nxt = self._b_dev + ((next_timer - self._b_dev) & 0x3FFF)
        if dev - nxt <= _SLACK_TICKS:
            return False
        lead = nxt - self._l_dev
        return 0 <= lead <= 2 * self._l_step + (t - self._l_t) / TIMER_TICK_S + _SLACK_TICKS

    def _timer_refused(self, t: float, dev: int, v: float, c_v: float | None) -> bool:
        """A packet below the floor: refused (True), or the reference was wrong (False).

        Two consecutive packets below it that agree with each other (the second
        not behind the first, their offsets within the slack) say the reference
        came from a packet that was itself read late, not that both are
        damaged: the reference starts afresh at the second, which is accepted.
        A single damaged packet costs itself only, a wrong reference one packet.
        """
        if c_v is None or dev < self._c_dev or abs(v - c_v) > TIMER_SLACK_S:
            self._c_dev = dev
            self._c_v = v
            return True
        self._anchor(t, dev, v, v if v > c_v else c_v)
        return False

    def _anchor(self, t: float, dev: int, v: float, v_min: float) -> None:
        """Start the timer reference afresh at this packet, with minimum offset ``v_min``."""
        self._l_t = self._b_t = t
        self._l_dev = self._b_dev = dev
        self._l_step = 0
        self._v_last = v
        self._v_min = v_min
        self._v_floor = v_min - TIMER_SLACK_S
        self._block_end = t + TIMER_BLOCK_S


__all__ = [
    "MAX_JOINT_SPEED_DPS",
    "REASONS",
    "SPIKE_MARGIN_COUNTS",
    "TIMER_BLOCK_S",
    "TIMER_SLACK_S",
    "TIMER_TICK_S",
    "TIMER_WRAP_S",
    "PlausibilityFilter",
    "Reason",
]
