"""Record the emulator transcripts of ``protocol_fixtures/emulator/``.

Runs the real driver against the emulator on a pseudo-terminal and writes
every byte that crossed the line (the emulator's tap sees both directions),
with each chunk annotated by the codec. Run from the repository root::

    python protocol_fixtures/record.py

The files are committed; tests replay them, so re-recording is only needed
when the emulator or the driver changes what goes on the wire (and then the
new files are checked against the facts sheet again, see README.md).
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from pathlib import Path

from idcmm.driver import protocol as P
from idcmm.driver.arm import Arm
from idcmm.driver.emulator import Emulator, StaticSource
from idcmm.driver.protocol import (
    ConfigRequest,
    Event,
    ReportMotion,
    StandardPacket,
    StandardRequest,
    StringReply,
)
from idcmm.driver.transcript import DEVICE, HOST, Chunk, format_transcript

HERE = Path(__file__).resolve().parent / "emulator"


def _annotate(chunks: list[Chunk]) -> list[Chunk]:
    """Name what each chunk holds, by running both ends of the codec over it."""
    host, device = P.Connection(P.HOST), P.Connection(P.DEVICE)
    out = []
    for c in chunks:
        names = []
        if c.direction == HOST:  # the device parses the request; the host then sends it
            device.receive_data(c.data)
            while (ev := device.next_event()) is not P.NEED_DATA:
                names.append(_describe(ev))
                host.send(ev)
        else:  # the host parses the reply; the device then sends it
            host.receive_data(c.data)
            while (ev := host.next_event()) is not P.NEED_DATA:
                names.append(_describe(ev))
                if not isinstance(ev, P.ReplyError):
                    device.send(ev)
        out.append(Chunk(c.direction, c.data, ", ".join(names)))
    return out


_NAMES = {
    v: k
    for k, v in vars(P).items()
    if k.isupper() and k != "LAST_CONFIG" and isinstance(v, int) and v >= 0xC0
}


def _describe(ev: Event) -> str:
    if isinstance(ev, StandardPacket):
        return (
            f"packet 0x{ev.command:02X} buttons {ev.buttons} timer {ev.timer} "
            f"counts {list(ev.encoders)}"
        )
    if isinstance(ev, StringReply):
        return f"0x{ev.command:02X} {ev.text!r}"
    if isinstance(ev, ConfigRequest):
        return f"{_NAMES.get(ev.command, hex(ev.command))}"
    if isinstance(ev, StandardRequest):
        return f"standard request 0x{ev.command & 0x7F:02X}"
    if isinstance(ev, ReportMotion):
        return (
            f"REPORT_MOTION delay {ev.delay} command 0x{ev.command & 0x7F:02X} "
            f"buttons 0x{ev.button_mask:02X} encoder thresholds {list(ev.encoder_thresholds)}"
        )
    return type(ev).__name__


def record(name: str, header: str, script: Callable[[Arm], None]) -> Path:
    chunks: list[Chunk] = []
    lock = threading.Lock()

    def tap(direction: str, data: bytes) -> None:
        with lock:
            chunks.append(Chunk(HOST if direction == ">" else DEVICE, bytes(data)))

    emu = Emulator(StaticSource(), seed=0, tap=tap)
    path = emu.serve_pty()
    try:
        arm = Arm(path)
        arm.open()
        try:
            script(arm)
        finally:
            arm.close()
    finally:
        emu.stop()
    target = HERE / name
    target.write_text(format_transcript(_annotate(chunks), header), encoding="utf-8")
    return target


def sampling(arm: Arm) -> None:
    arm.home()
    for _ in range(3):
        arm.read()
    arm.insert_marker(7)


def streaming(arm: Arm) -> None:
    arm.start_stream(delay_ms=10)
    for _ in range(5):
        arm.next_event(1.0)
    arm.stop_stream()


def main() -> int:
    HERE.mkdir(exist_ok=True)
    common = (
        "Recorded from idcmm's emulator (StaticSource, seed 0) and driver by\n"
        "protocol_fixtures/record.py; the annotations come from the codec.\n"
    )
    scenarios = (
        ("sampling.txt", "Sign-on, info, HOME_POS, three 0x23 samples, a marker, END.", sampling),
        (
            "streaming.txt",
            "Sign-on, info, REPORT_MOTION (delay 10), cancel with 0x00, END.",
            streaming,
        ),
    )
    for name, header, script in scenarios:
        print(record(name, header + "\n" + common, script))
    return 0


if __name__ == "__main__":
    sys.exit(main())
