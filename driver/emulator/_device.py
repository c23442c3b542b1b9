"""The emulated arm's device model: what a MicroScribe does with each request.

It sits on ``Connection(DEVICE)`` and the same events as the driver, and knows
neither threads nor lines nor pacing (the emulator around it owns those): it
is told the time and the host's line rate and answers with the bytes to send.
It behaves as the facts sheet says (``shared/protocol/HCI.md``):

* baud detection: after power-up, and again after a session's END_SESSION,
  it locks onto the host's rate after a few ``IMMC`` attempts
  (``autobaud_attempts``; the SDK's notes say 3 to 6), and only at a rate its
  autobaud knows (9600 … 115 200); locked, it hears bytes at any other rate as
  noise (:meth:`hears`), until END_SESSION or power-off. Locked and not yet in
  a session, it echoes every further attempt at once;
* it answers ``BEGIN`` with its product id, every config command, standard
  packets for every command byte, REPORT_MOTION with delay and thresholds;
  14-bit counts with winding and pedal bits. A config code past 0xD3 gets no
  answer (it still ends a stream, as any command does);
* SET_BAUD is echoed at the old rate, the echo alone (the manual's word; the
  SDK's ``packet_size`` counts one byte after it, as for INSERT_MARKER, but
  its ``hci_change_baud`` reads nothing, its parser has no case for it, and no
  capture shows one); then the device switches;
* HOME_POS reloads the angle registers with the home counts: from then on the
  registers read ``home_counts`` where the arm stands now. Power-up preloads
  them too. Unless given, the home counts are those of the pose the emulated
  arm is powered up in (its rest): its registers start as the joint source
  says;
* EEPROM writes are acknowledged but not applied: the SDK no longer allows
  them either. Identity strings fit the SDK's 32-byte buffers (31 bytes and
  the NUL).

It knows no kinematics: a *joint source* gives five sensor angles θ in
degrees and the buttons; counts are ``round(θ/360·cpr)`` (plus the offset a
HOME_POS set) wrapped to 14 bits.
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
#: IMMC attempts needed after power-up or END_SESSION ("3 to 6" in the SDK's notes).
AUTOBAUD_ATTEMPTS = 3
#: The longest identity string: the SDK reads each into a 32-byte buffer, NUL included.
IDENTITY_MAX_BYTES = 31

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
        home_counts: Sequence[int] | None = None,
        now: float = 0.0,
    ) -> None:
        if len(counts_per_rev) != 5 or any(c <= 0 or c > 16384 for c in counts_per_rev):
            raise ValueError(f"counts_per_rev must be 5 values in 1…16384, got {counts_per_rev}")
        if baudrate not in P.AUTOBAUD_RATES:
            raise ValueError(f"baudrate must be one of {P.AUTOBAUD_RATES}, got {baudrate}")
        if not 1 <= autobaud_attempts <= 6:
            raise ValueError(f"autobaud_attempts must be 1…6, got {autobaud_attempts}")
        ident = dict(DEFAULT_IDENTITY)
        if identity:
            unknown = set(identity) - set(ident)
            if unknown:
                raise ValueError(
                    f"unknown identity fields {sorted(unknown)}; known: {sorted(ident)}"
                )
            ident.update(identity)
        for name, text in ident.items():
            check_identity(name, text)
        if home_counts is not None and (
            len(home_counts) != 5 or any(not 0 <= c <= 0x3FFF for c in home_counts)
        ):
            raise ValueError(f"home_counts must be 5 values in 0…16383, got {home_counts}")
        self.source = source
        self.identity = ident
        self.dh05 = dh05 if dh05 is not None else DAN_3DX_BLOCK
        self.counts_per_rev = tuple(int(c) for c in counts_per_rev)
        self.default_baudrate = baudrate
        self.baudrate = baudrate
        self.autobaud_attempts = autobaud_attempts
        #: what power-up and HOME_POS load into the registers (None: the counts at power-up)
        self.home_counts = None if home_counts is None else tuple(int(c) for c in home_counts)
        self.conn = P.Connection(P.DEVICE)
        #: the REPORT_MOTION running, or None
        self.stream: ReportMotion | None = None
        self.last_counts: tuple[int, ...] = ()
        self.last_buttons = 0
        #: the baud detection is over: bytes at another rate than ``baudrate`` are noise
        self.locked = False
        self._attempts = 0
        self._t0 = now  # power-up: the timer's zero, the pose the home counts default to
        self._rest: tuple[int, ...] | None = None  # the source's counts at power-up
        self._offset = self._loaded(now)  # registers less the source's counts

    def power_cycle(self, now: float) -> None:
        """Power lost and back: session, stream, baud lock, registers and timer start again."""
        self.conn.start_signon()
        self.stream = None
        self._detect_baud()
        self.baudrate = self.default_baudrate
        self._t0 = now
        self._rest = None
        self._offset = self._loaded(now)

    def hears(self, host_baud: int | None) -> bool:
        """Do bytes at the host's rate reach the device as bytes (else noise, both ways)?

        Detecting the baud, any rate the autobaud knows; locked, only its own.
        ``None`` (a TCP line has no rate) always.
        """
        if host_baud is None:
            return True
        if self.locked:
            return host_baud == self.baudrate
        return host_baud in P.AUTOBAUD_RATES

    def _detect_baud(self) -> None:
        """Back to the power-up baud detection (after power-up or END_SESSION)."""
        self.locked = False
        self._attempts = 0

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
            if ev.command == P.HOME_POS:
                self._home(now)
            reply = self._config(ev.command)
            return [] if reply is None else [send(reply)]
        if isinstance(ev, ReportMotion):
            return self._report_motion(ev, now)
        if isinstance(ev, InsertMarker):
            return [send(MarkerEcho(ev.marker))]
        if isinstance(ev, SetBaud):
            new = P.BAUD_CODES[ev.code & 0x37]
            log.info("emulator: SET_BAUD 0x%02X, %d baud after the echo", ev.code, new)
            return [send(Echo(P.SET_BAUD)), BaudChange(new)]  # the echo at the old rate
        if isinstance(ev, EndSession):
            return self._end_session()
        if isinstance(ev, PasswordSubmitted):
            ok = ev.password.decode("latin-1") == self.identity["serial"]
            return [send(PasswordReply(ev.command, ok))]
        if isinstance(ev, PasswordArguments):
            log.info("emulator: 0x%02X arguments ignored (EEPROM is write-protected)", ev.command)
        elif isinstance(ev, UnknownCommand):
            log.debug("emulator: unknown command 0x%02X ignored", ev.command)
        return []

    def _report_motion(self, ev: ReportMotion, now: float) -> list[Output]:
        if ev.command & P.CONFIG_BIT:
            log.debug("emulator: REPORT_MOTION with config byte 0x%02X ignored", ev.command)
            return []
        self.stream = ev
        # changes count from the registers as they are when the command arrives
        joint_deg, buttons = self.source.sample(now)
        self.last_counts = tuple(self.counts(joint_deg, 5))
        self.last_buttons = buttons
        return [self.conn.send(MotionStarted(ev.command))]

    def _end_session(self) -> list[Output]:
        if self.conn.state is not P.State.ENDING:
            # the C5 of an IMMC attempt sent before the host saw the echo: no session to
            # end, the rate still right; the device stays locked and echoes the next IMMC
            return []
        echo = self.conn.send(Echo(P.END_SESSION))  # the session's end is echoed ...
        self._detect_baud()  # ... and the power-up baud detection starts again
        return [echo]

    def _signon(self, host_baud: int | None) -> list[Output]:
        if not self.hears(host_baud):
            # the autobaud knows 9600 … 115 200 only: at another rate it hears noise
            log.debug("emulator: IMMC at %s baud is noise to the device", host_baud)
            return []
        if not self.locked:
            self._attempts += 1
            if self._attempts < self.autobaud_attempts:
                return []
            self._attempts = 0
            self.locked = True  # at this rate until END_SESSION or power-off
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

    def _home(self, now: float) -> None:
        """HOME_POS: the registers read the home counts where the arm stands now."""
        self._offset = self._loaded(now)
        log.info("emulator: HOME_POS, registers reloaded with the home counts")

    def _loaded(self, now: float) -> tuple[int, ...]:
        """The offset that makes the registers read the home counts at ``now`` (the preload).

        Without stored ``home_counts`` the home counts are those of the pose the
        arm was powered up in (its rest): the offset is zero at power-up, and the
        source is not sampled then.
        """
        if self.home_counts is None:
            if now == self._t0:
                return (0,) * 5
            home = self._rest_counts()
        else:
            home = self.home_counts
        raw = self._raw(self.source.sample(now)[0])
        return tuple((h - r) & 0x3FFF for h, r in zip(home, raw, strict=True))

    def _rest_counts(self) -> tuple[int, ...]:
        """The source's counts at power-up, asked for at its first packet or HOME_POS.

        A source that is a function of time answers for the power-up time; one
        that is not (a test's hand-set joints) for the first time it is asked.
        """
        if self._rest is None:
            self._rest = tuple(self._raw(self.source.sample(self._t0)[0]))
        return self._rest

    # ----------------------------------------------------------------- packets
    def _raw(self, joint_deg: Sequence[float]) -> list[int]:
        """The five joints' counts as the source's angles give them (no HOME_POS offset)."""
        return [round(joint_deg[i] / 360.0 * c) & 0x3FFF for i, c in enumerate(self.counts_per_rev)]

    def counts(self, joint_deg: Sequence[float], n_enc: int) -> list[int]:
        """The encoder fields a packet with ``n_enc`` of them carries for these angles."""
        off = self._offset
        counts = [(c + o) & 0x3FFF for c, o in zip(self._raw(joint_deg), off, strict=True)]
        if self._rest is None and self.home_counts is None:
            self._rest_counts()  # the home pose, before the arm moves on from it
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


def check_identity(name: str, text: str) -> None:
    """An identity string the arm can hold: Latin-1, no NUL, at most 31 bytes (ValueError)."""
    try:
        data = text.encode("latin-1")
    except UnicodeEncodeError:
        raise ValueError(f"identity {name} must be Latin-1 text, got {text!r}") from None
    if b"\0" in data or not 0 < len(data) <= IDENTITY_MAX_BYTES:
        raise ValueError(
            f"identity {name} must be 1…{IDENTITY_MAX_BYTES} bytes without NUL (the SDK's "
            f"32-byte buffer), got {len(data)}: {text!r}"
        )


__all__ = [
    "ANGLE5_CONSTANT",
    "AUTOBAUD_ATTEMPTS",
    "DEFAULT_COUNTS_PER_REV",
    "DEFAULT_IDENTITY",
    "IDENTITY_MAX_BYTES",
    "SUPPORTED_BUTTONS",
    "TIMER_HZ",
    "BaudChange",
    "Device",
    "Output",
    "Packet",
    "check_identity",
]
