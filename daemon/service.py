"""The measurement loop: arm → calibrated model → Zenoh, surviving every device fault.

One thread does everything that touches the arm or the model, so a
calibration swap is atomic by construction: it happens between two readings,
in the loop itself. Signal handlers and Zenoh callbacks only set flags or read
prepared bytes.

The arm comes through a narrow seam: ``connect()`` returns an opened,
streaming object with ``next_event(timeout)``, ``close()``, ``info`` and
``stats`` (the driver's :class:`~idcmm.driver.arm.Arm`). A connection that
fails or breaks is closed and a new one opened after a backoff; the Zenoh
session, and everything declared on it, stays.

Per reading the loop does the kinematics, one ``%`` format and one ``put``;
everything else (watchdog, status, the calibration file's mtime, stop and
reload flags) runs at most ten times a second, at "housekeeping".
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from idcmm.calibration.files import FileFormatError, parse_calibration
from idcmm.calibration.model import KinematicModel, preset_path
from idcmm.driver.arm import ButtonEvent, JointReading
from idcmm.driver.errors import ArmError

from . import __version__
from .config import Settings
from .messages import PointMessage, TipEncoder
from .points import PEDALS, Point, PointDetector

log = logging.getLogger(__name__)

HOUSEKEEPING_S = 0.1
FILE_POLL_S = 1.0
EVENT_TIMEOUT_S = 0.2


class ArmLike(Protocol):
    info: Any
    stats: Any

    def next_event(self, timeout: float | None) -> Any: ...

    def close(self) -> None: ...


Connector = Callable[[], ArmLike]


class Publisher(Protocol):
    """What the loop needs of :class:`~idcmm.daemon.publish.Channels`."""

    tip: Any
    point: Any
    status_provider: Callable[[], bytes] | None

    def publish_status(self, payload: bytes) -> None: ...

    def set_calibration(self, payload: bytes) -> None: ...


@dataclass(frozen=True)
class Calibration:
    """A model in force with where it came from and the exact bytes that were validated."""

    model: KinematicModel
    source: str
    document: bytes
    loaded_t_ns: int
    path: Path | None = None
    stamp: tuple[int, int, int] | None = None  # (mtime_ns, size, inode) when loaded

    @property
    def digest(self) -> str:
        return self.model.digest()


def _stamp(path: Path) -> tuple[int, int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return (st.st_mtime_ns, st.st_size, st.st_ino)


def load_calibration(spec: str) -> Calibration:
    """Load ``spec``: a file path or ``preset:NAME``. Raises FileFormatError."""
    if spec.startswith("preset:"):
        try:
            path = preset_path(spec.removeprefix("preset:"))
        except ValueError as exc:
            raise FileFormatError(spec, [("calibration", str(exc))]) from None
    else:
        path = Path(spec)
    stamp = _stamp(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(path, [("", f"cannot read: {exc.strerror or exc}")]) from exc
    model = parse_calibration(data, path)
    return Calibration(model, spec, data, time.time_ns(), path, stamp)


def calibration_from_arm(info: Any) -> Calibration:
    """The nominal model from the arm's own EEPROM block (``calibration = "arm"``)."""
    from idcmm.calibration.sdk import model_from_dh05

    dh = info.dh05
    if dh is None:
        raise FileFormatError("arm", [("dh05", "the arm sent no DH0.5 parameter block")])
    model = model_from_dh05(dh.alpha_raw, dh.a_mils, dh.d_mils, dh.beta_raw, arm=info.identity())
    doc = json.dumps(model.to_document(), indent=2).encode()
    return Calibration(model, "arm", doc, time.time_ns())


