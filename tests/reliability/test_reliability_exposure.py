"""Nothing exposed: a daemon with mutual TLS and a read-only ACL, and what any peer can reach.

Certificates are made here with the ``openssl`` command line: a lab CA, the
daemon's certificate (``localhost``/127.0.0.1), a listed reader ``viewer``, an
unlisted ``intruder`` signed by the same CA, and a ``viewer`` signed by a rogue
CA. The daemon (``idcmmd run --emulate``, a child process) listens on
``tls/127.0.0.1`` only. Every negative case is run beside a positive control
on the same daemon, so "nothing arrived" cannot be a slow start.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from idcmm.daemon.security import client_config, daemon_config, read_only_acl, write_config

ARM = f"sec{os.getpid()}"
OPENSSL = shutil.which("openssl")
EXT = "subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth,clientAuth\n"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _openssl(*args: str) -> None:
    assert OPENSSL, "the openssl command line is needed to make the test certificates"
    subprocess.run([OPENSSL, *args], check=True, capture_output=True)


def _ca(folder: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", str(folder / f"{name}.key"), "-out", str(folder / f"{name}.pem"),
             "-subj", f"/CN={name}-root", "-days", "2",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign")  # fmt: skip


def _leaf(folder: Path, name: str, cn: str, ca: str) -> None:
    ext = folder / f"{name}.ext"
    ext.write_text(EXT)
    _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", str(folder / f"{name}.key"), "-out", str(folder / f"{name}.csr"),
             "-subj", f"/CN={cn}")  # fmt: skip
    _openssl("x509", "-req", "-in", str(folder / f"{name}.csr"), "-CA", str(folder / f"{ca}.pem"),
             "-CAkey", str(folder / f"{ca}.key"), "-CAcreateserial", "-days", "2",
             "-extfile", str(ext), "-out", str(folder / f"{name}.pem"))  # fmt: skip


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("pki")
    _ca(folder, "lab")
    _ca(folder, "rogue")
    _leaf(folder, "daemon", "idcmmd", "lab")
    _leaf(folder, "viewer", "viewer", "lab")
    _leaf(folder, "intruder", "intruder", "lab")
    _leaf(folder, "forged", "viewer", "rogue")
    return folder


class Daemon:
    def __init__(self, args: list[str]) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env.pop("NOTIFY_SOCKET", None)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "idcmm.daemon", "run", "--emulate", "--arm", ARM, *args],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )

    def stop(self) -> str:
        self.proc.terminate()
        try:
            _, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        return err


@pytest.fixture(scope="module")
def tls_daemon(pki: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[int]:
    port = _free_port()
    doc = daemon_config(
        [f"tls/127.0.0.1:{port}"],
        ca=pki / "lab.pem",
        cert=pki / "daemon.pem",
        key=pki / "daemon.key",
        readers=["viewer"],
        arm=ARM,
    )
    path = write_config(tmp_path_factory.mktemp("conf") / "daemon.json5", doc)
    daemon = Daemon(["--zenoh-config", str(path)])
    try:
        yield port
    finally:
        err = daemon.stop()
        assert daemon.proc.returncode == 0, err
        assert "Traceback" not in err, err


def _plain_config(connect: list[str], **tls: str) -> zenoh.Config:
    doc: dict = {
        "mode": "client",
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if tls:
        doc["transport"] = {"link": {"tls": tls}}
    return zenoh.Config.from_json5(json.dumps(doc))


def _reads(conf: zenoh.Config, wait_s: float, *, retry: bool = False) -> tuple[int, list[str]]:
    """(tips received in ``wait_s``, keys that answered a query of idcmm/ARM/**); (0, []) if
    the session cannot even open (a client that reaches no peer). ``retry``: keep trying
    to open for ``wait_s`` (the daemon may still be starting)."""
    tips: list[int] = []
    deadline = time.monotonic() + wait_s
    while True:
        try:
            s = zenoh.open(conf)
            break
        except zenoh.ZError:
            if not retry or time.monotonic() > deadline:
                return 0, []
            time.sleep(0.2)
    try:
        sub = s.declare_subscriber(f"idcmm/{ARM}/tip", lambda _: tips.append(1))
        deadline = max(deadline, time.monotonic() + 3.0)
        while time.monotonic() < deadline and not tips:
            time.sleep(0.05)
        keys = [str(r.ok.key_expr) for r in s.get(f"idcmm/{ARM}/**", timeout=2.0) if r.ok]
        sub.undeclare()
        return len(tips), sorted(keys)
    finally:
        s.close()


def _viewer(pki: Path, port: int, name: str, *, host: str = "localhost") -> zenoh.Config:
    doc = client_config(
        [f"tls/{host}:{port}"],
        ca=pki / "lab.pem",
        cert=pki / f"{name}.pem",
        key=pki / f"{name}.key",
    )
    return zenoh.Config.from_json5(json.dumps(doc))


def test_listed_reader_receives_tips_and_answers(pki: Path, tls_daemon: int):
    n, keys = _reads(_viewer(pki, tls_daemon, "viewer"), 30.0, retry=True)
    assert n > 0
    assert keys == [f"idcmm/{ARM}/calibration", f"idcmm/{ARM}/status"]


def test_idcmmd_watch_reads_through_a_viewer_file(pki: Path, tls_daemon: int, tmp_path: Path):
    """As the README tells a user: ``idcmmd watch --zenoh-config viewer.json5 --connect …``."""
    for name in ("viewer", "intruder"):
        doc = client_config(
            [f"tls/localhost:{tls_daemon}"],
            ca=pki / "lab.pem",
            cert=pki / f"{name}.pem",
            key=pki / f"{name}.key",
            mode="peer",
        )
        path = write_config(tmp_path / f"{name}.json5", doc)
        r = subprocess.run(
            [sys.executable, "-m", "idcmm.daemon", "watch", "--arm", ARM, "--seconds", "4",
             "--zenoh-config", str(path), "--connect", f"tls/localhost:{tls_daemon}"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        connected = [line for line in r.stdout.splitlines() if f"{ARM} connected" in line]
        if name == "viewer":
            assert connected and "(no data)" not in connected[-1], r.stdout
        else:
            assert not connected, r.stdout


@pytest.mark.parametrize("who", ["intruder", "forged", "no-certificate", "plain-tcp"])
def test_without_a_listed_valid_certificate_nothing_is_readable(pki, tls_daemon, who):
    if who in ("intruder", "forged"):
        conf = _viewer(pki, tls_daemon, who)  # intruder: valid but unlisted; forged: rogue CA
    elif who == "no-certificate":
        conf = _plain_config(
            [f"tls/localhost:{tls_daemon}"], root_ca_certificate=str(pki / "lab.pem")
        )
    else:
        conf = _plain_config([f"tcp/127.0.0.1:{tls_daemon}"])
    control = _viewer(pki, tls_daemon, "viewer")
    assert _reads(control, 30.0, retry=True)[0] > 0  # the daemon is up and publishing
    assert _reads(conf, 3.0) == (0, [])
    assert _reads(control, 10.0, retry=True)[0] > 0  # and still is


def test_nothing_on_the_network_changes_the_daemon(tmp_path: Path):
    """Plain loopback daemon: every put, delete and query a peer can send leaves it as it was.

    The daemon declares no subscriber, so a put on reload/home/recalibrate (or on
    the calibration key itself) reaches nothing; its only queryables are status
    and calibration, and querying them changes neither.
    """
    port = _free_port()
    daemon = Daemon(["--listen", f"tcp/127.0.0.1:{port}", "--no-scouting"])
    try:
        conf = _plain_config([f"tcp/127.0.0.1:{port}"])
        conf.insert_json5("mode", '"peer"')  # a peer keeps retrying while the daemon starts
        retry = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}
        conf.insert_json5("connect/retry", json.dumps(retry))
        with zenoh.open(conf) as s:
            deadline = time.monotonic() + 20.0
            before = None
            while before is None and time.monotonic() < deadline:
                replies = [r.ok for r in s.get(f"idcmm/{ARM}/status", timeout=1.0) if r.ok]
                st = json.loads(replies[0].payload.to_bytes()) if replies else None
                before = st if st and st["state"] == "connected" else None
                time.sleep(0.1)
            assert before is not None, "the daemon never connected"
            cal_before = [r.ok.payload.to_bytes() for r in s.get(f"idcmm/{ARM}/calibration")]
            answering = sorted(str(r.ok.key_expr) for r in s.get("**", timeout=2.0) if r.ok)
            assert answering == [f"idcmm/{ARM}/calibration", f"idcmm/{ARM}/status"]
            bogus = json.dumps({"a1": 1.0, "D": 0.0}).encode()
            for leaf in ("reload", "home", "recalibrate", "calibration", "status", "stop", "**"):
                s.put(f"idcmm/{ARM}/{leaf}", bogus)
                s.delete(f"idcmm/{ARM}/{leaf}")
                list(s.get(f"idcmm/{ARM}/{leaf}", payload=bogus, timeout=0.5))
            time.sleep(1.5)
            after = json.loads(
                next(
                    r.ok for r in s.get(f"idcmm/{ARM}/status", timeout=2.0) if r.ok
                ).payload.to_bytes()
            )
            cal_after = [r.ok.payload.to_bytes() for r in s.get(f"idcmm/{ARM}/calibration")]
        assert cal_after == cal_before
        assert after["state"] == "connected"
        assert after["calibration"] == before["calibration"]
        assert after["reconnects"] == before["reconnects"] == 0
        assert after["homed"] is False
        assert after["packets"] > before["packets"]  # still measuring
    finally:
        err = daemon.stop()
    assert daemon.proc.returncode == 0, err


def test_builders_refuse_what_would_open_the_daemon(pki: Path):
    with pytest.raises(ValueError, match="listen"):
        daemon_config(
            ["tcp/0.0.0.0:7447"],
            ca=pki / "lab.pem",
            cert=pki / "daemon.pem",
            key=pki / "daemon.key",
            readers=["viewer"],
        )
    with pytest.raises(ValueError, match="readers"):
        read_only_acl([])
    with pytest.raises(ValueError, match="key: no such file"):
        client_config(
            ["tls/localhost:1"], ca=pki / "lab.pem", cert=pki / "viewer.pem", key=pki / "nope"
        )
    acl = read_only_acl(["viewer"], "arm0")
    assert acl["default_permission"] == "deny"
    assert acl["rules"][0]["key_exprs"] == ["idcmm/arm0/**"]


def test_a_zenoh_file_without_scouting_keys_does_not_start_announcing(tmp_path: Path):
    """Zenoh's own default is multicast scouting on; a file that only adds TLS keeps it off."""
    from idcmm.daemon.config import ZenohSettings, zenoh_config_from

    bare = tmp_path / "bare.json5"
    bare.write_text('{listen: {endpoints: ["tcp/127.0.0.1:0"]}}')
    assert zenoh.Config.from_json5(bare.read_text()).get_json("scouting/multicast/enabled") == (
        "null"  # unset: Zenoh would scout
    )
    conf = zenoh_config_from(ZenohSettings(config=bare))
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("scouting/gossip/enabled") == "false"
    asked = tmp_path / "asked.json5"
    asked.write_text("{scouting: {multicast: {enabled: true}}}")
    conf = zenoh_config_from(ZenohSettings(config=asked))
    assert conf.get_json("scouting/multicast/enabled") == "true"  # written out: the user's choice


@pytest.mark.parametrize("log", ["default", "RUST_LOG=error"])
def test_a_refused_viewer_leaves_the_log_plain_and_quiet(pki: Path, tmp_path: Path, log: str):
    """A listed viewer whose subscription the ACL refuses (``watch`` without ``--arm``
    subscribes to ``idcmm/*/*``, which the rule for ``idcmm/<arm>/**`` does not include)
    leaves no Zenoh error and no terminal colour code in the daemon's log. The control,
    ``RUST_LOG=error`` with colours allowed, shows that the same run provokes both."""
    port = _free_port()
    doc = daemon_config([f"tls/127.0.0.1:{port}"], ca=pki / "lab.pem", cert=pki / "daemon.pem",
                        key=pki / "daemon.key", readers=["viewer"], arm=ARM)  # fmt: skip
    conf = write_config(tmp_path / "daemon.json5", doc)
    viewer = client_config(
        [f"tls/localhost:{port}"],
        ca=pki / "lab.pem",
        cert=pki / "viewer.pem",
        key=pki / "viewer.key",
        mode="peer",
    )
    viewer_file = write_config(tmp_path / "viewer.json5", viewer)
    env = {k: v for k, v in os.environ.items() if k not in ("NO_COLOR", "RUST_LOG")}
    if log != "default":
        env.update(RUST_LOG="error", NO_COLOR="")
    err_path = tmp_path / "daemon.err"
    with err_path.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "idcmm.daemon", "run", "--emulate", "--arm", ARM,
             "--zenoh-config", str(conf)],
            stdout=subprocess.DEVNULL, stderr=err, env=env,
        )  # fmt: skip
        try:
            assert _reads(_viewer(pki, port, "viewer"), 30.0, retry=True)[0] > 0
            r = subprocess.run(
                [sys.executable, "-m", "idcmm.daemon", "watch", "--seconds", "2",
                 "--zenoh-config", str(viewer_file), "--connect", f"tls/localhost:{port}"],
                capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            assert r.returncode == 0 and f"{ARM} connected" not in r.stdout, r.stdout
            time.sleep(0.5)
        finally:
            proc.terminate()
            proc.wait(10)
    text = err_path.read_text()
    assert "publishing idcmm/" in text  # the log is the daemon's stderr
    if log == "default":
        assert "\x1b[" not in text and "Unknown subscriber" not in text, text
    else:
        assert "\x1b[" in text and "Unknown subscriber" in text, text
