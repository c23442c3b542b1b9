"""The same session checks against a real arm: set IDCMM_PORT (e.g. /dev/ttyUSB0) to run them.

Read-only: sign-on, info, samples and a short stream; nothing is written to
the arm's EEPROM and HOME_POS is never sent. Without IDCMM_PORT the tests are
skipped (the emulator tests cover the same paths).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator

import pytest

from idcmm.driver.arm import Arm, JointReading

PORT = os.environ.get("IDCMM_PORT")
pytestmark = [
    pytest.mark.hardware,
    pytest.mark.skipif(not PORT, reason="no real arm: set IDCMM_PORT to its serial port"),
]


@pytest.fixture
def arm() -> Iterator[Arm]:
    assert PORT
    with Arm(PORT, baudrate=int(os.environ.get("IDCMM_BAUD", "115200"))) as a:
        yield a


def test_real_arm_identity(arm: Arm) -> None:
    info = arm.info
    assert info is not None and info.product_id == "MSCR"
    assert info.counts_per_rev[:5] and all(c > 0 for c in info.counts_per_rev[:5])
    assert info.param_format != "Format DH0.5" or info.dh05 is not None


def test_real_arm_samples_and_stream(arm: Arm) -> None:
    r = arm.read()
    assert all(0.0 <= a < 360.0 for a in r.joint_deg)
    arm.start_stream()
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < 1.0:
        n += isinstance(arm.next_event(1.0), JointReading)
    arm.stop_stream()
    assert n > 100
    assert arm.stats.decode_errors == 0
