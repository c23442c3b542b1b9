"""What ``idcmmd`` publishes, as pydantic models: the documentation and the JSON Schema.

The models are the contract (``daemon/schemas/*.json`` is generated from them
and a test keeps the two equal). They are *not* used on the hot path:
validating ~700 tips a second would cost more than the kinematics, so
:class:`TipEncoder` formats the same fields with one pre-built ``%`` format
string, and the tests validate what was published against these models.

Key expressions, under ``idcmm/<arm>/``: ``tip`` (every reading), ``point``
(pedal presses), ``status`` (publication and queryable), ``calibration``
(queryable), ``alive`` (liveliness token).
"""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

SCHEMA_DIR = Path(__file__).with_name("schemas")
KEY_ROOT = "idcmm"


class Leaf(StrEnum):
    """The last part of a key, ``idcmm/<arm>/<leaf>``: what kind of message is under it."""

    TIP = "tip"
    POINT = "point"
    STATUS = "status"
    CALIBRATION = "calibration"
    ALIVE = "alive"


def key(arm: str, leaf: Leaf | Literal["*"]) -> str:
    """The key expression of ``leaf`` (tip, point, status, calibration, alive; ``*``: all)
    for ``arm``."""
    return f"{KEY_ROOT}/{arm}/{leaf}"


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


Vec3 = list[float]


class TipMessage(_Message):
    """``idcmm/<arm>/tip``: one calibrated reading."""

    seq: int = Field(description="the driver's packet sequence number (+1 per decoded packet)")
    t_ns: int = Field(description="host wall clock at the packet's arrival, ns since the epoch")
    t_device: int | None = Field(description="the arm's 14-bit timer ticks, when streamed")
    tip_mm: Vec3 = Field(min_length=3, max_length=3, description="tip in the base frame, mm")
    axis: Vec3 = Field(
        min_length=3,
        max_length=3,
        description="unit vector from the handle towards the tip (into the material), base frame",
    )
    joint_deg: list[float] = Field(
        min_length=5, max_length=5, description="joint sensor readings θ, degrees"
    )
    buttons: int = Field(description="pedal bitmask: bit 0 right/single, bit 1 left")
    calibration: str = Field(description="digest of the calibration in force")
    u_mm: Vec3 | None = Field(
        None,
        min_length=3,
        max_length=3,
        description="standard uncertainty of tip_mm per axis, of the pose at most "
        "1/tip_uncertainty_hz s before (one reading, no averaging); only with "
        "tip_uncertainty_hz > 0 and a calibration with covariance: the status's "
        "calibration.tip_uncertainty says which",
    )


class PointMessage(_Message):
    """``idcmm/<arm>/point``: a digitised point, the still tip around a pedal press."""

    seq: int = Field(description="point number since the daemon started, from 1")
    t_ns: int = Field(description="host wall clock of the press, ns since the epoch")
    pedal: Literal["right", "left"] = Field(description="which pedal (right = the single pedal)")
    button: int = Field(description="the pedal's bit index (0 right/single, 1 left)")
    tip_mm: Vec3 = Field(min_length=3, max_length=3, description="mean tip of the still samples")
    std_mm: Vec3 = Field(
        min_length=3, max_length=3, description="sample standard deviation per axis, mm"
    )
    axis: Vec3 = Field(
        min_length=3,
        max_length=3,
        description="mean handle→tip stylus direction of the still samples, normalised",
    )
    n: int = Field(ge=1, description="number of still samples averaged")
    window_s: float = Field(description="half-width of the window around the press, s")
    calibration: str = Field(description="digest of the calibration in force")
    joint_deg: list[float] | None = Field(
        None,
        min_length=5,
        max_length=5,
        description="mean joint readings θ of the still samples, degrees: the point re-made "
        "with another calibration (idcmmd reprocess)",
    )
    u_mm: Vec3 | None = Field(
        None,
        min_length=3,
        max_length=3,
        description="standard uncertainty of tip_mm per axis (calibration, joints, averaging); "
        "null when the calibration holds no covariance (see u_note)",
    )
    cov_mm2: list[Vec3] | None = Field(
        None, min_length=3, max_length=3, description="the 3×3 covariance of tip_mm, mm²"
    )
    u_note: str | None = Field(None, description="why there is no u_mm, when there is none")


class DeviceInfo(_Message):
    product_id: str
    product_name: str
    model_name: str
    serial: str
    version: str
    counts_per_rev: list[int]


class LastCheck(_Message):
    """The latest ``idcmmd check`` of the calibration in force, from its history."""

    time: str = Field(description="when, ISO 8601")
    verdict: str = Field(description="consistent or drifted")
    worst: str | None = Field(description="the figure furthest out for its U")


class CalibrationInfo(_Message):
    digest: str = Field(description="KinematicModel.digest() of the model in force")
    source: str = Field(description="file path, 'preset:NAME' or 'arm' (nominal from EEPROM)")
    loaded_t_ns: int = Field(description="when it came into force, wall clock ns")
    error: str | None = Field(
        None, description="why the last reload was refused (the old calibration stays in force)"
    )
    warning: str | None = Field(None, description="e.g. the file names another arm's serial")
    tip_uncertainty: str | None = Field(
        None, description="whether tips carry u_mm, and if not how to get a point's uncertainty"
    )
    age_days: float | None = Field(
        None, description="days since the calibration file was written (its modification time)"
    )
    last_check: LastCheck | None = Field(
        None, description="the latest interim check of this calibration (idcmmd check)"
    )
    recalibrate: str | None = Field(
        None,
        description="why to recalibrate (the latest check found the arm drifted, or none "
        "passed within check_period_days); null: no need",
    )


