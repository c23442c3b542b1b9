"""Fuzzing what the driver's engineer's property tests leave out: the TOML settings and the
device parser's remaining states.

``tests/driver/test_driver_codec_props.py`` already drives arbitrary bytes
through the host parser (verbatim packets, resynchronisation) and through the
device parser from SIGNON and SESSION. Here: the ``idcmmd.toml`` loader on
arbitrary bytes, on arbitrary TOML documents and on the shipped example with one
value replaced (and the same replacements as command-line overrides); the
Zenoh part of the settings turned into a ``zenoh.Config``; the device parser
from every state; and every request the host can build read back by the device
as that request, whatever garbage the device saw before its power-up.
Anything but settings or :class:`ConfigError` is a bug. Found cases are kept
as ``@example``.
"""

from __future__ import annotations

import json
import math
import tempfile
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from idcmm.daemon.config import (
    ConfigError,
    Settings,
    ZenohSettings,
    load_settings,
    zenoh_config_from,
)
from idcmm.driver import protocol as P
from idcmm.driver.events import ReportMotion, SetBaud

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = tomllib.loads((ROOT / "systemd" / "idcmmd.toml").read_text())
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
_tmp = Path(tempfile.mkdtemp(prefix="idcmm-fuzz-toml-"))

keys = st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=12)
toml_scalars = (
    st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**63 - 1)
    | st.floats()
    | st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=20)
)
toml_values = st.recursive(
    toml_scalars,
    lambda children: st.lists(children, max_size=4) | st.dictionaries(keys, children, max_size=4),
    max_leaves=12,
)


def toml_literal(value: object) -> str:
    """A TOML inline form of ``value`` (bool, int, float, str, list, dict)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, list):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    assert isinstance(value, dict)
    return "{" + ", ".join(f"{json.dumps(k)} = {toml_literal(v)}" for k, v in value.items()) + "}"


def toml_document(doc: dict) -> str:
    lines = [f"{json.dumps(k)} = {toml_literal(v)}" for k, v in doc.items()]
    return "\n".join(lines) + "\n"


def check_file(text: bytes) -> Settings | None:
    path = _tmp / "idcmmd.toml"
    path.write_bytes(text)
    try:
        s, source = load_settings(path)
    except ConfigError as exc:
        assert str(exc).startswith(str(path)), exc  # the file is named
        return None
    assert isinstance(s, Settings) and source == path
    return s


def check_zenoh(z: ZenohSettings) -> None:
    try:
        zenoh_config_from(z)
    except ConfigError as exc:
        assert str(exc).startswith(("zenoh.", str(z.config))), exc


@FUZZ
@given(st.binary(max_size=300))
@example(b"\xff\xfe")
@example(b"arm = 'a b'\n")
@example(b"[zenoh]\nlisten = 'tcp/127.0.0.1:7447'\n")
@example(b"baudrate = 1e999\n")
def test_toml_loader_on_arbitrary_bytes(data: bytes) -> None:
    check_file(data)


@FUZZ
@given(st.dictionaries(keys, toml_values, max_size=5))
def test_toml_loader_on_arbitrary_documents(doc: dict) -> None:
    check_file(toml_document(doc).encode())


#: The keys ``idcmmd run``'s flags override (commands.run.settings_from, config.zenoh_overrides).
FLAG_KEYS = ("port", "emulate", "calibration", "arm", "baudrate", "zenoh.config", "zenoh.mode",
             "zenoh.listen", "zenoh.connect", "zenoh.multicast_scouting")  # fmt: skip


@FUZZ
@given(
    st.dictionaries(keys | st.sampled_from(["zenoh", "arm", "port"]), toml_values, max_size=4),
    st.dictionaries(st.sampled_from(FLAG_KEYS), toml_values, min_size=1, max_size=3),
)
@example({"zenoh": "peer"}, {"zenoh.listen": ["tcp/127.0.0.1:0"]})  # found: a TypeError
def test_toml_documents_with_flag_overrides(doc: dict, overrides: dict) -> None:
    path = _tmp / "idcmmd.toml"
    path.write_text(toml_document(doc), encoding="utf-8")
    try:
        s, _ = load_settings(path, overrides)
    except ConfigError as exc:
        assert str(exc).startswith(str(path)), exc
    else:
        assert isinstance(s, Settings)


@FUZZ
@given(st.binary(max_size=300) | st.text(max_size=200).map(str.encode))
@example(b"\xff\xfe{")  # found: UnicodeDecodeError
@example(b'{"mode": "peer", "listen": {"endpoints": ["tcp/127.0.0.1:0"]}}')
@example(b"{transport: {link: {tls: {root_ca_certificate: 5}}}}")
def test_zenoh_file_loader_on_arbitrary_bytes(data: bytes) -> None:
    path = _tmp / "zenoh.json5"
    path.write_bytes(data)
    try:
        zenoh_config_from(ZenohSettings(config=path))
    except ConfigError as exc:
        assert str(exc).startswith(str(path)), exc


def spots(doc: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in doc.items():
        out.append(prefix + k)
        if isinstance(v, dict):
            out += spots(v, f"{prefix}{k}.")
    return out


SPOTS = spots(EXAMPLE)


@FUZZ
@given(st.sampled_from(SPOTS), toml_values)
@example("zenoh.listen", ["tcp/127.0.0.1:7447", "no-such-proto/x"])
@example("zenoh.mode", "client")
@example("reconnect.backoff_min_s", 1e308)
@example("points.window_s", float("nan"))
@example("zenoh.config", "/nonexistent/zenoh.json5")
def test_example_with_one_value_replaced(spot: str, value: object) -> None:
    doc = json.loads(json.dumps(EXAMPLE))
    *parents, leaf = spot.split(".")
    table = doc
    for p in parents:
        table = table[p]
    table[leaf] = value
    s = check_file(toml_document_nested(doc).encode())
    if s is not None:
        check_zenoh(s.zenoh)
    # the same value as a command-line override of the shipped example
    try:
        s2, _ = load_settings(ROOT / "systemd" / "idcmmd.toml", {spot: value})
    except ConfigError as exc:
        assert "idcmmd.toml + flags" in str(exc), exc
    else:
        assert isinstance(s2, Settings)


def toml_document_nested(doc: dict) -> str:
    """Top-level scalars first, then one ``[table]`` per nested dict (as a user writes it)."""
    flat = {k: v for k, v in doc.items() if not isinstance(v, dict)}
    text = toml_document(flat)
    for k, v in doc.items():
        if isinstance(v, dict):
            text += f"[{json.dumps(k)}]\n" + toml_document(v)
    return text


def test_the_generator_writes_valid_toml() -> None:
    """The fuzzer's TOML writer round-trips the example (else the fuzzing proves little)."""
    assert tomllib.loads(toml_document_nested(EXAMPLE)) == EXAMPLE
    assert check_file(toml_document_nested(EXAMPLE).encode()) == Settings.model_validate(EXAMPLE)


