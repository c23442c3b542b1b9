"""Fuzzing the device parser from every state, and every request read back as built.

What ``tests/driver/protocol/test_protocol_props.py`` leaves out: the device parser started in
each of its states on arbitrary bytes, and every request the host can build
read back by the device as that request, whatever garbage the device saw
before its power-up. (Moved here from the reliability fuzzing, beside the codec.)
"""

from __future__ import annotations

from driver_helpers import answer_as_device
from hypothesis import given, settings
from hypothesis import strategies as st

from idcmm.driver import protocol as P
from idcmm.driver.protocol import ReportMotion, SetBaud

#: Host bytes that take a power-up device to each of its states (with the device
#: locking on and accepting the password): SIGNON, LOCKED, SESSION, PASSWORD, ARGUMENTS.
TO_STATE = {
    P.State.SIGNON: b"",
    P.State.LOCKED: P.SIGNON,
    P.State.SESSION: P.SIGNON + P.BEGIN,
    P.State.PASSWORD: P.SIGNON + P.BEGIN + bytes([P.SET_PARAMS]),
    P.State.ARGUMENTS: P.SIGNON + P.BEGIN + bytes([P.SET_PARAMS]) + b"40937\0",
}


def _feed(device: P.Connection, data: bytes) -> list[object]:
    """Events for ``data``, the device locking on, answering BEGIN and END_SESSION, and
    accepting every password."""
    device.receive_data(data)
    out = []
    while (ev := device.next_event()) is not P.NEED_DATA:
        out.append(ev)
        assert len(out) <= len(data) + 1  # never an event without input: no loop
        answer_as_device(device, ev)
    return out


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(list(TO_STATE)), st.binary(max_size=300))
def test_device_parser_from_every_state(state: P.State, data: bytes) -> None:
    device = P.Connection(P.DEVICE)
    _feed(device, TO_STATE[state])
    assert device.state is state
    _feed(device, data)
    assert device.buffered <= device.max_buffer


requests = st.one_of(
    st.builds(
        lambda d, c, b, a, e: (
            P.report_motion_request(
                delay=d, command=c, button_mask=b, analog_thresholds=a, encoder_thresholds=e
            ),
            # the device reports the command byte as a packet header (marker bit set)
            ReportMotion(d, c | P.PACKET_MARKER, b, tuple(a), tuple(e)),
        ),
        st.integers(0, 0xFFFF),
        st.integers(0, 0x3F),
        st.integers(0, 0x7F),
        st.lists(st.integers(0, 0xFF), min_size=8, max_size=8),
        st.lists(st.integers(0, 0xFFFF), min_size=6, max_size=6),
    ),
    st.sampled_from(sorted(P.BAUD_CODE_FOR)).map(lambda b: (P.set_baud_request(b), SetBaud)),
)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200), requests)
def test_device_reads_every_host_request_after_any_garbage(garbage: bytes, request) -> None:
    """A request reads back exactly as the host built it; noise the parser saw before the
    arm's power-up (a host at the wrong baud) is gone with :meth:`start_signon`."""
    data, want = request
    device = P.Connection(P.DEVICE)
    device.receive_data(garbage)
    while device.next_event() is not P.NEED_DATA:
        pass
    device.start_signon()  # the arm locks on at the right baud: what a power-up state sees next
    seen = []
    for chunk in (P.signon_request(), P.begin_request(), data):
        seen += _feed(device, chunk)
    last = seen[-1]
    if isinstance(want, type):
        assert isinstance(last, want)
    else:
        assert last == want