class State(StrEnum):
    """The daemon's connection to its arm, as ``status.state`` says it on the wire."""

    STARTING = "starting"  # the process is up, nothing tried yet
    SIGNING_ON = "signing-on"  # opening the port, signing on, reading the arm's identity
    CONNECTED = "connected"  # streaming: tips are being published
    DISCONNECTED = "disconnected"  # a fault; reconnecting with backoff (last_error says why)
    STOPPING = "stopping"  # SIGTERM/SIGINT: the last status before the process exits


def state_of(status: dict[str, object]) -> State | None:
    """The state a status message (as parsed JSON) reports; None when it is missing or one
    this program does not know (a newer daemon's)."""
    try:
        return State(str(status.get("state")))
    except ValueError:
        return None


class StatusMessage(_Message):
    """``idcmm/<arm>/status``: published on every change of state and every status interval."""

    arm: str
    state: State = Field(description="the connection to the arm (see State)")
    port: str = Field(description="the serial URL the daemon opens")
    device: DeviceInfo | None = Field(description="identity of the connected arm, if any")
    homed: bool = Field(description="HOME_POS was sent on this connection (home_on_connect)")
    home_reference: Literal["power-on", "home_pos"] = Field(
        description="where the angle registers came from: the power-on preload or HOME_POS"
    )
    packet_rate_hz: float = Field(description="readings per second over the last interval")
    packets: int = Field(description="readings since start")
    decode_errors: int = Field(description="packets the driver discarded, since start")
    implausible: int = Field(
        description="well-formed packets refused by the plausibility checks, since start"
    )
    implausible_by: dict[str, int] = Field(
        description="the same by check: framing, buttons, timer, spike"
    )
    reconnects: int = Field(description="successful reconnections since start")
    points: int
    points_rejected: int = Field(description="presses without enough still samples")
    uptime_s: float
    last_error: str | None = Field(description="the last device fault, if any")
    calibration: CalibrationInfo | None
    version: str
    t_ns: int


MESSAGES: dict[str, type[BaseModel]] = {
    "tip": TipMessage,
    "point": PointMessage,
    "status": StatusMessage,
}


def schema_text(model: type[BaseModel]) -> str:
    """The committed form of a model's JSON Schema (sorted, indented, newline at end)."""
    return json.dumps(model.model_json_schema(), indent=2, sort_keys=True) + "\n"


def write_schemas(folder: Path = SCHEMA_DIR) -> list[Path]:
    """Regenerate ``schemas/<leaf>.json`` after changing a model.

    ``python -c "from idcmm.daemon.messages import write_schemas; write_schemas()"``
    """
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for leaf, model in MESSAGES.items():
        path = folder / f"{leaf}.json"
        path.write_text(schema_text(model), encoding="utf-8")
        out.append(path)
    return out


class TipEncoder:
    """The tip message as bytes, from one pre-built format string per calibration.

    Field order and names are those of :class:`TipMessage`; millimetres carry
    four decimals (0.1 µm), axes seven, joints five (finer than one count).
    :meth:`encode_u` adds ``u_mm`` (six decimals, 1 nm) at the end.
    """

    __slots__ = ("_fmt", "_fmt_u")

    def __init__(self, digest: str) -> None:
        head = (
            '{"seq":%d,"t_ns":%d,"t_device":%s,"tip_mm":[%.4f,%.4f,%.4f],'
            '"axis":[%.7f,%.7f,%.7f],"joint_deg":[%.5f,%.5f,%.5f,%.5f,%.5f],'
            '"buttons":%d,"calibration":"' + digest + '"'
        )
        self._fmt = head + "}"
        self._fmt_u = head + ',"u_mm":[%.6f,%.6f,%.6f]}'

    def encode(
        self,
        seq: int,
        t_ns: int,
        t_device: int | None,
        tip: tuple[float, float, float],
        axis: tuple[float, float, float],
        joint_deg: tuple[float, ...],
        buttons: int,
    ) -> bytes:
        return (
            self._fmt
            % (
                seq,
                t_ns,
                "null" if t_device is None else t_device,
                *tip,
                *axis,
                *joint_deg,
                buttons,
            )
        ).encode()

    def encode_u(
        self,
        seq: int,
        t_ns: int,
        t_device: int | None,
        tip: tuple[float, float, float],
        axis: tuple[float, float, float],
        joint_deg: tuple[float, ...],
        buttons: int,
        u_mm: tuple[float, float, float],
    ) -> bytes:
        """:meth:`encode` with the tip's standard uncertainty per axis."""
        return (
            self._fmt_u
            % (
                seq,
                t_ns,
                "null" if t_device is None else t_device,
                *tip,
                *axis,
                *joint_deg,
                buttons,
                *u_mm,
            )
        ).encode()
