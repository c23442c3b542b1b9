"""Property tests of the host parser: any bytes are survivable, and it resynchronises."""

from __future__ import annotations

import itertools

import pytest
from driver_helpers import answer_as_device, signed_on_host
from hypothesis import given, settings
from hypothesis import strategies as st

from idcmm.driver import protocol as P
from idcmm.driver.protocol import StandardPacket

STANDARD = st.integers(0x00, 0x3F)


def _drain(host: P.Connection, chunks: list[bytes]) -> list[object]:
    out = []
    for c in chunks:
        host.receive_data(c)
        while (ev := host.next_event()) is not P.NEED_DATA:
            out.append(ev)
    return out


def _chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in itertools.pairwise(points)]


def _occurs(raw: bytes, data: bytes) -> bool:
    """``raw`` is in ``data``; the analog extra byte may differ in unreported controllers' bits."""
    size, timer, n_an, a_bytes, _ = P.LAYOUTS[raw[0] & 0x3F]
    extra = 2 + 2 * timer + a_bytes - 1 if n_an else -1
    used = sum(1 << (6 - i) for i in range(min(n_an, 7)))
    start = data.find(raw[:1])
    while start >= 0:
        window = data[start : start + size]
        if (
            len(window) == size
            and window[1:].isascii()
            and all(
                a == b or (k == extra and a & used == b & used)
                for k, (a, b) in enumerate(zip(window, raw, strict=True))
            )
        ):
            return True
        start = data.find(raw[:1], start + 1)
    return False


def _reencode(ev: StandardPacket) -> bytes:
    return P.build_packet(
        ev.command, ev.buttons, ev.encoders, timer=ev.timer or 0, analogs=ev.analogs
    )


@settings(max_examples=300, deadline=None)
@given(
    data=st.binary(max_size=600),
    cuts=st.lists(st.integers(0, 600), max_size=20),
    requests=st.lists(st.sampled_from([0x03, 0x23, 0xC8, 0xC6, 0xC0, 0xD3, 0xD2]), max_size=4),
)
def test_any_bytes_never_raise_and_packets_are_verbatim(
    data: bytes, cuts: list[int], requests: list[int]
) -> None:
    host = signed_on_host()
    for r in requests:
        if r == 0xD2:
            host.send(P.InsertMarker(0))
        elif r & 0x40:
            host.send(P.ConfigRequest(r))
        else:
            host.send(P.StandardRequest(r | 0x80))
    events = _drain(host, _chunked(data, cuts))
    for ev in events:
        if isinstance(ev, StandardPacket):
            # re-encoding gives a payload with bit 7 clear; finding it verbatim in
            # the input proves the decoded packet's payload had no high byte
            raw = _reencode(ev)
            assert raw[1:].isascii()
            assert _occurs(raw, data)
    assert host.buffered <= host.max_buffer


@settings(max_examples=300, deadline=None)
@given(
    garbage=st.binary(max_size=80),
    commands=st.lists(STANDARD, min_size=2, max_size=6),
    seed=st.integers(0, 2**16),
    bytewise=st.booleans(),
)
def test_resyncs_after_any_garbage(
    garbage: bytes, commands: list[int], seed: int, bytewise: bool
) -> None:
    host = signed_on_host()
    packets = [
        P.build_packet(
            c | 0x80,
            (seed + i) % 128,
            [(seed * (k + 1) + i) % 16384 for k in range(7)],
            timer=seed + i,
            analogs=[(seed + k) % 256 for k in range(8)],
        )
        for i, c in enumerate(commands)
    ]
    stream = garbage + b"".join(packets)
    chunks = [stream[i : i + 1] for i in range(len(stream))] if bytewise else [stream]
    events = [e for e in _drain(host, chunks) if isinstance(e, StandardPacket)]
    decoded = [_reencode(e) for e in events]
    # every real packet after the garbage is decoded: the garbage costs at most
    # a packet of its own, never one of the real ones after it
    assert decoded[-len(packets) :] == packets


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=400), cuts=st.lists(st.integers(0, 400), max_size=10))
def test_device_parser_never_raises(data: bytes, cuts: list[int]) -> None:
    for start in P.State.SIGNON, P.State.SESSION:
        device = P.Connection(P.DEVICE)
        device.state = start
        for chunk in _chunked(data, cuts):
            device.receive_data(chunk)
            while (ev := device.next_event()) is not P.NEED_DATA:
                answer_as_device(device, ev)
        assert device.buffered <= device.max_buffer


def test_report_motion_builder_refuses_bad_arguments() -> None:
    with pytest.raises(ValueError, match="standard command byte"):
        P.report_motion_request(command=0xC8)
    with pytest.raises(ValueError, match="delay"):
        P.report_motion_request(delay=70000)
    with pytest.raises(ValueError, match="6 encoder"):
        P.report_motion_request(encoder_thresholds=(1, 2))
