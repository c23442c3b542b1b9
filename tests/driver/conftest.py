"""Fixtures of the driver tests: a controllable joint source, its journal, an emulator."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from driver_helpers import ControlledSource

from idcmm.driver.arm import Arm
from idcmm.driver.emulator import Emulator, PacketRecord
from idcmm.driver.transport import Transport


@pytest.fixture
def journal() -> list[PacketRecord]:
    """Every standard packet the emulator wrote."""
    return []


@pytest.fixture
def source() -> ControlledSource:
    return ControlledSource()


@pytest.fixture
def emulator(source: ControlledSource, journal: list[PacketRecord]) -> Iterator[Emulator]:
    """An emulator (not yet serving) on ``source``, journalling into ``journal``."""
    emu = Emulator(source, seed=1, journal=journal.append)
    yield emu
    emu.stop()
    assert emu.exception is None


@pytest.fixture
def open_arm() -> Iterator[Callable[..., Arm]]:
    """``open_arm(url or transport=…, timeout=…)``: an opened Arm, closed after the test."""
    arms: list[Arm] = []

    def make(
        url: str | None = None, *, transport: Transport | None = None, timeout: float = 0.5
    ) -> Arm:
        arm = Arm(url, transport=transport, timeout=timeout)
        arm.open()
        arms.append(arm)
        return arm

    yield make
    for arm in arms:
        arm.close()
