"""The emulated arm's device model: what a MicroScribe does with each request.

It sits on ``Connection(DEVICE)`` and the same events as the driver, and knows
neither threads nor lines nor pacing (the emulator around it owns those): it
is told the time and the host's line rate and answers with the bytes to send.
It behaves as the facts sheet says (``shared/protocol/HCI.md``): it locks onto
the baud after a few ``IMMC`` attempts after power-up, never below 9600 baud;
answers ``BEGIN`` with its product id, every config command, standard packets
for every command byte, REPORT_MOTION with delay and thresholds; 14-bit
counts with winding and pedal bits. A config code past 0xD3 gets no answer (it
still ends a stream, as any command does). EEPROM writes are acknowledged but
not applied: the SDK no longer allows them either.

It knows no kinematics: a *joint source* gives five sensor angles θ in
degrees and the buttons; counts are ``round(θ/360·cpr)`` wrapped to 14 bits.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from .. import protocol as P
from ..params import DAN_3DX_BLOCK, DH05Block
from ..protocol import (
    Begin,
    ConfigRequest,
    Echo,
    EndSession,
    Event,
    ExtParams,
    HomeRef,
    InsertMarker,
    MarkerEcho,
    Maxes,
    MotionStarted,
    ParamBlock,
    PasswordArguments,
    PasswordReply,
    PasswordSubmitted,
    ProductId,
    ReportMotion,
    SetBaud,
    SignOnAttempt,
    SignOnEcho,
    StandardPacket,
    StandardRequest,
    StringReply,
    UnknownCommand,
)
from ._sources import JointSource

log = logging.getLogger(__name__)

#: The 3DX that DAN captured (facts sheet §6).
DEFAULT_IDENTITY: dict[str, str] = {
    "product_name": "MicroScribe3D",
    "product_id": "MSCR",
    "model_name": "DX",
    "serial": "40937",
    "comment": "Standard+Beta",
    "param_format": "Format DH0.5",
    "version": "HCI 2.0",
}
DEFAULT_COUNTS_PER_REV = (16384, 16384, 8192, 4096, 4096)
#: What the unused sixth encoder field (stylus roll) always reads on a 3DX.
ANGLE5_CONSTANT = 8416
TIMER_HZ = 900.0  # one tick is about 1.111 ms
SUPPORTED_BUTTONS = 0x03
#: IMMC attempts needed after power-up or a baud change ("3 to 6" in the SDK's notes).
AUTOBAUD_ATTEMPTS = 3

_STRING_FIELDS = {
    P.GET_PROD_NAME: "product_name",
    P.GET_PROD_ID: "product_id",
    P.GET_MODEL_NAME: "model_name",
    P.GET_SERNUM: "serial",
    P.GET_COMMENT: "comment",
    P.GET_PRM_FORMAT: "param_format",
    P.GET_VERSION: "version",
}
#: Events that do not end a running stream (they belong to a sign-on or a password flow).
_KEEPS_STREAM = (SignOnAttempt, Begin, PasswordSubmitted, PasswordArguments)


@dataclass(frozen=True, slots=True)
class Packet:
    """A standard packet the device made: its bytes and what went into them."""

    data: bytes
    t: float  # the time it was sampled
    counts: tuple[int, ...]
    joint_deg: tuple[float, ...]
    buttons: int


@dataclass(frozen=True, slots=True)
class BaudChange:
    """The line rate changes here, between the outputs before and after it."""

    baud: int


Output = bytes | Packet | BaudChange


class Device:
    """The arm behind the line: requests in, outputs out, in line order.

    An output is bytes to send, a :class:`Packet` (bytes with what went into
    them), or a :class:`BaudChange`, applied by whoever paces the line when it
    gets there (SET_BAUD's echo still goes out at the old rate).
    """

    def __init__(
        self,
        source: JointSource,
        *,
        identity: Mapping[str, str] | None = None,
        dh05: DH05Block | None = None,
        counts_per_rev: Sequence[int] = DEFAULT_COUNTS_PER_REV,
        baudrate: int = 115200,
        autobaud_attempts: int = AUTOBAUD_ATTEMPTS,
        now: float = 0.0,
    ) -> None:
        if len(counts_per_rev) != 5 or any(c <= 0 or c > 16384 for c in counts_per_rev):
            raise ValueError(f"counts_per_rev must be 5 values in 1…16384, got {counts_per_rev}")
        if baudrate not in P.AUTOBAUD_RATES:
            raise ValueError(f"baudrate must be one of {P.AUTOBAUD_RATES}, got {baudrate}")
        ident = dict(DEFAULT_IDENTITY)
        if identity:
            unknown = set(identity) - set(ident)
            if unknown:
                raise ValueError(
                    f"unknown identity fields {sorted(unknown)}; known: {sorted(ident)}"
                )
            ident.update(identity)
        self.source = source
        self.identity = ident
        self.dh05 = dh05 if dh05 is not None else DAN_3DX_BLOCK
        self.counts_per_rev = tuple(int(c) for c in counts_per_rev)
        self.default_baudrate = baudrate
        self.baudrate = baudrate
        self.autobaud_attempts = autobaud_attempts
        self.conn = P.Connection(P.DEVICE)
        #: the REPORT_MOTION running, or None
        self.stream: ReportMotion | None = None
        self.last_counts: tuple[int, ...] = ()
        self.last_buttons = 0
        self._attempts = 0
        self._attempts_needed = autobaud_attempts
        self._t0 = now

    def power_cycle(self, now: float) -> None:
        """Power lost and back: session, stream, baud lock and timer start again."""
        self.conn.start_signon()
        self.stream = None
        self._attempts = 0
        self._attempts_needed = self.autobaud_attempts
        self.baudrate = self.default_baudrate
        self._t0 = now

    # ---------------------------------------------------------------- requests
    def answer(self, ev: Event, now: float, host_baud: int | None) -> list[Output]:
        """What the device sends for request ``ev`` (possibly nothing)."""
        if not isinstance(ev, _KEEPS_STREAM):
            self.stream = None  # any new command ends a stream
        send = self.conn.send
        if isinstance(ev, SignOnAttempt):
            return self._signon(host_baud)
        if isinstance(ev, Begin):
            return [send(ProductId(self.identity["product_id"]))]
        if isinstance(ev, StandardRequest):
            return [self.packet(ev.command, now)]
        if isinstance(ev, ConfigRequest):
            reply = self._config(ev.command)
            return [] if reply is None else [send(reply)]
        if isinstance(ev, ReportMotion):
            if ev.command & P.CONFIG_BIT:
                log.debug("emulator: REPORT_MOTION with config byte 0x%02X ignored", ev.command)
                return []
            self.stream = ev
            # changes count from the registers as they are when the command arrives
            joint_deg, buttons = self.source.sample(now)
            self.last_counts = tuple(self.counts(joint_deg, 5))
            self.last_buttons = buttons
            return [send(MotionStarted(ev.command))]
        if isinstance(ev, InsertMarker):
            return [send(MarkerEcho(ev.marker))]
        if isinstance(ev, SetBaud):
            new = P.BAUD_CODES[ev.code & 0x37]
            log.info("emulator: SET_BAUD 0x%02X, %d baud after the echo", ev.code, new)
            return [send(Echo(P.SET_BAUD)), BaudChange(new)]  # the echo at the old rate
        if isinstance(ev, EndSession):
            if self.conn.state is P.State.ENDING:  # a session's end is echoed; a sign-on's not
                return [send(Echo(P.END_SESSION))]
            return []
        if isinstance(ev, PasswordSubmitted):
            ok = ev.password.decode("latin-1") == self.identity["serial"]
            return [send(PasswordReply(ev.command, ok))]
        if isinstance(ev, PasswordArguments):
            log.info("emulator: 0x%02X arguments ignored (EEPROM is write-protected)", ev.command)
        elif isinstance(ev, UnknownCommand):
            log.debug("emulator: unknown command 0x%02X ignored", ev.command)
        return []

    def _signon(self, host_baud: int | None) -> list[Output]:
        if host_baud is not None and host_baud < P.AUTOBAUD_RATES[0]:
            # the arm's autobaud knows nothing below 9600: it hears noise, says nothing
            log.debug("emulator: IMMC at %d baud ignored (9600 at least)", host_baud)
            return []
        self._attempts += 1
        if self._attempts < self._attempts_needed:
            return []
        self._attempts = 0
        self._attempts_needed = 1  # locked at this rate until power-off
        echo = self.conn.send(SignOnEcho())
        return [echo] if host_baud is None else [BaudChange(host_baud), echo]

    def _config(self, cmd: int) -> Event | None:
        field = _STRING_FIELDS.get(cmd)
        if field is not None:
            return StringReply(cmd, self.identity[field])
        if cmd == P.GET_MAXES:
            encoder_max = (*(c - 1 for c in self.counts_per_rev), 0)
            return Maxes(SUPPORTED_BUTTONS, 0x3FFF, (0,) * 8, 0, encoder_max)
        if cmd == P.GET_PARAMS:
            return ParamBlock(self.dh05.to_bytes())
        if cmd == P.GET_EXT_PARAMS:
            if "Beta" not in self.identity["comment"]:
                return None  # no extension block: a 3DX without β does not answer
            return ExtParams(self.dh05.beta_bytes())
        if cmd == P.GET_HOME_REF:
            return HomeRef((0,) * 6)
        return Echo(cmd)  # HOME_POS and the start of a password flow: echo only

    # ----------------------------------------------------------------- packets
    def counts(self, joint_deg: Sequence[float], n_enc: int) -> list[int]:
        """The encoder fields a packet with ``n_enc`` of them carries for these angles."""
        counts = [
            round(joint_deg[i] / 360.0 * cpr) & 0x3FFF for i, cpr in enumerate(self.counts_per_rev)
        ]
        if n_enc >= 6:
            counts.append(ANGLE5_CONSTANT)
        if n_enc >= 7:
            counts.append(0)  # the rotary table is not fitted
        return counts[:n_enc]

    def packet(
        self, command: int, now: float, sample: tuple[Sequence[float], int] | None = None
    ) -> Packet:
        """The packet answering ``command`` at ``now`` (from ``sample``, else the source)."""
        joint_deg, buttons = sample if sample is not None else self.source.sample(now)
        _, has_timer, n_an, _, n_enc = P.LAYOUTS[command & 0x3F]
        counts = self.counts(joint_deg, max(n_enc, 5))
        timer = int((now - self._t0) * TIMER_HZ) & 0x3FFF if has_timer else None
        fields = tuple(counts[:n_enc])
        data = self.conn.send(StandardPacket(command, buttons & 0x7F, timer, (0,) * n_an, fields))
        self.last_counts = tuple(counts)
        self.last_buttons = buttons
        return Packet(data, now, fields, tuple(float(x) for x in joint_deg), buttons & 0x7F)

    def changed_packet(self, now: float) -> Packet | None:
        """A change-triggered stream's packet, if the joints or a masked button changed."""
        rm = self.stream
        assert rm is not None
        sample = self.source.sample(now)
        counts = self.counts(sample[0], 5)
        changed = (sample[1] ^ self.last_buttons) & rm.button_mask
        if not changed:
            for i, th in enumerate(rm.encoder_thresholds[:5]):
                if th and i < len(self.last_counts):
                    d = (counts[i] - self.last_counts[i]) % 0x4000
                    if min(d, 0x4000 - d) >= th:
                        changed = 1
                        break
        return self.packet(rm.command, now, sample) if changed else None


__all__ = [
    "ANGLE5_CONSTANT",
    "AUTOBAUD_ATTEMPTS",
    "DEFAULT_COUNTS_PER_REV",
    "DEFAULT_IDENTITY",
    "SUPPORTED_BUTTONS",
    "TIMER_HZ",
    "BaudChange",
    "Device",
    "Output",
    "Packet",
]
