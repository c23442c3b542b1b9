"""The measurement loop: arm → calibrated model → listeners → Zenoh, surviving every fault.

One thread does everything that touches the arm or the model, so a
calibration swap is atomic by construction: it happens between two readings,
in the loop itself. Signal handlers and Zenoh callbacks only set flags or read
what the loop counts.

The arm comes through a narrow seam: ``connect()`` returns an opened,
streaming object with ``next_event(timeout)``, ``close()``, ``info`` and
``stats`` (the driver's :class:`~idcmm.driver.arm.Arm`). A connection that
fails or breaks is closed and a new one opened (the daemon's reconnect
policy, :meth:`Service.run`); the Zenoh session, and everything declared on
it, stays.

Per reading the loop does the kinematics and hands the tip to its listeners
(:mod:`.listeners`: tip publisher, point detector, counters), which format
it once and ``put`` it once; everything else (watchdog, status, the
calibration file's mtime, stop and reload flags) runs at most ten times a
second, at "housekeeping".
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import Any, Protocol

from idcmm.calibration.check_history import (
    CalibrationHealth,
    calibration_health,
    history_beside,
    read_history,
)
from idcmm.calibration.fileio import FileFormatError
from idcmm.calibration.model import KinematicModel
from idcmm.daemon import __version__
from idcmm.daemon.calspec import SpecKind, is_arm, parse_spec
from idcmm.daemon.config import Settings
from idcmm.daemon.messages import CalibrationInfo, DeviceInfo, LastCheck, State, StatusMessage
from idcmm.daemon.service.connecting import open_unless_stopped
from idcmm.daemon.service.listeners import (
    Listener,
    PointPublisher,
    StreamCounters,
    TipPublisher,
    UncertainTipPublisher,
    WallClock,
)
from idcmm.daemon.service.points import tip_uncertainty_note
from idcmm.daemon.service.served import (
    ServedCalibration,
    calibration_from_arm,
    file_stamp,
    load_calibration,
)
from idcmm.driver.arm import ButtonEvent, JointReading
from idcmm.driver.errors import ArmError

log = logging.getLogger(__name__)

HOUSEKEEPING_S = 0.1
FILE_POLL_S = 1.0
EVENT_TIMEOUT_S = 0.2


class ArmStatsLike(Protocol):
    """The driver's counters the status reports (:class:`~idcmm.driver.arm.ArmStats`)."""

    @property
    def decode_errors(self) -> int: ...
    @property
    def implausible_by(self) -> Mapping[str, int]: ...


class ArmLike(Protocol):
    @property
    def info(self) -> Any: ...
    @property
    def stats(self) -> ArmStatsLike: ...

    def next_event(self, timeout: float | None) -> Any: ...

    def close(self) -> None: ...


Connector = Callable[[], ArmLike]


class Publisher(Protocol):
    """What the loop needs of :class:`~idcmm.daemon.service.publish.Channels`."""

    tip: Any
    point: Any
    status_provider: Callable[[], bytes] | None

    def publish_status(self, payload: bytes) -> None: ...

    def set_calibration(self, payload: bytes) -> None: ...


