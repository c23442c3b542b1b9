"""protocol_fixtures/ through the codec: whole, byte by byte, with trailing bytes, both ways."""

from __future__ import annotations

import itertools

import pytest
from driver_helpers import FIXTURES, fixture, replay_device, replay_host

from idcmm.driver import protocol as P
from idcmm.driver.params import DH05Block
from idcmm.driver.protocol import (
    Begin,
    ConfigRequest,
    Echo,
    Event,
    ExtParams,
    MarkerEcho,
    Maxes,
    MotionStarted,
    ParamBlock,
    ProductId,
    ReportMotion,
    SignOnAttempt,
    SignOnEcho,
    StandardPacket,
    StandardRequest,
    StringReply,
)
from idcmm.driver.transcript import DEVICE, HOST, TranscriptError, parse_transcript, side

MODES = ["whole", "bytes"]
#: A partial packet and a lone header: must produce nothing and count nothing.
TRAILING = bytes.fromhex("a3 00 00 37 6c")

ALL_FIXTURES = sorted(p.relative_to(FIXTURES).as_posix() for p in FIXTURES.glob("*/*.txt"))


def test_fixture_set_is_complete() -> None:
    assert ALL_FIXTURES == ["3dx/session.txt", "emulator/sampling.txt", "emulator/streaming.txt"]


# ------------------------------------------------------------- the real 3DX
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("trailing", [b"", TRAILING])
def test_real_3dx_replies_decode_to_the_sheets_values(mode: str, trailing: bytes) -> None:
    events, host = replay_host(fixture("3dx/session.txt"), mode, trailing)
    assert events[:2] == [SignOnEcho(), ProductId("MSCR")]
    strings = [e.text for e in events if isinstance(e, StringReply)]
    assert strings == [
        "MicroScribe3D",
        "MSCR",
        "DX",
        "40937",
        "Standard+Beta",
        "Format DH0.5",
        "HCI 2.0",
    ]
    (maxes,) = [e for e in events if isinstance(e, Maxes)]
    assert maxes.buttons_mask == 0x03
    assert maxes.timer_max == 16383
    assert maxes.analog_max == (0,) * 8
    assert tuple(m + 1 for m in maxes.encoder_max[:5]) == (16384, 16384, 8192, 4096, 4096)
    assert maxes.encoder_max[5] == 0
    (params,) = [e for e in events if isinstance(e, ParamBlock)]
    (ext,) = [e for e in events if isinstance(e, ExtParams)]
    block = DH05Block.from_bytes(params.data, ext.data)
    assert block.alpha_raw == (0, 16373, -7, 16357, -16382, -16372)
    assert block.a_mils == (0, 960, 10256, 533, -401, 399)
    assert block.d_mils == (8300, -878, -3, 9244, 320, -5274)
    assert block.beta_raw == 3
    assert events[-2] == MotionStarted(0x83)
    assert events[-1] == StandardPacket(0x83, 0, None, (), (13903, 6238, 6868, 4098, 3193, 8416))
    assert host.decode_errors == 0
    assert host.expecting == 0
    assert host.state is P.State.STREAMING


def test_real_3dx_requests_parse_on_the_device_side() -> None:
    events = replay_device(fixture("3dx/session.txt"), "bytes")
    assert events[:2] == [SignOnAttempt(), Begin()]
    assert [e.command for e in events if isinstance(e, ConfigRequest)] == [
        *range(0xC8, 0xCF),
        0xC6,
        0xC0,
        0xD3,
    ]
    assert events[-1] == ReportMotion(50, 0x83, 0x0F, (0,) * 8, (1,) * 6)


def test_jar_reconstructed_block_bytes() -> None:
    # the sheet's JAR block, built from its integers, against its byte string
    block = DH05Block(
        (0, 16353, 28, 16354, -16403, -16371),
        (0, 957, 10252, 547, -400, 400),
        (8300, -876, -1, 9246, 320, -5276),
        -29,
    )
    assert block.to_bytes() == bytes.fromhex(
        "00 00 3F E1 00 1C 3F E2 BF ED C0 0D 00 00 03 BD 28 0C 02 23 FE 70 01 90"
        " 20 6C FC 94 FF FF 24 1E 01 40 EB 64"
    )
    assert block.beta_bytes() == bytes.fromhex("FF E3")


