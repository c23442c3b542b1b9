"""Nothing lost: writers killed with SIGKILL at random moments.

A child process rewrites a calibration file (atomically) and appends session
records (fsync per record) as fast as it can; the test kills it at random
moments, again and again, resuming the session each time. After every kill
the calibration file must be one complete version the child wrote, and the
session must read back with every record in order and at most its last line
torn (reported, skipped), which the next resume cuts off.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time

from idcmm.calibration.files import read_calibration
from idcmm.calibration.session import SessionWriter, read_session

CHILD = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from idcmm.calibration.files import write_calibration
    from idcmm.calibration.presets import load_preset
    from idcmm.calibration.session import SessionWriter
    cal, sess, start = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    base = load_preset("paper-true")
    w = SessionWriter.resume(sess)
    i = start
    print("ready", flush=True)
    while True:
        write_calibration(base.replace(provenance={"version": i}), cal)
        w.insertion(location=i, hole=0, joint_deg=[i, 1, 2, 3, 4],
                    joint_std_deg=[0.001] * 5, samples=40)
        i += 1
    """
)


def test_kill_at_random_moments_leaves_whole_files(tmp_path):
    cal, sess = tmp_path / "cal.json", tmp_path / "s.jsonl"
    SessionWriter.create(sess, hole_distance_mm=40.05, bounds_mm=(39.8, 40.2)).close()
    rng = random.Random(1234)
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    next_record, torn_seen, kills = 0, 0, 25
    for _ in range(kills):
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(cal), str(sess), str(next_record)],
            stdout=subprocess.PIPE,
            env=env,
        )
        assert child.stdout is not None and child.stdout.readline() == b"ready\n"
        time.sleep(rng.uniform(0.0, 0.08))
        child.send_signal(signal.SIGKILL)
        child.wait()

        if cal.exists():
            version = read_calibration(cal).provenance["version"]
            assert 0 <= version < next_record + 10_000
        session = read_session(sess)
        locations = sorted(loc for loc, _ in session.insertions)
        assert locations == list(range(len(locations)))
        assert len(session.warnings) <= 1
        torn_seen += len(session.warnings)
        assert len(locations) >= next_record  # nothing already on disk was lost
        next_record = len(locations)
        leftovers = [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
        assert len(leftovers) <= 1  # at most the one temporary file being written
    assert next_record > kills  # the child really wrote between kills
    # A resume cuts off a torn tail; the file then reads clean.
    SessionWriter.resume(sess).close()
    assert read_session(sess).warnings == []
