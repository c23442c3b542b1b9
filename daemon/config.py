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
from dataclasses import dataclass
from enum import Enum, StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from idcmm.calibration.fileio import FileFormatError, problems_from
from idcmm.daemon.errors import Failure, UsageError
from idcmm.driver.stream import StreamSettings

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

DEFAULT_CONFIG_PATH = Path("/etc/idcmmd/idcmmd.toml")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: The calibration in force for ``--emulate`` when none is named: the paper's
#: calibrated Table 2, the same arm the emulator's joints come from.
EMULATE_CALIBRATION = "preset:paper-true"


class ConfigError(UsageError):
    """A setting ``idcmmd`` refuses; the message names the file or flag, the key and why."""


class ZenohUnreachable(Failure):
    """Client mode found no router at its endpoints: not a configuration error, retry (exit 1)."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class StreamSection(_Section):
    """``[stream]``: REPORT_MOTION arguments (see the protocol sheet; all zero = fixed rate
    at line speed) and the daemon's packet checks. The driver's part: :meth:`driver_stream`."""

    delay_ms: int = Field(0, ge=0, le=65535)
    min_change_counts: int = Field(0, ge=0, le=65535)
    timer: bool = True
    #: refuse packets no arm can send (the driver's framing, button, timer and spike
    #: checks); false publishes every well-formed packet, damaged or not
    plausibility: bool = True
    #: the spike check's limit: the fastest a hand turns a joint, degrees per second
    max_joint_speed_dps: float = Field(720.0, gt=0.0, le=100000.0)

    def driver_stream(self) -> StreamSettings:
        """The REPORT_MOTION part, as the driver takes it."""
        return StreamSettings(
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


class ZenohMode(StrEnum):
    """How a Zenoh session takes part in the network."""

    PEER = "peer"
    CLIENT = "client"
    ROUTER = "router"


#: ``<protocol>/<address>[?<metadata>][#<config>]``, as Zenoh writes an endpoint.
_ENDPOINT = re.compile(r"^(?P<proto>[a-z][a-z0-9-]*)/(?P<address>[^?#]+)(\?[^#]*)?(#.*)?$")
#: The protocols whose address is HOST:PORT.
_HOST_PORT = ("tcp", "udp", "tls", "quic", "ws")


def endpoint_problem(text: str) -> str | None:
    """Why ``text`` is not a Zenoh endpoint (checked before Zenoh sees it), or None."""
    example = "tcp/HOST:PORT, e.g. tcp/127.0.0.1:7447"
    m = _ENDPOINT.match(text)
    if m is None:
        host_port = re.fullmatch(r"(\[[^\]]+\]|[^/:\s]+):(\d+)", text)
        if host_port:
            return f"{text!r} is not an endpoint: write tcp/{text}"
        return f"{text!r} is not an endpoint: expected {example}"
    if m["proto"] in _HOST_PORT:
        host, sep, port = m["address"].rpartition(":")
        if not sep or not host or not port.isdigit() or int(port) > 65535:
            return f"{text!r}: expected {m['proto']}/HOST:PORT with a port 0-65535"
    return None


def endpoint_argument(text: str) -> str:
    """argparse type of ``--listen`` and ``--connect``."""
    problem = endpoint_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


class ZenohSettings(_Section):
    mode: ZenohMode = ZenohMode.PEER
    listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    gossip: bool = False
    config: Path | None = Field(default=None, description="a Zenoh JSON5 configuration file")

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for ep in value:
            problem = endpoint_problem(ep)
            if problem:
                raise ValueError(problem)
        return value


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
    tip_uncertainty_hz: float = Field(0.0, ge=0.0)
    status_interval_s: float = Field(1.0, gt=0.0)
    home_on_connect: bool = False
    stream: StreamSection = Field(default_factory=StreamSection)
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
def add_zenoh_arguments(
    parser: argparse.ArgumentParser, modes: tuple[ZenohMode, ...] = tuple(ZenohMode)
) -> None:
    """The Zenoh flags every session-opening subcommand shares (``modes``: the ones that make
    sense for it)."""
    g = parser.add_argument_group("Zenoh")
    g.add_argument(
        "--zenoh-config", metavar="FILE", type=Path, help="Zenoh JSON5 configuration file"
    )
    g.add_argument(
        "--mode",
        choices=[m.value for m in modes],
        help="Zenoh session mode" if len(modes) > 1 else f"Zenoh session mode: {modes[0]} only",
    )
    g.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        type=endpoint_argument,
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; replaces the default)",
    )
    g.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        type=endpoint_argument,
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


def viewer_settings(
    args: argparse.Namespace, default_connect: str = DEFAULT_ENDPOINT
) -> ZenohSettings:
    """A viewer's (``watch``, ``capture``, the bridges): a peer that connects to the daemon
    (``--connect``, default the local one) and listens nowhere, unless the flags say otherwise."""
    return zenoh_settings_from(
        args, ZenohSettings(mode=ZenohMode.PEER, listen=[], connect=[default_connect])
    )


def zenoh_config_from(settings: ZenohSettings) -> zenoh.Config:
    """Build and validate the ``zenoh.Config`` for ``settings``.

    Unknown keys in a JSON5 file are refused by Zenoh itself; the error is
    re-raised as :class:`ConfigError` naming the file, in Zenoh's words without
    its Rust internals.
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
            raise ConfigError(
                f"{settings.config}: not a valid Zenoh configuration: {zenoh_message(exc)}"
            ) from exc
        wanted = explicit | _unset_scouting(conf)
    else:
        conf = zenoh.Config()
        wanted = set(ZenohSettings.model_fields)
    mode = settings.mode
    if mode is ZenohMode.CLIENT:
        if "listen" in explicit and settings.listen:
            raise ConfigError("zenoh.listen: a client does not listen; use mode peer or router")
        if not settings.connect and settings.config is None:
            raise ConfigError("zenoh.connect: client mode needs an endpoint to connect to")
    values = {
        "mode": ("mode", mode.value),
        "listen": ("listen/endpoints", [] if mode is ZenohMode.CLIENT else settings.listen),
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
            raise ConfigError(f"zenoh.{name}: {zenoh_message(exc)} (got {value!r})") from exc
    return conf


def _unset_scouting(conf: zenoh.Config) -> set[str]:
    """Scouting keys a Zenoh file leaves out: they get the daemon's defaults (off), not
    Zenoh's own (multicast on), so a file that only adds TLS does not start announcing."""
    keys = {"multicast_scouting": "scouting/multicast/enabled", "gossip": "scouting/gossip/enabled"}
    return {name for name, key in keys.items() if conf.get_json(key) == "null"}


# ------------------------------------------------------------ what Zenoh says
class ZenohFault(Enum):
    """What went wrong, as far as Zenoh's error text tells (it has no error codes)."""

    ADDRESS_IN_USE = "another process listens there already (another idcmmd run?)"
    NO_SUCH_ADDRESS = "this machine has no such address"
    UNREACHABLE = "nothing answers there"
    BAD_ENDPOINT = "not an endpoint"
    OTHER = "other"


#: (what Zenoh's text holds, what it means): the one place Zenoh's words are read.
_SYMPTOMS = (
    ("Address already in use", ZenohFault.ADDRESS_IN_USE),
    ("Cannot assign requested address", ZenohFault.NO_SUCH_ADDRESS),
    ("Unable to connect", ZenohFault.UNREACHABLE),
    ("not supported for", ZenohFault.BAD_ENDPOINT),
    ("Endpoints must be of the form", ZenohFault.BAD_ENDPOINT),
)
#: What to do about each.
_HINTS = {
    ZenohFault.ADDRESS_IN_USE: "another process listens there already (another idcmmd run?): "
    "--listen another port, or give this arm its own name with --arm and its own port",
    ZenohFault.NO_SUCH_ADDRESS: "this machine has no such address: --listen one of its own "
    "(tcp/127.0.0.1:PORT, or tcp/0.0.0.0:PORT for every network)",
    ZenohFault.UNREACHABLE: "nothing answers there: is idcmmd run (or the router) running?",
    ZenohFault.BAD_ENDPOINT: "endpoints look like tcp/HOST:PORT (or tls/, udp/, quic/)",
}


def classify(exc: BaseException) -> ZenohFault:
    """The kind of a Zenoh error."""
    text = str(exc)
    return next((fault for symptom, fault in _SYMPTOMS if symptom in text), ZenohFault.OTHER)


#: Zenoh's messages end in Rust source locations (`` at /root/.cargo/…/tcp.rs:61.``).
_RUST_SOURCE = re.compile(r"\s*\bat \S+\.rs:\d+\.?")
#: A JSON5 error wraps the message: ``Json5Err(Message { msg: "…", location: … })``.
_JSON5_MESSAGE = re.compile(r'Json5Err\(Message \{ msg: "(?P<msg>.*?)", location: .*', re.DOTALL)
LOOPBACK_HOSTS = ("localhost", "::1", "[::1]")


def zenoh_message(exc: BaseException, hint: str | None = None) -> str:
    """Zenoh's error text without Rust source paths, with ``hint`` or one known for it."""
    raw = str(exc)
    wrapped = _JSON5_MESSAGE.search(raw)
    text = wrapped["msg"] if wrapped else raw
    text = _RUST_SOURCE.sub("", text).strip().rstrip(".! ")
    text = re.sub(r"\s+", " ", text).replace("[", "").replace("]", "")
    hint = hint or _HINTS.get(classify(exc))
    return f"{text} — {hint}" if hint else text


# ------------------------------------------------------------ where a session is
@dataclass(frozen=True)
class Endpoints:
    """Where a session really listens and connects: its configuration as Zenoh will use it
    (a JSON5 file's endpoints included, Zenoh's own defaults where nothing is said)."""

    mode: ZenohMode
    listen: tuple[str, ...]
    connect: tuple[str, ...]

    def describe(self) -> str:
        """``zenoh peer listening on …, connecting to …``."""
        parts = []
        if self.mode is not ZenohMode.CLIENT:
            parts.append(f"listening on {', '.join(self.listen) or 'nothing'}")
        if self.connect or self.mode is ZenohMode.CLIENT:
            parts.append(f"connecting to {', '.join(self.connect) or 'nothing'}")
        return f"zenoh {self.mode.value} " + ", ".join(parts)

    def reached_via(self) -> str:
        """How a viewer's messages name the way to the daemon."""
        return ", ".join(self.connect) or "the Zenoh network"


def endpoints_of(settings: ZenohSettings) -> Endpoints:
    """The endpoints of the session ``settings`` open (raises ConfigError as
    :func:`zenoh_config_from`)."""
    conf = zenoh_config_from(settings)
    mode = ZenohMode(json.loads(conf.get_json("mode")) or ZenohMode.PEER.value)

    def listed(key: str) -> tuple[str, ...]:
        value = json.loads(conf.get_json(key))
        if isinstance(value, dict):  # Zenoh's per-mode defaults
            value = value.get(mode.value, [])
        return tuple(str(v) for v in value or ())

    return Endpoints(mode, listed("listen/endpoints"), listed("connect/endpoints"))


def exposed_endpoints(settings: ZenohSettings) -> list[str]:
    """The listen endpoints that are not on the loopback (reachable from a network)."""
    out = []
    for ep in endpoints_of(settings).listen:
        if endpoint_problem(ep) is not None:
            continue
        _, _, address = ep.partition("/")
        host = address.rpartition(":")[0] or address
        host = host.split("#")[0]
        if not (host.startswith("127.") or host in LOOPBACK_HOSTS):
            out.append(ep)
    return out


def open_zenoh(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session; a refused endpoint is a configuration error, not a traceback,
    and no router to connect to (client mode) is :class:`ZenohUnreachable`.

    Listening off the loopback is allowed but said out loud (a warning on
    stderr): every tip and point is then readable from that network.
    """
    import zenoh

    from idcmm.daemon.zenoh_probe import who_holds

    conf = zenoh_config_from(settings)
    endpoints = endpoints_of(settings)
    where = endpoints.describe()
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        unreachable = settings.mode is ZenohMode.CLIENT and classify(exc) is ZenohFault.UNREACHABLE
        cls = ZenohUnreachable if unreachable else ConfigError
        held = None
        if classify(exc) is ZenohFault.ADDRESS_IN_USE:
            held = who_holds(endpoints.listen)
        raise cls(f"zenoh: cannot open the session ({where}): {zenoh_message(exc, held)}") from exc
    warning = exposure_warning(settings)
    if warning:
        log.warning("%s", warning)
    return session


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
