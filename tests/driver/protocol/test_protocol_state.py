"""The codec's h11 shape: events that check their fields, one table per role, errors by fault."""

from __future__ import annotations

import pytest

from idcmm.driver import protocol as P
from idcmm.driver.protocol import (
    Begin,
    ConfigRequest,
    InsertMarker,
    LocalProtocolError,
    ProductId,
    ReportMotion,
    SignOnAttempt,
    StandardPacket,
    StandardRequest,
)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: StandardRequest(0xC0), "must be a standard command"),
        (lambda: StandardRequest(0x03), r"command must be an integer in 128…255"),
        (lambda: ConfigRequest(0xCF), "has its own event"),
        (lambda: InsertMarker(256), r"InsertMarker.marker must be an integer in 0…255"),
        (lambda: ReportMotion(70000, 0x83, 0, (0,) * 8, (0,) * 6), "ReportMotion.delay"),
        (lambda: ReportMotion(0, 0x83, 0, (0,) * 7, (0,) * 6), "must have 8 values"),
        (lambda: ProductId("MS\0CR"), "without NUL"),
        (lambda: StandardPacket(0xA3, 0, 5, (), (1, 2, 3, 4, 5)), "must have 6 values"),
        (lambda: StandardPacket(0x83, 0, 5, (), (1,) * 6), "has no timer"),
        (lambda: StandardPacket(0xA3, 0x80, 5, (), (1,) * 6), "buttons"),
        (lambda: StandardPacket(0xA3, 0, 5, (), (1, 2, 3, 4, 5, 16384)), r"encoders\[5\]"),
    ],
)
def test_events_check_their_fields(make: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make()  # type: ignore[operator]


def test_what_the_state_does_not_allow_is_our_fault() -> None:
    host = P.Connection(P.HOST)
    with pytest.raises(LocalProtocolError, match=r"cannot send StandardRequest.* SIGNON"):
        host.send(StandardRequest(0xA3))  # no session yet
    assert host.state is P.State.SIGNON and host.expecting == 0  # nothing changed
    host.send(SignOnAttempt())
    host.receive_data(P.SIGNON)
    host.next_event()
    assert host.state is P.State.LOCKED
    host.send(Begin())
    with pytest.raises(LocalProtocolError):
        host.send(Begin())  # BEGIN twice
    device = P.Connection(P.DEVICE)
    with pytest.raises(LocalProtocolError, match="as the device"):
        device.send(ProductId("MSCR"))  # nobody asked
    with pytest.raises(
        LocalProtocolError, match=r"SignOnAttempt\(\) in state SIGNON as the device"
    ):
        device.send(SignOnAttempt())  # a host event from the device


def test_a_host_may_not_stream_config_replies() -> None:
    host = P.Connection(P.HOST)
    host.state = P.State.SESSION
    with pytest.raises(LocalProtocolError, match="standard command byte"):
        host.send(ReportMotion(0, 0xC8, 0, (0,) * 8, (0,) * 6))
    # the device decodes what arrived, config byte and all (it then ignores it)
    device = P.Connection(P.DEVICE)
    device.state = P.State.SESSION
    device.receive_data(bytes([0xCF, 0, 0, 0x48]) + bytes(21))
    assert device.next_event() == ReportMotion(0, 0xC8, 0, (0,) * 8, (0,) * 6)


def test_sending_records_the_expected_reply_from_the_event() -> None:
    host = P.Connection(P.HOST)
    host.state = P.State.SESSION
    assert host.send(ConfigRequest(P.GET_PROD_NAME)) == b"\xc8"
    assert host.send(StandardRequest(0xA3)) == b"\x23"
    assert host.expecting == 2
    host.receive_data(b"\xc8MicroScribe3D\x00" + P.build_packet(0x23, 0, [1] * 6, timer=7))
    assert host.next_event() == P.StringReply(0xC8, "MicroScribe3D")
    assert host.next_event() == StandardPacket(0xA3, 0, 7, (), (1,) * 6)
    assert host.expecting == 0 and host.decode_errors == 0


def test_a_packet_never_moves_the_state() -> None:
    """The codec hands packets out without consulting the table: the table must agree."""
    for role, states in P.EVENT_TRIGGERED_TRANSITIONS.items():
        for state, moves in states.items():
            if StandardPacket in moves:
                assert moves[StandardPacket] is state, (role, state)


def test_every_state_has_a_reader_for_both_roles() -> None:
    from idcmm.driver.protocol._readers import READERS

    for role in (P.HOST, P.DEVICE):
        assert set(READERS[role]) == set(P.State)
        assert set(P.EVENT_TRIGGERED_TRANSITIONS[role]) == set(P.State)


def test_a_run_of_packets_decodes_at_once_and_peeks_the_next_header() -> None:
    host = P.Connection(P.HOST)
    host.state = P.State.STREAMING
    packets = [P.build_packet(0x23, 0, [i] * 6, timer=i) for i in range(5)]
    host.receive_data(b"".join(packets) + b"\x05")  # then one stray byte
    first = host.next_event()
    assert first == StandardPacket(0xA3, 0, 0, (), (0,) * 6)
    assert host.peek() == 0xA3  # the next packet's header, though it is decoded already
    assert host.buffered == 4 * 16 + 1
    rest = [host.next_event() for _ in range(4)]
    assert [p.timer for p in rest] == [1, 2, 3, 4]  # type: ignore[union-attr]
    assert host.peek() == 0x05
    assert host.next_event() is P.NEED_DATA and host.decode_errors == 1
