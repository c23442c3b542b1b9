"""The sans-I/O codec: sizes and bytes from the facts sheet, round trips for every command byte."""

from __future__ import annotations

import struct

import pytest
from driver_helpers import feed, signed_on_host

from idcmm.driver import protocol as P
from idcmm.driver.protocol import (
    Begin,
    ConfigRequest,
    Echo,
    EndSession,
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
    ReplyError,
    ReportMotion,
    SetBaud,
    SignOnAttempt,
    SignOnEcho,
    StandardPacket,
    StandardRequest,
    StringReply,
    UnknownCommand,
)


# --------------------------------------------------------------- sheet facts
@pytest.mark.parametrize(
    ("command", "size"),
    [(0x00, 2), (0x01, 12), (0x03, 14), (0x02, 16), (0x23, 16), (0x2E, 27), (0x83, 14), (0x0F, 23)],
)
def test_packet_sizes_are_the_sheets(command: int, size: int) -> None:
    # 0x0F by hand: header 1 + buttons 1 + 9 (8 controllers + extra) + 12 (6 encoders) = 23
    assert P.packet_size(command) == size


def test_config_byte_has_no_packet_size() -> None:
    with pytest.raises(ValueError, match="config command"):
        P.packet_size(0xC0)


@pytest.mark.parametrize(
    ("kwargs", "byte"),
    [
        ({"encoders": 6}, 0x03),
        ({"timer": True, "encoders": 6}, 0x23),
        ({"timer": True, "encoders": 7}, 0x22),  # example A (0xA2 with bit 7)
        ({"analogs": 8, "encoders": 6}, 0x0F),  # example B
        ({"analogs": 2, "encoders": 5}, 0x05),
        ({"analogs": 3, "encoders": 0}, 0x08),
        ({"encoders": 0}, 0x00),
    ],
)
def test_command_byte_follows_the_sdk_rule(kwargs: dict, byte: int) -> None:
    assert P.command_byte(**kwargs) == byte


def test_baud_codes_match_the_sheet_table() -> None:
    assert P.BAUD_CODES[0x00] == 115200
    assert P.BAUD_CODES[0x12] == 9600
    assert P.BAUD_CODES[0x20] == 28800
    assert P.BAUD_CODES[0x37] == 69
    assert len(P.BAUD_CODES) == 32
    assert P.set_baud_request(38400) == b"\xc4\x10"
    with pytest.raises(ValueError, match="baud must be one of"):
        P.set_baud_request(12345)


def test_build_packet_hand_worked_bytes() -> None:
    # 0x25: timer, 2 controllers (bits 01), 5 encoders (bits 01). Controllers 3 and 254:
    # bytes 3>>1 = 0x01, 254>>1 = 0x7F, extra = LSB(3)<<6 | LSB(254)<<5 = 0x40.
    data = P.build_packet(0x25, 0x02, [13903, 1, 2, 3, 16383], timer=300, analogs=[3, 254])
    assert data == bytes.fromhex("a5 02 02 2c 01 7f 40 6c 4f 00 01 00 02 00 03 7f 7f")
    host = signed_on_host()
    host.send(StandardRequest(0xA5))
    (ev,) = feed(host, data, "whole")
    assert ev == StandardPacket(0xA5, 2, 300, (3, 254), (13903, 1, 2, 3, 16383))


def test_report_motion_bytes_match_the_armmotn_example() -> None:
    data = P.report_motion_request(
        delay=10, command=0x03, button_mask=0x0F, encoder_thresholds=(5,) * 6
    )
    assert data == bytes.fromhex("cf 00 0a 03 0f") + bytes(8) + bytes.fromhex("00 05") * 6
    ev = P.decode_report_motion(data[1:])
    assert (ev.delay, ev.command, ev.button_mask) == (10, 0x83, 0x0F)
    assert not ev.fixed_rate
    fixed = P.decode_report_motion(P.report_motion_request(delay=10, command=0x23)[1:])
    assert fixed.fixed_rate


# ------------------------------------------------------- standard round trips
def _fields(command: int) -> tuple[int, list[int], list[int]]:
    _, _, n_an, _, n_enc = P.LAYOUTS[command & 0x3F]
    analogs = [(37 * i + command) % 256 for i in range(n_an)]
    encoders = [(4099 * i + 77 * command) % 16384 for i in range(n_enc)]
    return (command * 131) % 16384, analogs, encoders