class Service:
    """The loop behind ``idcmmd run``; :meth:`run` returns after :meth:`request_stop`.

    Lifecycle (connect, stream, fault, back off, reconnect), the calibration in
    force (hot reload) and the status message live here; what happens to each
    reading lives in the listeners (:mod:`.listeners`).
    """

    def __init__(
        self,
        settings: Settings,
        connect: Connector,
        channels: Publisher,
        *,
        calibration: ServedCalibration | None,
        port_label: str,
        notifier: Any = None,
        listeners: Sequence[Listener] = (),
    ) -> None:
        if calibration is None and not is_arm(settings.calibration):
            raise ValueError("a calibration is required unless settings.calibration is 'arm'")
        self.settings = settings
        self._connect = connect
        self._channels = channels
        self._notifier = notifier
        self._port_label = port_label
        self._stop = threading.Event()
        self._reload = False
        self._t0 = time.monotonic()
        self._clock = WallClock()
        p = settings.points
        self._tips = self._tip_publisher(channels, settings)
        self._points = PointPublisher(
            channels.point.put,
            self._clock,
            window_s=p.window_s,
            still_mm=p.still_mm,
            min_samples=p.min_samples,
            model=lambda: self._cal.model if self._cal is not None else None,
        )
        self._counters = StreamCounters(self._t0)
        #: fed in this order: the tip goes out before anything else looks at it
        self.listeners: list[Listener] = [self._tips, self._points, self._counters, *listeners]
        self._cal: ServedCalibration | None = None
        self._cal_error: str | None = None
        self._cal_warning: str | None = None
        self._state = State.STARTING
        self._device: DeviceInfo | None = None
        self._homed = False
        self._arm: ArmLike | None = None
        self._closed = DriverCounts()  # the driver's counters of connections already closed
        self._connections = 0
        self._last_error: str | None = None
        self._status_due = self._watchdog_due = self._file_due = 0.0
        #: The interim checks beside the calibration file, re-read when their file changes.
        self._checks: list[dict[str, Any]] = []
        self._checks_stamp: tuple[int, int, int] | None = None
        channels.status_provider = self.status_bytes
        if calibration is not None:
            self._install(calibration, publish=False)

    def _model(self) -> KinematicModel | None:
        return self._cal.model if self._cal is not None else None

    def _tip_publisher(self, channels: Publisher, settings: Settings) -> TipPublisher:
        """Tips with ``u_mm`` (recomputed ``tip_uncertainty_hz`` times a second) or without."""
        if settings.tip_uncertainty_hz > 0:
            return UncertainTipPublisher(
                channels.tip.put,
                self._clock,
                uncertainty_hz=settings.tip_uncertainty_hz,
                model=self._model,
                rate_hz=settings.tip_rate_hz,
                on_first=self._ready,
            )
        return TipPublisher(
            channels.tip.put, self._clock, rate_hz=settings.tip_rate_hz, on_first=self._ready
        )

    # --------------------------------------------------------------- control
    def add_listener(self, listener: Listener) -> None:
        """Feed ``listener`` too, after the others (from the next connection on, if one
        is streaming: the stream takes its listeners when it starts)."""
        self.listeners.append(listener)

    def request_stop(self) -> None:
        """Safe from a signal handler or another thread."""
        self._stop.set()

    def request_reload(self) -> None:
        """Reload the calibration file at the next housekeeping (SIGHUP)."""
        self._reload = True

    @property
    def calibration(self) -> ServedCalibration | None:
        return self._cal

    # ------------------------------------------------------------------ loop
    def run(self) -> None:
        """Connect, stream, and after any device fault reconnect (the daemon's one policy).

        A connection that streamed and broke is reopened at once: a power-cycled
        or replugged arm answers the first sign-on. Attempts that fail back off
        from ``backoff_min_s``, doubling up to ``backoff_max_s``, until one streams.
        """
        r = self.settings.reconnect
        backoff = Backoff(r.backoff_min_s, r.backoff_max_s)
        self._publish_status()
        while not self._stop.is_set():
            if self._state is State.STARTING:
                self._set_state(State.SIGNING_ON)
            try:
                opened = open_unless_stopped(self._connect, self._stop)
            except (ArmError, OSError) as exc:
                self._fault(exc)
                self._wait(backoff.next())
                continue
            if opened is None:  # a stop came during the sign-on
                break
            arm = self._arm = opened
            packets = self._counters.packets
            try:
                self._on_connected(arm)
                self._stream(arm)
            except (ArmError, OSError, FileFormatError) as exc:  # the last: an arm without DH0.5
                self._fault(exc)
            finally:
                self._arm = None
                self._closed.add(arm.stats)
                try:
                    arm.close()
                except (ArmError, OSError) as exc:
                    log.debug("closing the arm after a fault: %s", exc)
            if self._counters.packets > packets:  # it streamed: retry at once
                backoff.reset()
            if not self._stop.is_set():
                self._wait(backoff.next())
        self._set_state(State.STOPPING)
        self._tell_listeners(lambda listener: listener.on_stop())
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
        self._device = DeviceInfo(
            product_id=info.product_id,
            product_name=info.product_name,
            model_name=info.model_name,
            serial=info.serial,
            version=info.version,
            counts_per_rev=list(info.counts_per_rev),
        )
        self._homed = self.settings.home_on_connect
        if is_arm(self.settings.calibration):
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
        self._set_state(State.CONNECTED)

    def _stream(self, arm: ArmLike) -> None:
        """Feed the listeners until a fault raises or a stop is asked.

        Per reading: the kinematics and the listeners' ``on_tip`` (one format and
        one ``put`` among them); the rest runs at most every ``HOUSEKEEPING_S``.
        """
        next_event = arm.next_event
        tip_and_stylus = self._cal.model.tip_and_stylus_one  # type: ignore[union-attr]
        on_tip = tuple(listener.on_tip for listener in self.listeners)
        on_button = tuple(listener.on_button for listener in self.listeners)
        due = 0.0
        while True:
            ev = next_event(EVENT_TIMEOUT_S)
            if type(ev) is JointReading:
                tip, axis = tip_and_stylus(ev.joint_deg)
                for f in on_tip:
                    f(ev, tip, axis)
                if ev.t < due:
                    continue
            elif type(ev) is ButtonEvent:
                for g in on_button:
                    g(ev)
                continue
            now = time.monotonic()
            due = now + HOUSEKEEPING_S
            if self._stop.is_set():
                return
            if self._housekeeping(now):
                tip_and_stylus = self._cal.model.tip_and_stylus_one  # type: ignore[union-attr]

    def _ready(self) -> None:
        """The first tip of the process is out: tell systemd (Type=notify) and the log."""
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
            self._read_checks()
        self._clock.resync()
        if now >= self._status_due:
            self._publish_status(now)
        return changed

    def _file_changed(self) -> bool:
        cal = self._cal
        if cal is None or cal.path is None:
            return False
        return file_stamp(cal.path) != cal.stamp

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
            self._cal = replace(cal, stamp=file_stamp(cal.path))
            log.error("calibration refused, keeping %s in force: %s", cal.digest, exc)
            self._publish_status()
            return False
        self._install(new)
        log.info("calibration %s from %s in force", new.digest, new.source)
        return True

    def _read_checks(self, *, force: bool = False) -> None:
        """The history of ``idcmmd check`` beside the calibration file, when it changed."""
        cal = self._cal
        if cal is None or cal.path is None:
            self._checks, self._checks_stamp = [], None
            return
        path = history_beside(cal.path)
        stamp = file_stamp(path)
        if force or stamp != self._checks_stamp:
            self._checks, self._checks_stamp = read_history(path), stamp

    def _health(self, cal: ServedCalibration) -> CalibrationHealth | None:
        if cal.path is None or cal.stamp is None:
            return None
        return calibration_health(
            self._checks,
            digest=cal.digest,
            calibrated=datetime.fromtimestamp(cal.stamp[0] / 1e9, UTC),
            now=datetime.now(UTC),
            period_days=self.settings.check_period_days,
        )

    def _install(self, cal: ServedCalibration, *, publish: bool = True) -> None:
        """Put ``cal`` in force: listeners, the calibration queryable, the status."""
        self._cal = cal
        self._cal_error = None
        self._read_checks(force=True)
        digest = cal.digest
        for listener in self.listeners:
            listener.on_calibration(digest)
        self._channels.set_calibration(cal.document)
        self._check_identity()
        if publish:
            self._publish_status()

    def _check_identity(self) -> None:
        cal, dev = self._cal, self._device
        self._cal_warning = None
        if (
            cal is None
            or dev is None
            or not cal.model.arm
            or parse_spec(cal.source).kind is SpecKind.PRESET
        ):
            return  # a shipped preset belongs to no particular arm
        want = cal.model.arm.get("serial")
        if want and dev.serial and want != dev.serial:
            self._cal_warning = (
                f"the calibration is for serial {want}, the connected arm is {dev.serial}"
            )
            log.warning("%s", self._cal_warning)

    # ----------------------------------------------------------------- faults
    def _fault(self, exc: BaseException) -> None:
        text = f"{type(exc).__name__}: {exc}"
        if text != self._last_error or self._state is not State.DISCONNECTED:
            log.warning("arm on %s: %s", self._port_label, text)
        self._last_error = text
        self._set_state(State.DISCONNECTED)
        self._tell_listeners(lambda listener: listener.on_error(exc))

    def _tell_listeners(self, tell: Callable[[Listener], None]) -> None:
        """A fault or the stop, to every listener; one that raises is logged, not fatal (the
        loop outlives its consumers, as it outlives the arm)."""
        for listener in self.listeners:
            try:
                tell(listener)
            except Exception:
                log.exception("listener %s failed", type(listener).__name__)

    # ----------------------------------------------------------------- status
    def _set_state(self, state: State) -> None:
        if state is not self._state:
            self._state = state
            if self._notifier is not None:
                self._notifier.status(state.value)
            self._publish_status()

    def status_message(self, now: float | None = None) -> StatusMessage:
        """The status as its model; reads only, so Zenoh's thread may call it."""
        now = time.monotonic() if now is None else now
        cal, arm = self._cal, self._arm
        connected = self._state is State.CONNECTED
        counts = self._closed.plus(arm.stats if arm is not None else None)
        return StatusMessage(
            arm=self.settings.arm,
            state=self._state,
            port=self._port_label,
            device=self._device if connected else None,
            homed=self._homed,
            home_reference="home_pos" if self._homed else "power-on",
            packet_rate_hz=round(self._counters.rate_hz, 2) if connected else 0.0,
            packets=self._counters.packets,
            decode_errors=counts.decode_errors,
            implausible=sum(counts.implausible_by.values()),
            implausible_by=counts.implausible_by,
            reconnects=max(0, self._connections - 1),
            points=self._points.sent,
            points_rejected=self._points.rejected,
            uptime_s=round(now - self._t0, 3),
            last_error=self._last_error,
            calibration=None if cal is None else self._calibration_info(cal),
            version=__version__,
            t_ns=time.time_ns(),
        )

    def _calibration_info(self, cal: ServedCalibration) -> CalibrationInfo:
        health = self._health(cal)
        last = None
        if health is not None and health.last_check_time is not None:
            last = LastCheck(
                time=health.last_check_time,
                verdict=health.last_check_verdict or "",
                worst=health.last_check_worst,
            )
        return CalibrationInfo(
            digest=cal.digest,
            source=cal.source,
            loaded_t_ns=cal.loaded_t_ns,
            error=self._cal_error,
            warning=self._cal_warning,
            age_days=None
            if health is None or health.age_days is None
            else round(health.age_days, 3),
            last_check=last,
            recalibrate=None if health is None else health.recalibrate,
            tip_uncertainty=tip_uncertainty_note(self.settings.tip_uncertainty_hz, cal.model),
        )

    def status(self, now: float | None = None) -> dict[str, Any]:
        """The status message as JSON-ready data."""
        return self.status_message(now).model_dump(mode="json")

    def status_bytes(self) -> bytes:
        return self.status_message().model_dump_json().encode()

    def _publish_status(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self._counters.update_rate(now)
        self._status_due = now + self.settings.status_interval_s
        self._channels.publish_status(self.status_message(now).model_dump_json().encode())


class Backoff:
    """Delays between reconnection attempts: ``lo``, doubling up to ``hi``; 0 after a reset."""

    def __init__(self, lo: float, hi: float) -> None:
        self.lo, self.hi = lo, hi
        self._next: float = lo

    def reset(self) -> None:
        """The last connection streamed: try again at once."""
        self._next = 0.0

    def next(self) -> float:
        delay = self._next
        self._next = min(max(2.0 * delay, self.lo), self.hi)
        return delay


@dataclass
class DriverCounts:
    """The driver's error counters summed over connections (each ``Arm`` starts at zero)."""

    decode_errors: int = 0
    implausible_by: dict[str, int] = field(default_factory=dict)

    def add(self, stats: ArmStatsLike) -> None:
        self.decode_errors += stats.decode_errors
        for reason, n in dict(stats.implausible_by).items():
            self.implausible_by[reason] = self.implausible_by.get(reason, 0) + n

    def plus(self, stats: ArmStatsLike | None) -> DriverCounts:
        """These counts and the open connection's (a copy: Zenoh's thread reads status)."""
        total = DriverCounts(self.decode_errors, dict(self.implausible_by))
        if stats is not None:
            total.add(stats)
        return total


def arm_connector(settings: Settings, url: str) -> Connector:
    """Open ``url`` with the driver, sign on, optionally home, and start REPORT_MOTION."""
    from idcmm.driver.arm import Arm

    s = settings.stream
    # a slow fixed-rate stream (delay_ms) is not silence: allow three of its periods
    silence_s = max(settings.reconnect.silence_s, 3 * s.delay_ms / 1000)

    def connect() -> ArmLike:
        arm = Arm(
            url,
            baudrate=settings.baudrate,
            timeout=silence_s,
            plausibility=s.plausibility,
            max_joint_speed_dps=s.max_joint_speed_dps,
        )
        try:
            arm.open()
            if settings.home_on_connect:
                arm.home()
            arm.start_stream(s.driver_stream())
        except BaseException:
            arm.close()
            raise
        return arm

    return connect