# --------------------------------------------------- every fixture, both ways
def _rebuild(ev: Event) -> bytes:
    """The device's bytes for a decoded event, from the reply builders."""
    if isinstance(ev, SignOnEcho):
        return P.SIGNON
    if isinstance(ev, ProductId):
        return P.build_product_id(ev.text)
    if isinstance(ev, StringReply):
        return P.build_string_reply(ev.command, ev.text)
    if isinstance(ev, Maxes):
        return P.build_maxes(
            buttons_mask=ev.buttons_mask,
            timer_max=ev.timer_max,
            encoder_max=ev.encoder_max,
            analog_max=ev.analog_max,
            extra_bits=ev.extra_bits,
        )
    if isinstance(ev, ParamBlock):
        return P.build_params(ev.data)
    if isinstance(ev, ExtParams):
        return P.build_ext_params(ev.data)
    if isinstance(ev, MotionStarted):
        return P.build_echo(P.REPORT_MOTION)
    if isinstance(ev, MarkerEcho):
        return P.build_marker_echo(ev.marker)
    if isinstance(ev, Echo):
        return P.build_echo(ev.command)
    assert isinstance(ev, StandardPacket)
    return P.build_packet(
        ev.command, ev.buttons, ev.encoders, timer=ev.timer or 0, analogs=ev.analogs
    )


def _request_bytes(ev: Event) -> bytes:
    """The host's bytes for a decoded request, from the request builders."""
    if isinstance(ev, SignOnAttempt):
        return P.signon_request()
    if isinstance(ev, Begin):
        return P.begin_request()
    if isinstance(ev, ReportMotion):
        return P.report_motion_request(
            delay=ev.delay,
            command=ev.command & 0x7F,
            button_mask=ev.button_mask,
            analog_thresholds=ev.analog_thresholds,
            encoder_thresholds=ev.encoder_thresholds,
        )
    if isinstance(ev, StandardRequest):
        return bytes([ev.command & 0x7F])
    if hasattr(ev, "marker"):
        return P.insert_marker_request(ev.marker)
    if isinstance(ev, ConfigRequest):
        return bytes([ev.command])
    return bytes([P.END_SESSION])


@pytest.mark.parametrize("name", ALL_FIXTURES)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("trailing", [b"", TRAILING])
def test_device_bytes_round_trip_through_host_parser_and_builders(
    name: str, mode: str, trailing: bytes
) -> None:
    chunks = fixture(name)
    events, host = replay_host(chunks, mode, trailing)
    assert host.decode_errors == 0
    assert b"".join(_rebuild(e) for e in events) == side(chunks, DEVICE)


@pytest.mark.parametrize("name", ALL_FIXTURES)
@pytest.mark.parametrize("mode", MODES)
def test_host_bytes_round_trip_through_device_parser_and_builders(name: str, mode: str) -> None:
    chunks = fixture(name)
    events = replay_device(chunks, mode)
    host_bytes = side(chunks, HOST)
    rebuilt = b"".join(_request_bytes(e) for e in events)
    # DAN's bare IMMC is rebuilt as the SDK's attempt (C5 first): compare the rest exactly
    if host_bytes.startswith(P.SIGNON):
        rebuilt = rebuilt.removeprefix(bytes([P.END_SESSION]))
    assert rebuilt == host_bytes


def test_emulator_streaming_fixture_has_the_sheets_shape() -> None:
    events, _ = replay_host(fixture("emulator/streaming.txt"), "whole")
    packets = [e for e in events if isinstance(e, StandardPacket) and e.command == 0xA3]
    assert len(packets) == 5
    ticks = [p.timer for p in packets]
    # delay 10 ticks of ~1 ms: 9 timer ticks (1.111 ms) apart, give or take one
    assert all(8 <= b - a <= 11 for a, b in itertools.pairwise(ticks))
    assert all(p.encoders[5] == 8416 for p in packets)
    assert any(isinstance(e, StandardPacket) and e.command == 0x80 for e in events)


def test_bad_transcript_line_names_file_and_line() -> None:
    with pytest.raises(TranscriptError, match=r"x\.txt:2: expected '>' or '<'"):
        parse_transcript("> 00\n= 01\n", "x.txt")
    with pytest.raises(TranscriptError, match=r"x\.txt:1: expected hex"):
        parse_transcript("< zz\n", "x.txt")