@pytest.mark.parametrize("request_byte", [*range(0x00, 0x40), *range(0x80, 0xC0)])
def test_every_standard_command_round_trips(request_byte: int) -> None:
    device = P.Connection(P.DEVICE)
    device.state = P.State.SESSION
    host = signed_on_host()
    (req,) = feed(device, bytes([request_byte]), "whole")  # either form of the byte
    assert req == StandardRequest(request_byte | 0x80)
    assert host.send(req) == bytes([request_byte & 0x7F])  # hosts send bit 7 clear
    timer, analogs, encoders = _fields(req.command)
    reply = P.build_packet(req.command, 0x03, encoders, timer=timer, analogs=analogs)
    assert len(reply) == P.packet_size(request_byte)
    assert reply[0] == request_byte | 0x80
    assert reply[1:].isascii()  # only the header has bit 7 set
    (ev,) = feed(host, reply, "bytes")
    expected_analogs = tuple(v & ~1 if i == 7 else v for i, v in enumerate(analogs))
    has_timer = bool(request_byte & 0x20)
    assert ev == StandardPacket(
        request_byte | 0x80, 0x03, timer if has_timer else None, expected_analogs, tuple(encoders)
    )
    assert host.expecting == 0
    assert host.decode_errors == 0


# --------------------------------------------------------- config round trips
def _config_reply(cmd: int) -> tuple[bytes, object]:
    if cmd in P.STRING_COMMANDS:
        text = f"text {cmd:02X}"
        return P.build_string_reply(cmd, text), StringReply(cmd, text)
    if cmd == P.GET_MAXES:
        data = P.build_maxes(buttons_mask=3, timer_max=0x3FFF, encoder_max=[16383, 8191, 4095])
        return data, Maxes(3, 0x3FFF, (0,) * 8, 0, (16383, 8191, 4095, 0, 0, 0))
    if cmd == P.GET_PARAMS:
        block = bytes(range(200, 236))
        return P.build_params(block), ParamBlock(block)
    if cmd == P.GET_EXT_PARAMS:
        return P.build_ext_params(b"\xff\xe3"), ExtParams(b"\xff\xe3")
    if cmd == P.GET_HOME_REF:
        return P.build_home_ref([1, -2, 3, -4, 5, -6]), HomeRef((1, -2, 3, -4, 5, -6))
    return P.build_echo(cmd), Echo(cmd)


ARGLESS = [
    c
    for c in range(P.GET_PARAMS, P.LAST_CONFIG + 1)
    if c not in (P.SET_BAUD, P.REPORT_MOTION, P.INSERT_MARKER, P.END_SESSION)
    and c not in P.PASSWORD_COMMANDS
]


@pytest.mark.parametrize("cmd", ARGLESS)
@pytest.mark.parametrize("alias", [False, True])
def test_every_argless_config_command_round_trips(cmd: int, alias: bool) -> None:
    device = P.Connection(P.DEVICE)
    device.state = P.State.SESSION
    host = signed_on_host()
    sent = cmd & 0x7F if alias else cmd  # 0x40-0x53 are aliases of 0xC0-0xD3
    (req,) = feed(device, bytes([sent]), "whole")
    assert req == ConfigRequest(cmd)
    assert host.send(req) == bytes([cmd])
    reply, expected = _config_reply(cmd)
    for mode in ("whole", "bytes"):
        h = signed_on_host()
        h.send(req)
        assert feed(h, reply, mode) == [expected]
        assert h.expecting == 0 and h.decode_errors == 0


