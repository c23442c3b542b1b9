"""Fuzzing the TOML settings.

The ``idcmmd.toml`` loader on arbitrary bytes, on arbitrary TOML documents and
on the shipped example with one value replaced (and the same replacements as
command-line overrides); the Zenoh part of the settings turned into a
``zenoh.Config``. Anything but settings or :class:`ConfigError` is a bug. Found
cases are kept as ``@example``. (The device parser's fuzzing from every state
moved to ``tests/driver/emulator/test_emulator_fuzz_device.py``.)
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


def teardown_module() -> None:
    for p in _tmp.iterdir():
        p.unlink()
    _tmp.rmdir()


if __name__ == "__main__":
    pytest.main([__file__])
