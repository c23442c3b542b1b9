"""Fixtures of the driver tests: a controllable joint source, its journal, an emulator."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from driver_helpers import ControlledSource

from idcmm.driver.emulator import Emulator, PacketRecord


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