def test_set_baud_marker_end_session_round_trip() -> None:
    device = P.Connection(P.DEVICE)
    device.state = P.State.SESSION
    host = signed_on_host()
    sent = b"".join(host.send(ev) for ev in (SetBaud(0x12), InsertMarker(0x99), EndSession()))
    assert sent == P.set_baud_request(9600) + P.insert_marker_request(0x99) + b"\xc5"
    reqs = feed(device, sent, "bytes")
    assert reqs == [SetBaud(0x12), InsertMarker(0x99), EndSession()]
    assert device.state is P.State.ENDING
    assert device.send(Echo(P.END_SESSION)) == b"\xc5"  # the echo, then sign-on state
    assert device.state is P.State.SIGNON
    replies = P.build_echo(P.SET_BAUD) + P.build_marker_echo(0x99) + P.build_echo(P.END_SESSION)
    assert feed(host, replies, "bytes") == [Echo(P.SET_BAUD), MarkerEcho(0x99), Echo(P.END_SESSION)]
    assert host.state is P.State.SIGNON


def test_report_motion_round_trip_and_stream() -> None:
    device = P.Connection(P.DEVICE)
    device.state = P.State.SESSION
    host = signed_on_host()
    request = P.report_motion_request(
        delay=50, command=0x03, button_mask=0x0F, encoder_thresholds=(1,) * 6
    )
    (rm,) = feed(device, request, "bytes")
    assert rm == ReportMotion(50, 0x83, 0x0F, (0,) * 8, (1,) * 6)
    assert host.send(rm) == request
    packets = [P.build_packet(0x83, 1, [i, 2, 3, 4, 5, 8416]) for i in range(3)]
    events = feed(host, P.build_echo(P.REPORT_MOTION) + b"".join(packets), "bytes")
    assert events[0] == MotionStarted(0x83)
    assert [e.encoders[0] for e in events[1:]] == [0, 1, 2]
    assert host.state is P.State.STREAMING
    host.send(StandardRequest(0x80))  # any command ends the stream
    assert host.state is P.State.SESSION


def test_password_flow_round_trip() -> None:
    device = P.Connection(P.DEVICE)
    device.state = P.State.SESSION
    host = signed_on_host()
    out = host.send(ConfigRequest(P.SET_HOME))
    events = feed(device, out, "whole")
    assert events == [ConfigRequest(P.SET_HOME)]
    echo = device.send(Echo(P.SET_HOME))
    out = host.send(PasswordSubmitted(P.SET_HOME, b"40937"))
    assert out == P.password_request("40937")
    events = feed(device, out, "whole")
    assert events == [PasswordSubmitted(P.SET_HOME, b"40937")]
    reply = device.send(PasswordReply(P.SET_HOME, True))
    assert feed(host, echo + reply, "bytes") == [
        Echo(P.SET_HOME),
        PasswordReply(P.SET_HOME, True),
    ]
    out = host.send(PasswordArguments(P.SET_HOME, bytes(range(14))))
    assert feed(device, out, "whole") == [PasswordArguments(P.SET_HOME, bytes(range(14)))]
    assert device.state is P.State.SESSION and host.state is P.State.SESSION
    # a wrong password: 0x00, and nothing more is read as arguments
    device2 = P.Connection(P.DEVICE)
    device2.state = P.State.SESSION
    feed(device2, b"\xd1wrong\x00", "whole")
    assert device2.send(PasswordReply(P.RESTORE_FACTORY, False)) == b"\x00"
    assert feed(device2, b"\x03", "whole") == [StandardRequest(0x83)]


def test_a_runaway_password_ends_the_flow_through_the_table() -> None:
    """65 bytes and no NUL: the reader drops them, counts one error and says so with an
    event, which moves the state (the readers move none themselves)."""
    device = P.Connection(P.DEVICE)
    device.state = P.State.SESSION
    assert feed(device, bytes([P.SET_PARAMS]), "whole") == [ConfigRequest(P.SET_PARAMS)]
    device.send(Echo(P.SET_PARAMS))
    assert device.state is P.State.PASSWORD
    assert feed(device, b"x" * 64, "whole") == []  # 64 bytes may still end in a NUL
    assert device.decode_errors == 0
    assert feed(device, b"x", "whole") == [P.PasswordRunaway()]
    assert device.state is P.State.SESSION and device.decode_errors == 1
    assert P.EVENT_TRIGGERED_TRANSITIONS[P.HOST][P.State.PASSWORD][P.PasswordRunaway] is (
        P.State.SESSION
    )
    assert feed(device, b"\x03", "whole") == [StandardRequest(0x83)]  # a session again
    host = signed_on_host()
    host.send(ConfigRequest(P.SET_PARAMS))
    host.receive_data(bytes([P.SET_PARAMS]))
    assert host.next_event() == Echo(P.SET_PARAMS) and host.state is P.State.PASSWORD
    with pytest.raises(P.LocalProtocolError, match="cannot send PasswordRunaway"):
        host.send(P.PasswordRunaway())  # only ever received
    assert host.state is P.State.PASSWORD