class Service:
    """The loop behind ``idcmmd run``; :meth:`run` returns after :meth:`request_stop`."""

    def __init__(
        self,
        settings: Settings,
        connect: Connector,
        channels: Publisher,
        *,
        calibration: Calibration | None,
        port_label: str,
        notifier: Any = None,
    ) -> None:
        if calibration is None and settings.calibration != "arm":
            raise ValueError("a calibration is required unless settings.calibration == 'arm'")
        self.settings = settings
        self._connect = connect
        self._channels = channels
        self._notifier = notifier
        self._port_label = port_label
        self._stop = threading.Event()
        self._reload = False
        self._cal = calibration
        self._cal_error: str | None = None
        self._cal_warning: str | None = None
        self._encoder = TipEncoder(calibration.digest) if calibration else None
        p = settings.points
        self._points = PointDetector(p.window_s, p.still_mm, p.min_samples)
        self._tip_period = 1.0 / settings.tip_rate_hz if settings.tip_rate_hz > 0 else 0.0
        # status counters
        self._t0 = time.monotonic()
        self._state = "starting"
        self._device: dict[str, Any] | None = None
        self._homed = False
        self._packets = 0
        self._decode_errors_closed = 0  # from connections already closed
        self._implausible_closed: dict[str, int] = {}
        self._arm: ArmLike | None = None
        self._connections = 0
        self._points_sent = 0
        self._points_rejected = 0
        self._last_error: str | None = None
        self._rate = 0.0
        self._rate_mark = (self._t0, 0)
        self._status_due = 0.0
        self._watchdog_due = 0.0
        self._file_due = 0.0
        self._ready = False
        self._clock_offset = time.time() - time.monotonic()
        if calibration:
            channels.set_calibration(calibration.document)
        channels.status_provider = self.status_bytes

    # --------------------------------------------------------------- control
    def request_stop(self) -> None:
        """Safe from a signal handler or another thread."""
        self._stop.set()

    def request_reload(self) -> None:
        """Reload the calibration file at the next housekeeping (SIGHUP)."""
        self._reload = True

    @property
    def calibration(self) -> Calibration | None:
        return self._cal

    # ------------------------------------------------------------------ loop
    def run(self) -> None:
        backoff = self.settings.reconnect.backoff_min_s
        self._publish_status()
        while not self._stop.is_set():
            if self._state == "starting":
                self._set_state("signing-on")
            try:
                arm = self._connect()
            except (ArmError, OSError) as exc:
                self._fault(exc)
                self._wait(backoff)
                backoff = min(2 * backoff, self.settings.reconnect.backoff_max_s)
                continue
            self._arm = arm
            try:
                self._on_connected(arm)
                backoff = self.settings.reconnect.backoff_min_s
                self._stream(arm)
            except (ArmError, OSError, FileFormatError) as exc:  # the last: an arm without DH0.5
                self._fault(exc)
            finally:
                self._arm = None
                self._decode_errors_closed += _decode_errors(arm)
                for reason, n in _implausible(arm).items():
                    self._implausible_closed[reason] = self._implausible_closed.get(reason, 0) + n
                try:
                    arm.close()
                except (ArmError, OSError) as exc:
                    log.debug("closing the arm after a fault: %s", exc)
            if not self._stop.is_set():
                self._wait(backoff)
        self._set_state("stopping")
        if self._notifier is not None:
            self._notifier.stopping()

    def _wait(self, seconds: float) -> None:
        """Back off, still pinging the watchdog and serving reloads."""
        deadline = time.monotonic() + seconds
        while not self._stop.is_set():
            now = time.monotonic()
            self._housekeeping(now)
            if now >= deadline:
                return
            self._stop.wait(min(HOUSEKEEPING_S, deadline - now))

    def _on_connected(self, arm: ArmLike) -> None:
        info = arm.info
        self._device = {
            "product_id": info.product_id,
            "product_name": info.product_name,
            "model_name": info.model_name,
            "serial": info.serial,
            "version": info.version,
            "counts_per_rev": list(info.counts_per_rev),
        }
        self._homed = self.settings.home_on_connect
        if self.settings.calibration == "arm":
            self._install(calibration_from_arm(info))
        self._check_identity()
        self._connections += 1
        self._last_error = None
        log.info(
            "connected to %s %s (serial %s) on %s",
            info.product_name,
            info.model_name,
            info.serial,
            self._port_label,
        )
        self._set_state("connected")

    def _stream(self, arm: ArmLike) -> None:
        next_event = arm.next_event
        put = self._channels.tip.put
        points = self._points
        period = self._tip_period
        next_tip = 0.0
        n = self._packets
        due = 0.0
        model = self._cal.model  # type: ignore[union-attr]
        encode = self._encoder.encode  # type: ignore[union-attr]
        offset = self._clock_offset
        try:
            while True:
                ev = next_event(EVENT_TIMEOUT_S)
                if type(ev) is JointReading:
                    t = ev.t
                    tip, axis = model.tip_and_stylus_one(ev.joint_deg)
                    n += 1
                    point = points.add(t, tip, axis)
                    if point is not None:
                        self._emit_point(point)
                    if not period or t >= next_tip:
                        if period:  # keep the average rate; after a gap, start afresh
                            next_tip = next_tip + period if t - next_tip < period else t + period
                        put(
                            encode(
                                ev.seq,
                                int((t + offset) * 1e9),
                                ev.t_device,
                                tip,
                                axis,
                                ev.joint_deg,
                                ev.buttons,
                            )
                        )
                        if not self._ready:
                            self._became_ready()
                    if t < due:
                        continue
                elif isinstance(ev, ButtonEvent):
                    if ev.pressed:
                        points.press(ev.t, ev.button)
                    continue
                now = time.monotonic()
                due = now + HOUSEKEEPING_S
                self._packets = n
                if self._stop.is_set():
                    return
                if self._housekeeping(now):
                    model = self._cal.model  # type: ignore[union-attr]
                    encode = self._encoder.encode  # type: ignore[union-attr]
                offset = self._clock_offset
        finally:
            self._packets = n  # readings since the last housekeeping count too

    def _became_ready(self) -> None:
        self._ready = True
        if self._notifier is not None:
            self._notifier.ready(f"publishing idcmm/{self.settings.arm}/tip")
        log.info("first tip published on idcmm/%s/tip", self.settings.arm)

    # ---------------------------------------------------------- housekeeping
    def _housekeeping(self, now: float) -> bool:
        """Watchdog, reloads, status; True when the calibration in force changed."""
        changed = False
        notifier = self._notifier
        if notifier is not None and notifier.watchdog_interval and now >= self._watchdog_due:
            notifier.watchdog()
            self._watchdog_due = now + notifier.watchdog_interval
        if self._reload or (
            now >= self._file_due and self.settings.watch_calibration and self._file_changed()
        ):
            self._reload = False
            changed = self._reload_calibration()
        if now >= self._file_due:
            self._file_due = now + FILE_POLL_S
        if now >= self._status_due:
            self._clock_offset = time.time() - time.monotonic()
            self._publish_status(now)
        return changed

    def _file_changed(self) -> bool:
        cal = self._cal
        if cal is None or cal.path is None:
            return False
        return _stamp(cal.path) != cal.stamp

    def _reload_calibration(self) -> bool:
        cal = self._cal
        if cal is None or cal.path is None:
            log.info("nothing to reload: the calibration comes from %s", self.settings.calibration)
            return False
        try:
            new = load_calibration(cal.source)
        except FileFormatError as exc:
            self._cal_error = str(exc)
            # remember the refused version so a bad file is reported once, not every second
            self._cal = Calibration(
                cal.model, cal.source, cal.document, cal.loaded_t_ns, cal.path, _stamp(cal.path)
            )
            log.error("calibration refused, keeping %s in force: %s", cal.digest, exc)
            self._publish_status()
            return False
        self._install(new)
        log.info("calibration %s from %s in force", new.digest, new.source)
        return True

    def _install(self, cal: Calibration) -> None:
        self._cal = cal
        self._cal_error = None
        self._encoder = TipEncoder(cal.digest)
        self._channels.set_calibration(cal.document)
        self._check_identity()
        self._publish_status()

    def _check_identity(self) -> None:
        cal, dev = self._cal, self._device
        self._cal_warning = None
        if cal is None or dev is None or not cal.model.arm or cal.source.startswith("preset:"):
            return  # a shipped preset belongs to no particular arm
        want = cal.model.arm.get("serial")
        if want and dev["serial"] and want != dev["serial"]:
            self._cal_warning = (
                f"the calibration is for serial {want}, the connected arm is {dev['serial']}"
            )
            log.warning("%s", self._cal_warning)

    # ----------------------------------------------------------------- faults
    def _fault(self, exc: BaseException) -> None:
        text = f"{type(exc).__name__}: {exc}"
        if text != self._last_error or self._state != "disconnected":
            log.warning("arm on %s: %s", self._port_label, text)
        self._last_error = text
        self._set_state("disconnected")

    # ----------------------------------------------------------------- points
    def _emit_point(self, p: Point) -> None:
        cal = self._cal
        if not p.still or cal is None:
            self._points_rejected += 1
            log.info(
                "pedal %s: only %d of %d samples still within %.3g mm; no point",
                PEDALS[p.button & 1],
                p.n,
                p.window,
                self.settings.points.still_mm,
            )
            return
        self._points_sent += 1
        msg = PointMessage(
            seq=self._points_sent,
            t_ns=int((p.t + self._clock_offset) * 1e9),
            pedal=PEDALS[p.button & 1],
            button=p.button,
            tip_mm=list(p.tip_mm),
            std_mm=list(p.std_mm),
            axis=list(p.axis),
            n=p.n,
            window_s=self.settings.points.window_s,
            calibration=cal.digest,
        )
        self._channels.point.put(msg.model_dump_json().encode())

    # ----------------------------------------------------------------- status
    def _set_state(self, state: str) -> None:
        if state != self._state:
            self._state = state
            if self._notifier is not None:
                self._notifier.status(state)
            self._publish_status()

    def status(self, now: float | None = None) -> dict[str, Any]:
        """The status message as a dict; reads only, so Zenoh's thread may call it."""
        now = time.monotonic() if now is None else now
        cal = self._cal
        arm = self._arm
        implausible = dict(self._implausible_closed)
        for reason, n in (_implausible(arm) if arm else {}).items():
            implausible[reason] = implausible.get(reason, 0) + n
        return {
            "arm": self.settings.arm,
            "state": self._state,
            "port": self._port_label,
            "device": self._device if self._state == "connected" else None,
            "homed": self._homed,
            "home_reference": "home_pos" if self._homed else "power-on",
            "packet_rate_hz": round(self._rate, 2) if self._state == "connected" else 0.0,
            "packets": self._packets,
            "decode_errors": self._decode_errors_closed + (_decode_errors(arm) if arm else 0),
            "implausible": sum(implausible.values()),
            "implausible_by": implausible,
            "reconnects": max(0, self._connections - 1),
            "points": self._points_sent,
            "points_rejected": self._points_rejected,
            "uptime_s": round(now - self._t0, 3),
            "last_error": self._last_error,
            "calibration": None
            if cal is None
            else {
                "digest": cal.digest,
                "source": cal.source,
                "loaded_t_ns": cal.loaded_t_ns,
                "error": self._cal_error,
                "warning": self._cal_warning,
            },
            "version": __version__,
            "t_ns": time.time_ns(),
        }

    def status_bytes(self) -> bytes:
        return json.dumps(self.status()).encode()

    def _publish_status(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        t_mark, n_mark = self._rate_mark
        if now - t_mark >= 0.5:
            self._rate = (self._packets - n_mark) / (now - t_mark)
            self._rate_mark = (now, self._packets)
        self._status_due = now + self.settings.status_interval_s
        self._channels.publish_status(json.dumps(self.status(now)).encode())


def _decode_errors(arm: ArmLike) -> int:
    stats = getattr(arm, "stats", None)
    return int(getattr(stats, "decode_errors", 0) or 0)


def _implausible(arm: ArmLike) -> dict[str, int]:
    """The driver's refused packets by check (a copy: Zenoh's thread reads status)."""
    by = getattr(getattr(arm, "stats", None), "implausible_by", None)
    return dict(by) if isinstance(by, dict) else {}


def arm_connector(settings: Settings, url: str) -> Connector:
    """Open ``url`` with the driver, sign on, optionally home, and start REPORT_MOTION."""
    from idcmm.driver.arm import Arm

    s = settings.stream

    def connect() -> ArmLike:
        arm = Arm(
            url,
            baudrate=settings.baudrate,
            timeout=1.0,
            plausibility=s.plausibility,
            max_joint_speed_dps=s.max_joint_speed_dps,
        )
        try:
            arm.open()
            if settings.home_on_connect:
                arm.home()
            arm.start_stream(
                delay_ms=s.delay_ms, timer=s.timer, min_change_counts=s.min_change_counts
            )
        except BaseException:
            arm.close()
            raise
        return arm

    return connect
