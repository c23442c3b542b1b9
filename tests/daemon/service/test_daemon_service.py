"""The service core over real Zenoh sessions, fed real JointReading objects through its seam.

The arm seam (``connect() -> object with next_event/close/info/stats``) takes a
scripted arm here, so each test decides exactly which readings, presses and
faults arrive; the emulator-backed tests in test_daemon_run.py cover the same
paths through the real driver and a pseudo-terminal.
"""

from __future__ import annotations

import itertools
import json
import os
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from daemon_helpers import copy_calibration, endpoint, free_port, session, wait_for

from idcmm.calibration.files import write_calibration
from idcmm.calibration.presets import load_preset
from idcmm.calibration.simulation.demo_arm import DemoArm
from idcmm.daemon.config import Settings
from idcmm.daemon.messages import PointMessage, StatusMessage, TipMessage
from idcmm.daemon.service.listeners import Listener
from idcmm.daemon.service.loop import Service, load_calibration
from idcmm.daemon.service.publish import Channels
from idcmm.driver.arm import ArmInfo, ArmStats, ButtonEvent, JointReading
from idcmm.driver.errors import ArmConnectionError, ArmResetError

#: A name of its own: another test run on this shared machine may publish arm0.
ARM = f"svc{os.getpid()}"

INFO = ArmInfo(
    product_id="MSCR",
    product_name="MicroScribe3D",
    model_name="3DX",
    serial="12345",
    comment="emulated",
    param_format="DH0.5",
    version="HCI 2.0",
    counts_per_rev=(16384, 16384, 8192, 4096, 4096),
    supported_buttons=2,
    dh05=None,
)


class ScriptedArm:
    """Plays a list of events (JointReading, ButtonEvent, or an exception to raise).

    Paced at about 1 kHz, a little faster than the real line (~720 packets/s):
    the tip publisher drops rather than blocks when Zenoh's queue is full, and
    an unpaced burst on a busy machine could fill it.
    """

    def __init__(self, events: Iterable[object], info: ArmInfo = INFO) -> None:
        self._events: Iterator[object] = iter(events)
        self.info = info
        self.stats = ArmStats()
        self.closed = False

    def next_event(self, timeout: float | None) -> object:
        try:
            ev = next(self._events)
        except StopIteration:
            time.sleep(min(timeout or 0.05, 0.05))
            return None
        if isinstance(ev, BaseException):
            raise ev
        time.sleep(0.001)
        return ev

    def close(self) -> None:
        self.closed = True


class Script:
    """The connector: each call takes the next step (an exception or an event list)."""

    def __init__(self, *steps: object, info: ArmInfo = INFO) -> None:
        self.steps = list(steps)
        self.info = info
        self.calls = 0
        self.arms: list[ScriptedArm] = []

    def __call__(self) -> ScriptedArm:
        self.calls += 1
        step = self.steps.pop(0) if self.steps else []
        if isinstance(step, BaseException):
            raise step
        arm = ScriptedArm(step, self.info)  # type: ignore[arg-type]
        self.arms.append(arm)
        return arm


def readings(thetas: Iterable[tuple[float, ...]], t0: float = 0.0, rate: float = 100.0):
    return [
        JointReading(i + 1, t0 + i / rate, i % 16384, (0,) * 6, tuple(th), 0)  # type: ignore[arg-type]
        for i, th in enumerate(thetas)
    ]


class Bus:
    """A daemon-side session (listening) and a viewer session connected to it."""

    def __init__(self) -> None:
        self.port = free_port()
        self._stack: list = []

    def __enter__(self) -> Bus:
        self._daemon_cm = session(listen=[endpoint(self.port)])
        self.daemon = self._daemon_cm.__enter__()
        self._viewer_cm = session(connect=[endpoint(self.port)])
        self.viewer = self._viewer_cm.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self._viewer_cm.__exit__(None, None, None)
        self._daemon_cm.__exit__(None, None, None)