def test_unknown_config_command_is_reported_not_answered() -> None:
    device = P.Connection(P.DEVICE)
    device.state = P.State.SESSION
    assert feed(device, b"\xd4\x7f", "whole") == [UnknownCommand(0xD4), UnknownCommand(0xFF)]


# ----------------------------------------------------------------- sign-on
def test_signon_both_ends() -> None:
    device = P.Connection(P.DEVICE)
    host = P.Connection(P.HOST)
    # three attempts before the device locks; noise before them is ignored
    assert feed(device, b"\x00\xffjunk" + host.send(SignOnAttempt()), "bytes") == [SignOnAttempt()]
    assert feed(host, b"\x12\x80", "whole") == []  # wrong-baud noise while signing on
    assert feed(host, device.send(P.SignOnEcho()), "bytes") == [SignOnEcho()]
    assert feed(device, host.send(Begin()), "bytes") == [Begin()]
    assert device.send(ProductId("MSCR")) == P.build_product_id("MSCR")
    assert device.state is P.State.SESSION
    assert feed(host, b"IMMC" + P.build_product_id("MSCR"), "bytes") == [ProductId("MSCR")]
    assert host.state is P.State.SESSION


def test_end_session_while_locked_returns_to_signon() -> None:
    device = P.Connection(P.DEVICE)
    feed(device, b"IMMC", "whole")
    device.send(P.SignOnEcho())
    assert feed(device, b"\xc5IMMC", "whole") == [EndSession(), SignOnAttempt()]


# ------------------------------------------------------------ corruption
def test_garbage_and_truncation_cost_one_packet_each() -> None:
    host = signed_on_host()
    good = [P.build_packet(0x83, 0, [i, i, i, i, i, 8416]) for i in range(4)]
    stream = (
        b"\x01\x02\x03"  # garbage without a header
        + good[0]
        + good[1][:7]  # truncated: the next header cuts it
        + good[2]
        + good[3][:5]
        + b"\xff"  # a payload byte with bit 7 set
        + good[3]
    )
    events = feed(host, stream, "whole")
    assert [e.encoders[0] for e in events] == [0, 2, 3]
    assert host.decode_errors == 4  # garbage, truncation, bad byte, unexpected config byte 0xff


def test_unexpected_config_byte_is_an_error_not_a_reply() -> None:
    host = signed_on_host()
    events = feed(host, b"\xc8MicroScribe3D\x00" + P.build_packet(0x83, 0, [1] * 6), "whole")
    assert events == [StandardPacket(0x83, 0, None, (), (1,) * 6)]
    assert host.decode_errors >= 1


def test_runaway_string_is_a_reply_error() -> None:
    host = signed_on_host()
    host.send(ConfigRequest(0xC8))
    events = feed(host, b"\xc8" + b"A" * 80, "whole")
    assert isinstance(events[0], ReplyError) and events[0].command == 0xC8


def test_buffer_is_capped() -> None:
    host = P.Connection(P.HOST, max_buffer=64)
    host.receive_data(b"x" * 1000)  # signing on: noise is never parsed away
    assert host.buffered <= 64
    assert host.overflow_bytes == 936
    assert host.decode_errors == 1


def test_mismatched_marker_is_reported() -> None:
    host = signed_on_host()
    host.send(InsertMarker(5))
    (ev,) = feed(host, b"\xd2\x06", "whole")
    assert isinstance(ev, ReplyError)


def test_maxes_layout_decodes_by_hand() -> None:
    body = struct.pack(">BH8BB6H", 3, 0x3FFF, *range(8), 0x41, 16383, 16383, 8191, 4095, 4095, 0)
    assert P.decode_maxes(body) == Maxes(
        3, 0x3FFF, tuple(range(8)), 0x41, (16383, 16383, 8191, 4095, 4095, 0)
    )
