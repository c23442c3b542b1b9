"""Settings: defaults are loopback-only, TOML and flags combine, bad input is named."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import zenoh
from daemon_helpers import idcmmd

from idcmm.daemon.config import (
    ConfigError,
    Settings,
    ZenohSettings,
    add_zenoh_arguments,
    load_settings,
    zenoh_config_from,
    zenoh_overrides,
    zenoh_settings_from,
)


def _conf_json(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_defaults_listen_on_loopback_only_and_never_scout():
    conf = zenoh_config_from(Settings().zenoh)
    assert _conf_json(conf, "mode") == "peer"
    assert _conf_json(conf, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _conf_json(conf, "connect/endpoints") == []
    assert _conf_json(conf, "scouting/multicast/enabled") is False
    assert _conf_json(conf, "scouting/gossip/enabled") is False


def test_toml_then_flags(tmp_path: Path):
    f = tmp_path / "idcmmd.toml"
    f.write_text(
        'arm = "left"\nport = "/dev/ttyUSB3"\ntip_rate_hz = 50\n'
        '[zenoh]\nlisten = ["tcp/127.0.0.1:9000"]\n[points]\nstill_mm = 0.1\n'
    )
    s, src = load_settings(f, {"arm": "right", "zenoh.connect": ["tcp/127.0.0.1:9001"]})
    assert src == f
    assert (s.arm, s.port, s.tip_rate_hz, s.points.still_mm) == ("right", "/dev/ttyUSB3", 50, 0.1)
    assert s.zenoh.listen == ["tcp/127.0.0.1:9000"]
    assert s.zenoh.connect == ["tcp/127.0.0.1:9001"]
    assert s.points.window_s == 0.25  # untouched default


def test_unknown_key_is_named_with_the_file(tmp_path: Path):
    f = tmp_path / "idcmmd.toml"
    f.write_text("[zenoh]\nlisten = []\nmulticast = true\n")
    with pytest.raises(ConfigError) as e:
        load_settings(f)
    assert str(f) in str(e.value) and "zenoh.multicast" in str(e.value)


def test_wrong_type_is_named(tmp_path: Path):
    f = tmp_path / "idcmmd.toml"
    f.write_text('baudrate = "fast"\n')
    with pytest.raises(ConfigError, match=r"baudrate: .*integer"):
        load_settings(f)


def test_not_toml_and_missing_file(tmp_path: Path):
    f = tmp_path / "idcmmd.toml"
    f.write_text("arm = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_settings(f)
    with pytest.raises(ConfigError, match="cannot read"):
        load_settings(tmp_path / "absent.toml")


def test_backoff_order_checked():
    with pytest.raises(ConfigError, match="backoff_min_s"):
        load_settings(None, {"reconnect.backoff_min_s": 5.0, "reconnect.backoff_max_s": 1.0})


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    return p.parse_args(argv)


def test_flags_override_defaults_and_mode_client():
    args = _args("--mode", "client", "--connect", "tcp/127.0.0.1:7999")
    assert zenoh_overrides(args) == {
        "zenoh.mode": "client",
        "zenoh.connect": ["tcp/127.0.0.1:7999"],
    }
    s = zenoh_settings_from(args, ZenohSettings())
    conf = zenoh_config_from(s)
    assert _conf_json(conf, "mode") == "client"
    assert _conf_json(conf, "listen/endpoints") == []  # a client does not listen


def test_client_needs_connect_and_does_not_listen():
    with pytest.raises(ConfigError, match="needs an endpoint"):
        zenoh_config_from(ZenohSettings(mode="client"))
    with pytest.raises(ConfigError, match="does not listen"):
        zenoh_config_from(
            ZenohSettings(mode="client", listen=["tcp/127.0.0.1:1"], connect=["tcp/127.0.0.1:2"])
        )


def test_zenoh_json5_file_is_validated_and_toml_keys_win(tmp_path: Path):
    good = tmp_path / "zenoh.json5"
    good.write_text(
        '{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:7100"] },'
        " scouting: { multicast: { enabled: false } } }"
    )
    conf = zenoh_config_from(ZenohSettings(config=good))
    assert _conf_json(conf, "listen/endpoints") == ["tcp/127.0.0.1:7100"]
    conf = zenoh_config_from(ZenohSettings(config=good, listen=["tcp/127.0.0.1:7200"]))
    assert _conf_json(conf, "listen/endpoints") == ["tcp/127.0.0.1:7200"]
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", scoutin: {} }')
    with pytest.raises(ConfigError) as e:
        zenoh_config_from(ZenohSettings(config=bad))
    assert str(bad) in str(e.value) and "scoutin" in str(e.value)


def test_idcmmd_run_refuses_bad_configuration_with_a_clear_message(tmp_path: Path):
    f = tmp_path / "idcmmd.toml"
    f.write_text('arm = "a b"\n')
    p = idcmmd("run", "--config", str(f), "--emulate")
    assert p.wait() == 2
    err = p.stderr
    assert f"idcmmd run: {f}" in err and "arm" in err and "Traceback" not in err


def test_idcmmd_run_without_calibration_refuses(tmp_path: Path):
    f = tmp_path / "idcmmd.toml"
    f.write_text('port = "/dev/null-arm"\n')
    p = idcmmd("run", "--config", str(f))
    assert p.wait() == 2
    err = p.stderr
    assert "no calibration" in err and "Traceback" not in err


def test_idcmmd_run_refuses_a_bad_calibration_file(tmp_path: Path):
    cal = tmp_path / "cal.json"
    cal.write_text('{"format": "idcmm-calibration/1", "joints": []}')
    p = idcmmd("run", "--emulate", "--calibration", str(cal), "--listen", "tcp/127.0.0.1:1")
    assert p.wait() == 2
    err = p.stderr
    assert str(cal) in err and "joints" in err and "Traceback" not in err


@pytest.mark.parametrize("flag", ["--listen", "--connect"])
def test_an_endpoint_without_its_protocol_is_refused_before_zenoh_sees_it(flag, capsys):
    # issue 19, item 8: was a raw Json5Err with Rust source paths
    from idcmm.daemon.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["watch", flag, "127.0.0.1:7447", "--seconds", "1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "write tcp/127.0.0.1:7447" in err[0], err
    assert "Json5Err" not in err[0] and ".rs" not in err[0]


@pytest.mark.parametrize(
    "endpoint, problem",
    [
        ("127.0.0.1:27449", "write tcp/127.0.0.1:27449"),
        ("[::1]:7447", "write tcp/[::1]:7447"),
        ("localhost", "expected tcp/HOST:PORT"),
        ("tcp/127.0.0.1", "HOST:PORT"),
        ("tcp/127.0.0.1:99999", "port 0-65535"),
        ("tcp/127.0.0.1:7447", None),
        ("tls/lab.example:7447", None),
        ("unixsock-stream//tmp/z.sock", None),
    ],
)
def test_endpoint_problems(endpoint, problem):
    from idcmm.daemon.config import endpoint_problem

    got = endpoint_problem(endpoint)
    assert got is None if problem is None else problem in got


def test_a_toml_endpoint_without_its_protocol_names_the_key(tmp_path: Path):
    toml = tmp_path / "idcmmd.toml"
    toml.write_text('[zenoh]\nlisten = ["127.0.0.1:7447"]\n')
    with pytest.raises(ConfigError) as e:
        load_settings(toml)
    assert "zenoh.listen" in str(e.value) and "write tcp/127.0.0.1:7447" in str(e.value)


def test_endpoints_are_those_zenoh_will_use_a_json5_files_included(tmp_path: Path):
    from idcmm.daemon.config import endpoints_of

    assert endpoints_of(ZenohSettings(listen=["tcp/127.0.0.1:1"])).describe() == (
        "zenoh peer listening on tcp/127.0.0.1:1"
    )
    client = ZenohSettings(mode="client", listen=[], connect=["tcp/127.0.0.1:2"])
    assert endpoints_of(client).describe() == "zenoh client connecting to tcp/127.0.0.1:2"
    f = tmp_path / "z.json5"
    f.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:27480"] } }')
    ends = endpoints_of(ZenohSettings(config=f))
    assert ends.listen == ("tcp/127.0.0.1:27480",) and ends.connect == ()
    bare = tmp_path / "bare.json5"
    bare.write_text("{ }")  # Zenoh's own per-mode default
    assert endpoints_of(ZenohSettings(config=bare)).listen == ("tcp/[::]:0",)
