"""Settings of ``idcmmd``: a TOML file validated with pydantic, overridden by flags.

Every key has a default, so ``idcmmd run --emulate`` needs no file at all. The
defaults are those of a database server: listen on the loopback only, no
multicast scouting, no gossip; opening the daemon to a lab network is an
explicit ``listen`` (and, if wanted, ``multicast_scouting``) setting.

The Zenoh part is shared by every subcommand that opens a session (``run``,
``watch``, ``router``): :func:`add_zenoh_arguments` adds the flags and
:func:`zenoh_config_from` turns flags plus settings into a ``zenoh.Config``.
Precedence, lowest first: a Zenoh JSON5 file (``zenoh.config``), then the keys
of the ``[zenoh]`` table that are written out (all of them when there is no
JSON5 file, so the safe defaults hold), then flags.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from idcmm.calibration.fileio import FileFormatError, problems_from
from idcmm.driver.stream import StreamSettings as DriverStreamSettings

log = logging.getLogger(__name__)

DEFAULT_CONFIG_PATH = Path("/etc/idcmmd/idcmmd.toml")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: The calibration in force for ``--emulate`` when none is named: the paper's
#: calibrated Table 2, the same arm the emulator's joints come from.
EMULATE_CALIBRATION = "preset:paper-true"


class ConfigError(ValueError):
    """A setting ``idcmmd`` refuses; the message names the file or flag, the key and why."""


class ZenohUnreachable(ConfigError):
    """Client mode found no router at its endpoints: not a configuration error, retry."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class StreamSettings(_Section):
    """REPORT_MOTION arguments (see the protocol sheet); all zero = fixed rate at line speed."""

    delay_ms: int = Field(0, ge=0, le=65535)
    min_change_counts: int = Field(0, ge=0, le=65535)
    timer: bool = True
    #: refuse packets no arm can send (the driver's framing, button, timer and spike
    #: checks); false publishes every well-formed packet, damaged or not
    plausibility: bool = True
    #: the spike check's limit: the fastest a hand turns a joint, degrees per second
    max_joint_speed_dps: float = Field(720.0, gt=0.0, le=100000.0)

    def driver_stream(self) -> DriverStreamSettings:
        """The REPORT_MOTION part, as the driver takes it."""
        return DriverStreamSettings(
            delay_ms=self.delay_ms, timer=self.timer, min_change_counts=self.min_change_counts
        )


class PointSettings(_Section):
    """How a pedal press becomes a point: still samples within ±window_s of the press."""

    window_s: float = Field(0.25, gt=0.0, le=5.0)
    still_mm: float = Field(0.25, gt=0.0)
    min_samples: int = Field(5, ge=1)


class ReconnectSettings(_Section):
    """When the arm is called gone, and how soon it is tried again (the daemon's one policy).

    An attempt on an absent port is one failed ``open()``, and on a present but
    silent arm it is itself a 3 s sign-on loop, so short delays cost nothing
    and bound how long a replugged arm waits to be noticed.
    """

    #: a reply, or a fixed-rate stream, silent this long: the arm is gone (reset, unplugged)
    silence_s: float = Field(0.4, gt=0.0, le=10.0)
    #: the first delay after a failed attempt (a connection that streamed is retried at once)
    backoff_min_s: float = Field(0.1, gt=0.0)
    #: the delay doubles up to this while attempts keep failing
    backoff_max_s: float = Field(0.5, gt=0.0)


class ZenohSettings(_Section):
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    gossip: bool = False
    config: Path | None = Field(default=None, description="a Zenoh JSON5 configuration file")


class Settings(_Section):
    """Everything ``idcmmd run`` reads; see docs/daemon.md for each key."""

    arm: str = Field("arm0", pattern=r"^[A-Za-z0-9_\-.]+$")
    port: str | None = None
    baudrate: int = Field(115200, gt=0)
    emulate: bool = False
    calibration: str | None = None
    watch_calibration: bool = True
    check_period_days: float = Field(30.0, gt=0.0)
    tip_rate_hz: float = Field(0.0, ge=0.0)
    status_interval_s: float = Field(1.0, gt=0.0)
    home_on_connect: bool = False
    stream: StreamSettings = Field(default_factory=StreamSettings)
    points: PointSettings = Field(default_factory=PointSettings)
    reconnect: ReconnectSettings = Field(default_factory=ReconnectSettings)
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)