class Running:
    """A Service on a thread, with a viewer that records tips, points and statuses."""

    def __init__(
        self, bus: Bus, script: Script, settings: Settings, calibration=None, listeners=()
    ) -> None:
        self.bus = bus
        self.tips: list[dict] = []
        self.points: list[dict] = []
        self.statuses: list[dict] = []
        v = bus.viewer
        self._subs = [
            v.declare_subscriber(f"idcmm/{ARM}/tip", lambda s: self.tips.append(_json(s))),
            v.declare_subscriber(f"idcmm/{ARM}/point", lambda s: self.points.append(_json(s))),
            v.declare_subscriber(f"idcmm/{ARM}/status", lambda s: self.statuses.append(_json(s))),
        ]
        self.channels = Channels(bus.daemon, ARM)
        wait_for(lambda: self.channels.tip.matching_status, what="the viewer's subscriber")
        wait_for(lambda: self.channels.status.matching_status, what="the status subscriber")
        self.service = Service(
            settings,
            script,
            self.channels,
            calibration=calibration,
            port_label="scripted",
            listeners=listeners,
        )
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.service.run()
        except BaseException as exc:  # surfaced by stop()
            self.error = exc

    def stop(self) -> None:
        self.service.request_stop()
        self.thread.join(5)
        assert not self.thread.is_alive(), "the service did not stop within 5 s"
        if self.error is None:  # its last word, before the viewer stops listening
            wait_for(
                lambda: self.statuses and self.statuses[-1]["state"] == "stopping",
                what="status stopping",
            )
        self.channels.close()
        for s in self._subs:
            s.undeclare()
        if self.error:
            raise self.error

    def get(self, leaf: str) -> bytes:
        replies = list(self.bus.viewer.get(f"idcmm/{ARM}/{leaf}", timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None, replies
        assert replies[0].ok.encoding == zenoh.Encoding.APPLICATION_JSON
        return replies[0].ok.payload.to_bytes()


def _json(sample: zenoh.Sample) -> dict:
    assert sample.encoding == zenoh.Encoding.APPLICATION_JSON
    return json.loads(sample.payload.to_bytes())


@pytest.fixture
def calib_file(tmp_path: Path) -> Path:
    return copy_calibration(tmp_path)


@pytest.fixture
def bus():
    with Bus() as b:
        yield b


def _settings(**kw) -> Settings:
    base = {
        "arm": ARM,
        "reconnect": {"backoff_min_s": 0.05, "backoff_max_s": 0.2},
        "status_interval_s": 0.2,
    }
    base.update(kw)
    return Settings.model_validate(base)


def test_tips_are_the_calibrated_model_of_every_reading(bus: Bus):
    rng = np.random.default_rng(5)
    thetas = rng.uniform(0.0, 360.0, size=(200, 5))
    cal = load_calibration("preset:paper-true")
    run = Running(bus, Script(readings(map(tuple, thetas))), _settings(), cal)
    try:
        wait_for(lambda: run.service.status()["packets"] == 200, what="200 readings")
        wait_for(lambda: len(run.tips) == 200, 2.0, what="200 tips")
    except AssertionError:
        # tips are DROP (never block the reading loop): on a starved machine Zenoh may
        # drop a few; what arrives must still be right, and nearly everything must arrive
        got = {t["seq"] for t in run.tips}
        assert len(got) >= 190, f"missing seqs {sorted(set(range(1, 201)) - got)}"
    finally:
        run.stop()
    tips = [TipMessage.model_validate(t) for t in run.tips]
    seq = np.array([t.seq for t in tips])
    assert np.all(np.diff(seq) > 0) and seq[0] >= 1 and seq[-1] <= 200
    # the batch (numpy) path of the model, independent of the daemon's per-reading fast path
    want_tip, want_axis = load_preset("paper-true").tip_and_axis(thetas[seq - 1])
    np.testing.assert_allclose([t.tip_mm for t in tips], want_tip, atol=6e-5)
    np.testing.assert_allclose([t.axis for t in tips], want_axis, atol=6e-8)
    np.testing.assert_allclose([t.joint_deg for t in tips], thetas[seq - 1], atol=6e-6)
    assert {t.calibration for t in tips} == {cal.digest}
    assert all(t.t_device == (t.seq - 1) % 16384 for t in tips)


def test_published_axis_points_from_handle_to_tip_on_a_3dx(bus: Bus):
    # A 3DX's EEPROM holds the tip at hz = -134 mm: its frame z points from the tip to
    # the handle. The published axis must still point towards the tip (the handle end of
    # the stylus is the last joint's origin, computed here with the tip moved there).
    import dataclasses

    from idcmm.daemon.service.loop import calibration_from_arm
    from idcmm.driver.params import DAN_3DX_BLOCK

    cal = calibration_from_arm(dataclasses.replace(INFO, dh05=DAN_3DX_BLOCK))
    assert cal.model.tip_mm[2] < -100.0
    thetas = np.random.default_rng(8).uniform(-60.0, 60.0, size=(50, 5))
    run = Running(bus, Script(readings(map(tuple, thetas))), _settings(), cal)
    try:
        wait_for(lambda: len(run.tips) >= 40, what="40 tips")
    finally:
        run.stop()
    tips = [TipMessage.model_validate(t) for t in run.tips]
    q = thetas[np.array([t.seq for t in tips]) - 1]
    tip, _ = cal.model.tip_and_axis(q)
    handle, _ = cal.model.replace(tip_mm=(0.0, 0.0, 0.0)).tip_and_axis(q)
    along = (tip - handle) / np.linalg.norm(tip - handle, axis=1, keepdims=True)
    np.testing.assert_allclose([t.axis for t in tips], along, atol=1e-6)


def test_decimation_to_tip_rate(bus: Bus):
    thetas = [(10.0, 20.0, 30.0, 40.0, 50.0)] * 300  # 3 s at 100 Hz
    cal = load_calibration("preset:paper-true")
    run = Running(bus, Script(readings(thetas, t0=1000.0)), _settings(tip_rate_hz=10), cal)
    try:
        wait_for(lambda: run.service.status()["packets"] == 300, what="all readings")
        time.sleep(0.2)
    finally:
        run.stop()
    assert 29 <= len(run.tips) <= 31, len(run.tips)
    seqs = [t["seq"] for t in run.tips]
    assert min(b - a for a, b in itertools.pairwise(seqs)) >= 9  # never two within 0.1 s


def test_pedal_press_gives_the_still_tip(bus: Bus):
    true = load_preset("paper-true")
    arm = DemoArm(true, seed=3)
    quiet = DemoArm(true, seed=3, noise_deg=0.0)
    events: list[object] = []
    buttons = 0
    for i in range(int(6.2 * 200)):  # one full cycle at 200 Hz: 4 s moving, then the pause
        t = i / 200
        theta, b = arm.sample(t)
        if b != buttons:
            for bit in (0, 1):
                if (b ^ buttons) >> bit & 1:
                    events.append(ButtonEvent(i + 1, t, bit, bool(b >> bit & 1), b))
            buttons = b
        events.append(JointReading(i + 1, t, None, (0,) * 6, tuple(theta), b))  # type: ignore[arg-type]
    cal = load_calibration("preset:paper-true")
    run = Running(bus, Script(events), _settings(), cal)
    try:
        wait_for(lambda: run.points, what="a point")
    finally:
        run.stop()
    (p,) = [PointMessage.model_validate(x) for x in run.points]
    t_press = arm.move_s + arm.press_at_s
    want, want_axis = true.tip_and_axis(quiet.sample(t_press)[0])
    assert p.pedal == "right" and p.button == 0 and p.seq == 1
    assert p.n >= 90  # ±0.25 s at 200 Hz, all still
    np.testing.assert_allclose(p.tip_mm, want[0], atol=0.02)
    np.testing.assert_allclose(p.axis, want_axis[0], atol=1e-4)
    assert all(0 < s < 0.05 for s in p.std_mm)
    assert p.calibration == cal.digest


def test_status_and_calibration_queryables_and_liveliness(bus: Bus, calib_file: Path):
    alive: list[tuple[str, str]] = []
    token_sub = bus.viewer.liveliness().declare_subscriber(
        "idcmm/*/alive", lambda s: alive.append((str(s.key_expr), str(s.kind)))
    )
    cal = load_calibration(str(calib_file))
    thetas = [(10.0, 20.0, 30.0, 40.0, 50.0)] * 50
    run = Running(bus, Script(readings(thetas)), _settings(), cal)
    try:
        wait_for(lambda: alive, what="the liveliness token")
        # the reading loop counts packets at housekeeping, ten times a second
        status = wait_for(
            lambda: (m := StatusMessage.model_validate_json(run.get("status"))).packets == 50 and m,
            timeout=30.0,
            what="the status to count 50 packets",
        )
        # the tip publisher drops rather than blocks when Zenoh's queue is full (a
        # starved machine): some tips are promised, not all 50
        wait_for(lambda: run.tips, what="tips")
        assert 0 < len(run.tips) <= 50
        assert status.state == "connected" and status.arm == ARM
        assert status.device is not None and status.device.serial == "12345"
        assert status.calibration is not None and status.calibration.digest == cal.digest
        assert status.calibration.source == str(calib_file)
        assert run.get("calibration") == calib_file.read_bytes()
        replies = list(bus.viewer.liveliness().get(f"idcmm/{ARM}/alive", timeout=2.0))
        assert [str(r.ok.key_expr) for r in replies] == [f"idcmm/{ARM}/alive"]
    finally:
        run.stop()
    wait_for(lambda: len(alive) == 2, what="the token to disappear")
    assert alive == [
        (f"idcmm/{ARM}/alive", "SampleKind.PUT"),
        (f"idcmm/{ARM}/alive", "SampleKind.DELETE"),
    ]
    token_sub.undeclare()


def _endless(theta=(10.0, 20.0, 30.0, 40.0, 50.0), rate=200.0):
    """Readings forever, paced like a real line (so the test sees a live stream)."""
    i = 0
    t0 = time.monotonic()
    while True:
        i += 1
        time.sleep(1 / rate)
        yield JointReading(i, t0 + i / rate, None, (0,) * 6, theta, 0)  # type: ignore[arg-type]


def test_hot_reload_good_then_bad(bus: Bus, calib_file: Path):
    true, nominal = load_preset("paper-true"), load_preset("paper-nominal")
    cal = load_calibration(str(calib_file))
    run = Running(bus, Script(_endless()), _settings(), cal)
    try:
        wait_for(lambda: len(run.tips) > 20, what="tips")
        write_calibration(nominal, calib_file)  # atomic replace: the watcher sees a new file
        wait_for(lambda: run.tips[-1]["calibration"] == nominal.digest(), what="the reload")
        digests = [t["calibration"] for t in run.tips]
        switch = digests.index(nominal.digest())
        assert set(digests[:switch]) == {true.digest()}  # one switch, between two readings
        assert set(digests[switch:]) == {nominal.digest()}
        want, _ = nominal.tip_and_axis((10.0, 20.0, 30.0, 40.0, 50.0))
        np.testing.assert_allclose(run.tips[-1]["tip_mm"], want[0], atol=6e-5)
        assert json.loads(run.get("calibration")) == json.loads(calib_file.read_text())

        calib_file.write_text('{"format": "idcmm-calibration/1", "tip_mm": [0, 0]}')
        wait_for(
            lambda: (run.statuses[-1].get("calibration") or {}).get("error"),
            what="the refusal in status",
        )
        err = run.statuses[-1]["calibration"]["error"]
        assert str(calib_file) in err and "tip_mm" in err
        n = len(run.tips)
        wait_for(lambda: len(run.tips) > n + 20, what="tips after the refusal")
        assert {t["calibration"] for t in run.tips[n:]} == {nominal.digest()}

        write_calibration(true, calib_file)  # fixing the file clears the error
        wait_for(lambda: run.tips[-1]["calibration"] == true.digest(), what="the second reload")
        wait_for(lambda: run.statuses[-1]["calibration"]["error"] is None, what="error cleared")
    finally:
        run.stop()


def test_sighup_style_reload_without_watching(bus: Bus, calib_file: Path):
    nominal = load_preset("paper-nominal")
    cal = load_calibration(str(calib_file))
    run = Running(bus, Script(_endless()), _settings(watch_calibration=False), cal)
    try:
        wait_for(lambda: len(run.tips) > 10, what="tips")
        write_calibration(nominal, calib_file)
        time.sleep(1.5)  # longer than the file poll: not watching, nothing changes
        assert run.tips[-1]["calibration"] == cal.digest
        run.service.request_reload()
        wait_for(lambda: run.tips[-1]["calibration"] == nominal.digest(), what="the reload")
    finally:
        run.stop()


def test_faults_report_disconnected_and_resume(bus: Bus):
    first = readings([(10.0, 20.0, 30.0, 40.0, 50.0)] * 30)
    script = Script(
        [*first, ArmConnectionError("/dev/ttyUSB0 vanished")],
        ArmConnectionError("cannot open /dev/ttyUSB0"),
        ArmResetError("the arm is in sign-on state"),
        readings([(11.0, 20.0, 30.0, 40.0, 50.0)] * 40),
    )
    cal = load_calibration("preset:paper-true")
    run = Running(bus, script, _settings(), cal)
    try:
        wait_for(lambda: len(run.tips) == 70, what="tips after reconnecting")
        wait_for(lambda: run.statuses[-1]["reconnects"] == 1, what="reconnect count")
    finally:
        run.stop()
    states = [s["state"] for s in run.statuses]
    i = states.index("disconnected")
    assert "connected" in states[:i] and "connected" in states[i:]
    down = run.statuses[i]
    assert "vanished" in down["last_error"] and down["device"] is None
    assert script.calls == 4 and all(a.closed for a in script.arms)
    assert [t["joint_deg"][0] for t in run.tips] == [10.0] * 30 + [11.0] * 40


def test_calibration_from_the_arm_needs_its_block(bus: Bus):
    run = Running(bus, Script(readings([(1.0,) * 5] * 5)), _settings(calibration="arm"), None)
    try:
        wait_for(
            lambda: any(s["state"] == "disconnected" for s in run.statuses),
            what="the refusal",
        )
    finally:
        run.stop()
    assert not run.tips
    assert any("DH0.5" in (s["last_error"] or "") for s in run.statuses)


def test_calibration_from_the_arm_eeprom(bus: Bus):
    """``calibration = "arm"``: the block holds Table 1, so tips are the paper's nominal model."""
    from dataclasses import replace

    from idcmm.calibration.sdk import dh05_from_model
    from idcmm.driver.params import DH05Block

    nominal = load_preset("paper-nominal")
    alpha, a, d, beta = dh05_from_model(nominal)
    info = replace(INFO, dh05=DH05Block(tuple(alpha), tuple(a), tuple(d), beta))
    theta = (30.0, 60.0, 300.0, 45.0, 170.0)
    run = Running(bus, Script(readings([theta] * 20), info=info), _settings(calibration="arm"))
    try:
        wait_for(lambda: len(run.tips) == 20, what="tips")
    finally:
        run.stop()
    want, _ = nominal.tip_and_axis(theta)
    other, _ = load_preset("paper-true").tip_and_axis(theta)
    # DH0.5 holds lengths in mils (0.0254 mm): each of the chain's lengths may round by
    # 12.7 µm, so the EEPROM model is Table 1 to a few hundredths of a mm, far from Table 2
    # (7.8 mm away at this pose)
    got = np.array(run.tips[-1]["tip_mm"])
    assert np.linalg.norm(got - want[0]) < 0.1
    assert np.linalg.norm(got - other[0]) > 5.0
    assert run.statuses[-1]["calibration"]["source"] == "arm"


def test_backoff_doubles_from_min_to_max_and_is_zero_after_a_reset():
    from idcmm.daemon.service.loop import Backoff

    b = Backoff(0.1, 0.5)
    assert [b.next() for _ in range(5)] == [0.1, 0.2, 0.4, 0.5, 0.5]
    b.reset()  # a connection streamed: the next attempt is immediate, then the doubling again
    assert [b.next() for _ in range(3)] == [0.0, 0.1, 0.2]


class TimedScript(Script):
    """A Script that notes when each connection attempt was made."""

    def __init__(self, *steps: object) -> None:
        super().__init__(*steps)
        self.times: list[float] = []

    def __call__(self) -> ScriptedArm:
        self.times.append(time.monotonic())
        return super().__call__()


def test_a_connection_that_streamed_is_retried_at_once_and_failures_back_off(bus: Bus):
    # a backoff far longer than the scripted arm takes: the gaps show which policy ran
    backoff = {"backoff_min_s": 1.5, "backoff_max_s": 3.0}
    script = TimedScript(
        [*readings([(10.0, 20.0, 30.0, 40.0, 50.0)] * 5), ArmResetError("power-cycled")],
        ArmConnectionError("cannot open /dev/ttyUSB0"),
        readings([(11.0, 20.0, 30.0, 40.0, 50.0)] * 5),
    )
    cal = load_calibration("preset:paper-true")
    run = Running(bus, script, _settings(reconnect=backoff), cal)
    try:
        wait_for(lambda: len(run.tips) == 10, 15, what="tips after reconnecting")
    finally:
        run.stop()
    first, failed, third = script.times
    assert failed - first < 1.0  # streamed, then reset: straight back (no 1.5 s backoff)
    assert third - failed >= 1.5  # a failed attempt waits backoff_min_s


class CountingScript(Script):
    """A Script whose arms come with the driver's counters already set, one ArmStats each."""

    def __init__(self, *steps: object, stats: list[ArmStats]) -> None:
        super().__init__(*steps)
        self._stats = list(stats)

    def __call__(self) -> ScriptedArm:
        arm = super().__call__()
        arm.stats = self._stats.pop(0)
        return arm


def test_status_is_its_model_and_counts_the_driver_over_connections(bus: Bus):
    script = CountingScript(
        [*readings([(10.0, 20.0, 30.0, 40.0, 50.0)] * 20), ArmConnectionError("gone")],
        readings([(11.0, 20.0, 30.0, 40.0, 50.0)] * 20),
        stats=[
            ArmStats(decode_errors=3, implausible_by={"spike": 2}),
            ArmStats(decode_errors=1, implausible_by={"spike": 1, "framing": 4}),
        ],
    )
    cal = load_calibration("preset:paper-true")
    run = Running(bus, script, _settings(), cal)
    try:
        wait_for(lambda: run.service.status()["packets"] == 40, what="40 readings")
        status = run.service.status_message()
    finally:
        run.stop()
    assert isinstance(status, StatusMessage)
    assert status.state == "connected" and status.reconnects == 1 and status.packets == 40
    # the closed connection's counters and the open one's, summed
    assert status.decode_errors == 3 + 1
    assert status.implausible_by == {"spike": 3, "framing": 4} and status.implausible == 7
    # the published form is the model's own JSON: it validates, and the state is the wire string
    published = StatusMessage.model_validate(run.statuses[-1])
    assert run.statuses[-1]["state"] == "stopping" == published.state.value


def test_tips_carry_u_with_tip_uncertainty_hz_and_the_status_says_so(bus: Bus, tmp_path: Path):
    from idcmm.calibration.model import PARAMETER_NAMES
    from idcmm.calibration.solver.noise import NoiseModel
    from idcmm.calibration.uncertainty import CalibrationCovariance, point_uncertainty

    free = ("a2", "d3", "hx", "hy", "hz")
    held = {n: "held" for n in PARAMETER_NAMES if n not in free}
    noise = NoiseModel.from_counts((16384, 16384, 8192, 4096, 4096), repeatability_deg=(0.005,) * 5)
    cov = CalibrationCovariance(free, np.diag([1e-4, 4e-4, 1e-4, 1e-4, 2e-4]), held, noise)
    path = tmp_path / "cal.json"
    write_calibration(load_preset("paper-true").replace(covariance=cov), path)
    cal = load_calibration(str(path))
    q = (35.0, 50.0, 330.0, 30.0, 160.0)
    run = Running(bus, Script(readings([q] * 200)), _settings(tip_uncertainty_hz=20), cal)
    try:
        # the packet count, not the tips: the dropping tip publisher may drop some when starved
        wait_for(lambda: run.service.status()["packets"] == 200, what="all readings")
        wait_for(lambda: len(run.tips) >= 10, what="10 tips")
        status = run.service.status()
    finally:
        run.stop()
    want = point_uncertainty(cal.model, cov, [q]).u_mm[0]
    tips = [TipMessage.model_validate(t) for t in run.tips]
    assert all(t.u_mm is not None for t in tips)
    np.testing.assert_allclose([t.u_mm for t in tips], np.broadcast_to(want, (len(tips), 3)),
                               atol=1e-6)  # fmt: skip
    assert "u_mm on every tip, recomputed every 0.05 s" in status["calibration"]["tip_uncertainty"]


def test_by_default_tips_have_no_u_and_the_status_says_how(bus: Bus):
    cal = load_calibration("preset:paper-true")
    run = Running(bus, Script(readings([(10.0, 20.0, 30.0, 40.0, 50.0)] * 20)), _settings(), cal)
    try:
        wait_for(lambda: run.service.status()["packets"] == 20, what="all readings")
        wait_for(lambda: len(run.tips) >= 1, what="a tip")
        status = run.service.status()
    finally:
        run.stop()
    assert all("u_mm" not in t for t in run.tips)
    assert "no covariance" in status["calibration"]["tip_uncertainty"]
    StatusMessage.model_validate(status)


class Recorder(Listener):
    """A recording consumer: keeps what it was fed, flushes to a real file on stop."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows: list[float] = []
        self.errors: list[str] = []
        self.flushed = False

    def on_tip(self, reading, tip, axis) -> None:
        self.rows.append(reading.joint_deg[0])

    def on_error(self, exc: BaseException) -> None:
        self.errors.append(str(exc))

    def on_stop(self) -> None:
        self.path.write_text("".join(f"{v}\n" for v in self.rows))
        self.flushed = True


class Fragile(Listener):
    """A consumer whose fault and stop hooks fail: the loop must not fail with them."""

    def on_error(self, exc: BaseException) -> None:
        raise RuntimeError("the recorder's disk is gone")

    def on_stop(self) -> None:
        raise RuntimeError("cannot flush")


def test_given_and_added_listeners_hear_every_tip_each_fault_and_the_stop(bus: Bus, tmp_path):
    """Issue 20: listeners can be given (``Service(…, listeners=…)``) or added, with
    ``on_error`` on each device fault and ``on_stop`` where a recorder flushes."""
    given, added = Recorder(tmp_path / "given.txt"), Recorder(tmp_path / "added.txt")
    script = Script(
        [*readings([(10.0, 20.0, 30.0, 40.0, 50.0)] * 30), ArmConnectionError("cable pulled")],
        ArmConnectionError("cannot open /dev/ttyUSB0"),
        readings([(11.0, 20.0, 30.0, 40.0, 50.0)] * 40),
    )
    services: list[Service] = []

    def connect():  # the third connection adds a listener as it opens: from then on it hears
        if script.calls == 2:
            services[0].add_listener(added)
        return script()

    cal = load_calibration("preset:paper-true")
    run = Running(bus, connect, _settings(), cal, listeners=[given, Fragile()])
    services.append(run.service)
    try:
        wait_for(lambda: len(run.tips) == 70, what="tips after reconnecting")
    finally:
        run.stop()
    assert run.service.listeners[-3:] == [given, run.service.listeners[-2], added]
    assert given.rows == [t["joint_deg"][0] for t in run.tips] == [10.0] * 30 + [11.0] * 40
    assert added.rows == [11.0] * 40  # the reconnected stream took it
    assert given.errors == ["cable pulled", "cannot open /dev/ttyUSB0"] and added.errors == []
    for r in (given, added):
        assert r.flushed and r.path.read_text().splitlines() == [str(v) for v in r.rows]


def test_a_stop_during_a_sign_on_that_hangs_ends_the_loop_and_closes_the_late_arm(bus: Bus):
    """Issue 19 item 14: SIGTERM waited for a sign-on to an arm that does not answer (the
    driver tries for 3 s). The loop ends while the attempt still hangs; the arm that attempt
    opens afterwards is closed, not leaked."""
    release = threading.Event()
    opened: list[ScriptedArm] = []

    def connect() -> ScriptedArm:
        release.wait(30)  # a sign-on that gets no answer
        arm = ScriptedArm([])
        opened.append(arm)
        return arm

    run = Running(bus, connect, _settings(), load_calibration("preset:paper-true"))
    wait_for(lambda: run.statuses and run.statuses[-1]["state"] == "signing-on", what="sign-on")
    run.stop()  # returns only once the loop has ended (it joins the loop's thread)
    assert not release.is_set() and opened == []  # ended while the attempt hung
    release.set()
    wait_for(lambda: opened and opened[0].closed, what="the late arm closed")
