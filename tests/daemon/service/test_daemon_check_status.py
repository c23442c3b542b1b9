"""The daemon's status tells the calibration's age, its last check and when to recalibrate."""

from __future__ import annotations

import json
import os
import time
from datetime import UTC, datetime
from pathlib import Path

from daemon_helpers import copy_calibration, endpoint, free_port, session

from idcmm.daemon.config import Settings
from idcmm.daemon.service.loop import Service, load_calibration
from idcmm.daemon.service.publish import Channels


def record(digest: str, verdict: str) -> str:
    worst = {"what": "joint 2's zero", "value_deg": 0.02, "U_deg": 0.007}
    doc = {
        "format": "idcmm-check/1",
        "time": datetime.now(UTC).isoformat(),
        "verdict": verdict,
        "calibration": {"digest": digest, "source": "x"},
        "worst": worst,
    }
    return json.dumps(doc) + "\n"


def test_status_carries_age_last_check_and_recalibrate(tmp_path: Path):
    cal_path = copy_calibration(tmp_path)
    day = 86400
    old = time.time() - 40 * day
    os.utime(cal_path, (old, old))  # written 40 days ago
    cal = load_calibration(str(cal_path))
    settings = Settings.model_validate({"arm": "chk", "check_period_days": 30})
    with session(listen=[endpoint(free_port())]) as s:
        channels = Channels(s, "chk")
        try:
            service = Service(settings, None, channels, calibration=cal, port_label="none")  # type: ignore[arg-type]
            info = service.status_message().calibration
            assert info is not None and 39.9 < (info.age_days or 0) < 40.1
            assert info.last_check is None
            assert info.recalibrate == "no check passed within 30 days (run idcmmd check)"
            history = cal_path.with_name("checks.jsonl")
            history.write_text(record(cal.digest, "consistent"))
            service._housekeeping(time.monotonic() + 2)  # the once-a-second file poll
            info = service.status_message().calibration
            assert info is not None and info.recalibrate is None
            assert info.last_check is not None and info.last_check.verdict == "consistent"
            with history.open("a") as f:
                f.write(record(cal.digest, "drifted"))
            service._housekeeping(time.monotonic() + 4)
            info = service.status_message().calibration
            assert info is not None and info.last_check is not None
            assert info.last_check.worst == "joint 2's zero +0.0200° (U 0.0070°)"
            assert info.recalibrate is not None and "found the arm drifted" in info.recalibrate
        finally:
            channels.close()