def load_settings(
    path: str | Path | None, overrides: dict[str, Any] | None = None
) -> tuple[Settings, Path | None]:
    """Read the TOML file (the default path only if it exists), apply ``overrides``, validate.

    ``overrides`` maps keys (``"zenoh.listen"`` for nested ones) to flag values;
    they are validated like the file's own keys. Returns the settings and the
    file actually read.
    """
    source: Path | None = None
    data: dict[str, Any] = {}
    if path is not None or DEFAULT_CONFIG_PATH.exists():
        source = Path(path) if path is not None else DEFAULT_CONFIG_PATH
        try:
            data = tomllib.loads(source.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(f"{source}: cannot read: {exc.strerror or exc}") from exc
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{source}: not valid TOML: {exc}") from exc
    for dotted, value in (overrides or {}).items():
        *parents, leaf = dotted.split(".")
        table = data
        for i, p in enumerate(parents):
            table = table.setdefault(p, {})
            if not isinstance(table, dict):  # e.g. `zenoh = "peer"` in the file, and --listen
                name = ".".join(parents[: i + 1])
                raise ConfigError(f"{source}: {name}: expected a table, got {type(table).__name__}")
        table[leaf] = value
    where = f"{source}{' + flags' if overrides else ''}" if source else "command line"
    try:
        settings = Settings.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(str(FileFormatError(where, problems_from(exc)))) from None
    if settings.reconnect.backoff_min_s > settings.reconnect.backoff_max_s:
        raise ConfigError(f"{where}: reconnect.backoff_min_s: must not exceed backoff_max_s")
    return settings, source


# ------------------------------------------------------------------------ Zenoh
def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """The Zenoh flags every session-opening subcommand shares."""
    g = parser.add_argument_group("Zenoh")
    g.add_argument(
        "--zenoh-config", metavar="FILE", type=Path, help="Zenoh JSON5 configuration file"
    )
    g.add_argument("--mode", choices=("peer", "client", "router"), help="Zenoh session mode")
    g.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; replaces the default)",
    )
    g.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        help="endpoint to connect to, e.g. tcp/router:7447 (repeatable)",
    )
    g.add_argument(
        "--scouting",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="multicast scouting (off unless asked for)",
    )


def zenoh_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The ``[zenoh]`` keys the Zenoh flags set, for :func:`load_settings`."""
    out: dict[str, Any] = {}
    for flag, key in (
        ("zenoh_config", "config"),
        ("mode", "mode"),
        ("listen", "listen"),
        ("connect", "connect"),
        ("scouting", "multicast_scouting"),
    ):
        value = getattr(args, flag, None)
        if value is not None:
            out[f"zenoh.{key}"] = str(value) if isinstance(value, Path) else value
    return out


def zenoh_settings_from(args: argparse.Namespace, defaults: ZenohSettings) -> ZenohSettings:
    """Zenoh settings for commands without a TOML file (``watch``, ``router``): flags win."""
    data = defaults.model_dump(exclude_unset=True)
    data.update({k.removeprefix("zenoh."): v for k, v in zenoh_overrides(args).items()})
    try:
        return ZenohSettings.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(str(FileFormatError("command line", problems_from(exc)))) from None


def zenoh_config_from(settings: ZenohSettings) -> Any:
    """Build and validate the ``zenoh.Config`` for ``settings``.

    Unknown keys in a JSON5 file are refused by Zenoh itself; the error is
    re-raised as :class:`ConfigError` naming the file.
    """
    import zenoh

    explicit = settings.model_fields_set
    if settings.config is not None:
        try:
            text = settings.config.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{settings.config}: cannot read: {exc.strerror or exc}") from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{settings.config}: not UTF-8 text: {exc}") from exc
        try:
            conf = zenoh.Config.from_json5(text)
        except zenoh.ZError as exc:
            raise ConfigError(f"{settings.config}: not a valid Zenoh configuration: {exc}") from exc
        wanted = explicit | _unset_scouting(conf)
    else:
        conf = zenoh.Config()
        wanted = set(ZenohSettings.model_fields)
    mode = settings.mode
    if mode == "client":
        if "listen" in explicit and settings.listen:
            raise ConfigError("zenoh.listen: a client does not listen; use mode peer or router")
        if not settings.connect and settings.config is None:
            raise ConfigError("zenoh.connect: client mode needs an endpoint to connect to")
    values = {
        "mode": ("mode", mode),
        "listen": ("listen/endpoints", [] if mode == "client" else settings.listen),
        "connect": ("connect/endpoints", settings.connect),
        "multicast_scouting": ("scouting/multicast/enabled", settings.multicast_scouting),
        "gossip": ("scouting/gossip/enabled", settings.gossip),
    }
    for name, (key, value) in values.items():
        if name not in wanted:
            continue
        try:
            conf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ConfigError(f"zenoh.{name}: {exc} (got {value!r})") from exc
    return conf


def _unset_scouting(conf: Any) -> set[str]:
    """Scouting keys a Zenoh file leaves out: they get the daemon's defaults (off), not
    Zenoh's own (multicast on), so a file that only adds TLS does not start announcing."""
    keys = {"multicast_scouting": "scouting/multicast/enabled", "gossip": "scouting/gossip/enabled"}
    return {name for name, key in keys.items() if conf.get_json(key) == "null"}


