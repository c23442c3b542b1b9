"""The arm's EEPROM parameter block, "Format DH0.5" (facts sheet §3 and §5).

GET_PARAMS returns 36 bytes: 18 big-endian two's-complement int16, ALPHA0…5
(raw/32768·π rad), A0…5 and D0…5 (thousandths of an inch); GET_EXT_PARAMS
adds BETA (same scaling as ALPHA) when the comment says "Beta". The driver
keeps the raw integers: converting them into a kinematic model is the
calibration layer's business (``idcmm.calibration.sdk``), which must not
import the driver, so the block is plain ints both ways.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

DH05_BLOCK_SIZE = 36
_BLOCK = struct.Struct(">18h")
_BETA = struct.Struct(">h")


def _int16(value: int, what: str) -> int:
    if not -32768 <= value <= 32767:
        raise ValueError(f"{what} must fit a signed 16-bit integer, got {value}")
    return value


@dataclass(frozen=True)
class DH05Block:
    """Raw DH0.5 constants as the arm stores them (6 of each, SDK joint indices 0…5)."""

    alpha_raw: tuple[int, ...]
    a_mils: tuple[int, ...]
    d_mils: tuple[int, ...]
    beta_raw: int = 0

    def __post_init__(self) -> None:
        for name in ("alpha_raw", "a_mils", "d_mils"):
            values = tuple(int(v) for v in getattr(self, name))
            if len(values) != 6:
                raise ValueError(f"DH05Block.{name} must have 6 values, got {len(values)}")
            for i, v in enumerate(values):
                _int16(v, f"DH05Block.{name}[{i}]")
            object.__setattr__(self, name, values)
        object.__setattr__(self, "beta_raw", _int16(int(self.beta_raw), "DH05Block.beta_raw"))

    @classmethod
    def from_bytes(cls, block: bytes, beta: bytes | None = None) -> DH05Block:
        """Decode the 36 bytes after GET_PARAMS' length byte (and BETA's 2 bytes, if read)."""
        if len(block) != DH05_BLOCK_SIZE:
            raise ValueError(
                f"a DH0.5 parameter block has {DH05_BLOCK_SIZE} bytes, got {len(block)}"
            )
        v = _BLOCK.unpack(block)
        beta_raw = 0
        if beta is not None:
            if len(beta) != 2:
                raise ValueError(f"the BETA extension has 2 bytes, got {len(beta)}")
            (beta_raw,) = _BETA.unpack(beta)
        return cls(v[0:6], v[6:12], v[12:18], beta_raw)

    def to_bytes(self) -> bytes:
        """The 36-byte block, as GET_PARAMS sends it after the length byte."""
        return _BLOCK.pack(*self.alpha_raw, *self.a_mils, *self.d_mils)

    def beta_bytes(self) -> bytes:
        """BETA's 2 bytes, as GET_EXT_PARAMS sends them after its length byte."""
        return _BETA.pack(self.beta_raw)


#: The block of the MicroScribe 3DX captured by DAN (facts sheet §6), β raw 3.
DAN_3DX_BLOCK = DH05Block(
    alpha_raw=(0, 16373, -7, 16357, -16382, -16372),
    a_mils=(0, 960, 10256, 533, -401, 399),
    d_mils=(8300, -878, -3, 9244, 320, -5274),
    beta_raw=3,
)

__all__ = ["DAN_3DX_BLOCK", "DH05_BLOCK_SIZE", "DH05Block"]