# ------------------------------------------------------------------ device side
#: Host bytes that take a power-up device to each of its states (with the device
#: locking on and accepting the password): SIGNON, LOCKED, SESSION, PASSWORD, ARGUMENTS.
TO_STATE = {
    P.DeviceState.SIGNON: b"",
    P.DeviceState.LOCKED: P.SIGNON,
    P.DeviceState.SESSION: P.SIGNON + P.BEGIN,
    P.DeviceState.PASSWORD: P.SIGNON + P.BEGIN + bytes([P.SET_PARAMS]),
    P.DeviceState.ARGUMENTS: P.SIGNON + P.BEGIN + bytes([P.SET_PARAMS]) + b"40937\0",
}


def _feed(device: P.DeviceConnection, data: bytes) -> list[object]:
    """Events for ``data``, the device locking on and accepting every password."""
    device.receive_data(data)
    out = []
    while (ev := device.next_event()) is not P.NEED_DATA:
        out.append(ev)
        assert len(out) <= len(data) + 1  # never an event without input: no loop
        if type(ev).__name__ == "SignOnAttempt":
            device.accept_signon()
        elif type(ev).__name__ == "PasswordSubmitted":
            device.password_reply(True)
    return out


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(list(P.DeviceState)), st.binary(max_size=300))
def test_device_parser_from_every_state(state: P.DeviceState, data: bytes) -> None:
    device = P.DeviceConnection()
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
    arm's power-up (a host at the wrong baud) is gone with :meth:`reset`."""
    data, want = request
    device = P.DeviceConnection()
    device.receive_data(garbage)
    while device.next_event() is not P.NEED_DATA:
        pass
    device.reset()  # the arm locks on at the right baud: what a power-up state sees next
    seen = []
    for chunk in (P.signon_request(), P.begin_request(), data):
        seen += _feed(device, chunk)
    last = seen[-1]
    if isinstance(want, type):
        assert isinstance(last, want)
    else:
        assert last == want


def teardown_module() -> None:
    for p in _tmp.iterdir():
        p.unlink()
    _tmp.rmdir()


if __name__ == "__main__":
    pytest.main([__file__])