#: Zenoh's messages end in Rust source locations (`` at /root/.cargo/…/tcp.rs:61.``).
_RUST_SOURCE = re.compile(r"\s*\bat \S+\.rs:\d+\.?")
#: (what Zenoh says, what to do about it)
_HINTS = (
    (
        "Address already in use",
        "another process listens there already (another idcmmd run?): --listen another port, "
        "or give this arm its own name with --arm and its own port",
    ),
    (
        "Cannot assign requested address",
        "this machine has no such address: --listen one of its own (tcp/127.0.0.1:PORT, or "
        "tcp/0.0.0.0:PORT for every network)",
    ),
    ("Unable to connect", "nothing answers there: is idcmmd run (or the router) running?"),
    ("not supported for", "endpoints look like tcp/HOST:PORT (or tls/, udp/, quic/)"),
)
LOOPBACK_HOSTS = ("localhost", "::1", "[::1]")


def zenoh_message(exc: BaseException, hint: str | None = None) -> str:
    """Zenoh's error text without Rust source paths, with ``hint`` or one known for it."""
    text = _RUST_SOURCE.sub("", str(exc)).strip().rstrip(".! ")
    text = re.sub(r"\s+", " ", text).replace("[", "").replace("]", "")
    if hint:
        return f"{text} — {hint}"
    for symptom, known in _HINTS:
        if symptom in str(exc):
            return f"{text} — {known}"
    return text


def exposed_endpoints(settings: ZenohSettings) -> list[str]:
    """The listen endpoints that are not on the loopback (reachable from a network)."""
    out = []
    for ep in [] if settings.mode == "client" else settings.listen:
        _, _, address = ep.partition("/")
        host = address.rpartition(":")[0] or address
        host = host.split("#")[0]
        if not (host.startswith("127.") or host in LOOPBACK_HOSTS):
            out.append(ep)
    return out


def open_session(settings: ZenohSettings) -> Any:
    """Open a Zenoh session; a refused endpoint is a configuration error, not a traceback.

    Listening off the loopback is allowed but said out loud (a warning on
    stderr): every tip and point is then readable from that network.
    """
    import zenoh

    from .zenoh_probe import who_holds

    conf = zenoh_config_from(settings)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        where = f" (listen {', '.join(settings.listen) or 'none'}"
        where += f", connect {', '.join(settings.connect) or 'none'})"
        unreachable = settings.mode == "client" and "Unable to connect" in str(exc)
        cls = ZenohUnreachable if unreachable else ConfigError
        held = None
        if "Address already in use" in str(exc):
            held = who_holds(listen_endpoints(conf))
        raise cls(f"zenoh: cannot open the session{where}: {zenoh_message(exc, held)}") from exc
    warning = exposure_warning(settings)
    if warning:
        log.warning("%s", warning)
    return session


def listen_endpoints(conf: Any) -> list[str]:
    """The endpoints a ``zenoh.Config`` listens on (Zenoh allows one list per mode)."""
    value = json.loads(conf.get_json("listen/endpoints"))
    mode = json.loads(conf.get_json("mode")) or "peer"
    return list(value.get(mode, []) if isinstance(value, dict) else value)


def exposure_warning(settings: ZenohSettings) -> str | None:
    """What to say when the session listens off the loopback (None when it does not)."""
    exposed = exposed_endpoints(settings)
    if not exposed:
        return None
    return (
        f"listening on {', '.join(exposed)}, not only the loopback: tips, points and status "
        "are open to that network (anyone who reaches it can read them; see the security "
        "section of the documentation for mutual TLS)"
    )
