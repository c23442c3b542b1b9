"""Command bytes, packet layouts and baud codes of the HCI protocol (facts sheet §2–3).

A command byte with bit 7 set is a reply header; bit 6 set makes it a config
command (0xC0–0xD3; 0x40–0x53 are the same commands with bit 7 clear). A
standard command asks for a packet whose layout bits 5–0 describe: timer,
analog controllers, encoder fields. Everything here is plain data and pure
functions, shared by readers, writers and the state machine.
"""

from __future__ import annotations

from typing import Final

PACKET_MARKER = 0x80
CONFIG_BIT = 0x40
TIMER_BIT = 0x20
FUTURE_BIT = 0x10
ANALOG_BITS = 0x0C
ENCODER_BITS = 0x03

GET_PARAMS = 0xC0
GET_HOME_REF = 0xC1
HOME_POS = 0xC2
SET_HOME = 0xC3
SET_BAUD = 0xC4
END_SESSION = 0xC5
GET_MAXES = 0xC6
SET_PARAMS = 0xC7
GET_PROD_NAME = 0xC8
GET_PROD_ID = 0xC9
GET_MODEL_NAME = 0xCA
GET_SERNUM = 0xCB
GET_COMMENT = 0xCC
GET_PRM_FORMAT = 0xCD
GET_VERSION = 0xCE
REPORT_MOTION = 0xCF
SET_HOME_REF = 0xD0
RESTORE_FACTORY = 0xD1
INSERT_MARKER = 0xD2
GET_EXT_PARAMS = 0xD3
LAST_CONFIG = GET_EXT_PARAMS

STRING_COMMANDS: Final = frozenset(range(GET_PROD_NAME, GET_VERSION + 1))
PASSWORD_COMMANDS: Final = frozenset((SET_HOME, SET_PARAMS, SET_HOME_REF, RESTORE_FACTORY))
#: Argument bytes after an accepted password. Not documented: SET_HOME and
#: SET_HOME_REF follow the SDK (it sends 2 × 7 bytes), SET_PARAMS a DH0.5 block.
PASSWORD_ARGUMENTS: Final = {SET_HOME: 14, SET_HOME_REF: 14, SET_PARAMS: 36, RESTORE_FACTORY: 0}
ECHO_ONLY: Final = frozenset((HOME_POS, SET_BAUD, END_SESSION))
#: Fixed-size arguments of plain config commands.
CONFIG_ARGUMENTS: Final = {SET_BAUD: 1, REPORT_MOTION: 24, INSERT_MARKER: 1}
#: Config commands that take no argument bytes and are no password command.
ARGLESS_CONFIG: Final = (
    frozenset(c for c in range(GET_PARAMS, LAST_CONFIG + 1) if c not in CONFIG_ARGUMENTS)
    - PASSWORD_COMMANDS
    - {END_SESSION}
)

SIGNON: Final = b"IMMC"
BEGIN: Final = b"BEGIN"
#: The sign-on attempt the SDK repeats: END_SESSION first, in case a session is open.
SIGNON_ATTEMPT: Final = bytes([END_SESSION]) + SIGNON
MAX_STRING = 64  # the SDK buffers 32; allow slack, refuse runaway strings
MAX_BLOCK = 64
DEFAULT_MAX_BUFFER = 16384

#: SET_BAUD codes (68HC11 BAUD register, 7.3728 MHz crystal) -> baud.
BAUD_CODES: Final = {
    (pre << 4) | div: rate
    for pre, rates in enumerate(
        (
            (115200, 57600, 28800, 14400, 7200, 3600, 1800, 900),
            (38400, 19200, 9600, 4800, 2400, 1200, 600, 300),
            (28800, 14400, 7200, 3600, 1800, 900, 450, 225),
            (8862, 4431, 2215, 1108, 554, 277, 138, 69),
        )
    )
    for div, rate in enumerate(rates)
}
#: The rates the device autobauds to, and the SET_BAUD code the SDK uses for each.
AUTOBAUD_RATES: Final = (9600, 14400, 19200, 28800, 38400, 57600, 115200)
BAUD_CODE_FOR: Final = {
    115200: 0x00,
    57600: 0x01,
    28800: 0x02,
    14400: 0x03,
    38400: 0x10,
    19200: 0x11,
    9600: 0x12,
}

_ANALOG_COUNT = (0, 2, 4, 8)
_ANALOG_BYTES = (0, 3, 5, 9)
_ENCODER_COUNT = (0, 5, 7, 6)  # encoder bits 00, 01, 10, 11


def _layout(command: int) -> tuple[int, bool, int, int, int]:
    """(size, timer, n_analogs, analog_bytes, n_encoders) of a standard packet."""
    timer = bool(command & TIMER_BIT)
    a = (command & ANALOG_BITS) >> 2
    n_enc = _ENCODER_COUNT[command & ENCODER_BITS]
    size = 2 + 2 * timer + _ANALOG_BYTES[a] + 2 * n_enc
    return size, timer, _ANALOG_COUNT[a], _ANALOG_BYTES[a], n_enc


#: Layout of each standard header, indexed by ``command & 0x3F``.
LAYOUTS: Final = tuple(_layout(c) for c in range(64))


def packet_size(command: int) -> int:
    """Bytes in the reply to standard command ``command`` (bit 7 ignored)."""
    if command & CONFIG_BIT:
        raise ValueError(f"0x{command:02X} is a config command, not a standard one")
    return LAYOUTS[command & 0x3F][0]


def command_byte(*, timer: bool = False, analogs: int = 0, encoders: int = 6) -> int:
    """A standard command byte by the SDK's rule (bit 7 clear, as hosts send it)."""
    if not 0 <= analogs <= 8 or not 0 <= encoders <= 7:
        raise ValueError(f"analogs must be 0…8 and encoders 0…7, got {analogs}, {encoders}")
    cmd = TIMER_BIT if timer else 0
    if analogs > 4:
        cmd |= 0x0C
    elif analogs > 2:
        cmd |= 0x08
    elif analogs >= 1:
        cmd |= 0x04
    if encoders > 6:
        cmd |= 0x02
    elif encoders == 6:
        cmd |= 0x03
    elif encoders >= 1:
        cmd |= 0x01
    return cmd
