"""The arm's own EEPROM model ("Format DH0.5") ⇄ the paper's standard-DH model.

The Immersion SDK (facts sheet §5) chains six *modified* (Craig) DH links,
``M_i = RotX(α_i)·TransX(A_i)·RotZ(θ_i)·TransZ(D_i)`` for SDK indices 0…5,
with ``RotY(β)`` inserted after ``TransX(A_2)`` on the elbow link, and reads the
tip as the origin of the last frame (``θ_5 = 0`` on a 5-DOF arm). Regrouping
the product shows it is the paper's standard-DH chain
(``T_i = RotZ(γ_i)·TransZ(d_i)·TransX(a_i)·RotX(α_i)·RotY(β_i)``) when

* paper joint i (1…5) takes the SDK's ``A_i`` and ``α_i`` and the SDK's
  ``D_{i−1}``, and reads the SDK's joint ``i−1`` (so the driver's five
  ``joint_deg`` feed the paper's joints 1…5 in order);
* the SDK's β, which sits between the elbow link's constants and ``θ_2``,
  becomes the paper's joint 2 ``beta_deg``;
* the tip is ``h = (0, 0, D_5)``;
* ``α_0 = A_0 = 0``: the paper's chain has no base transform, so a non-zero
  one is refused rather than dropped.

RotX and TransX commute, as do RotZ and TransZ, so the regrouping is exact:
the two chains agree to rounding error for any joint angles. Here is numpy
only; the driver hands over plain integers (this layer must not import it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from idcmm.calibration.model import N_JOINTS, Joint, KinematicModel

MM_PER_MIL = 0.0254
#: The ball tip is 0.242 in shorter than the point tip (SDK).
BALL_TIP_MILS = 242
#: The beta joint of the paper model (0-based index): the SDK's β on the elbow link.
BETA_JOINT = 1


def raw_to_deg(raw: int) -> float:
    """A DH0.5 angle (raw/32768 · π rad) in degrees."""
    return raw * 180.0 / 32768.0


def deg_to_raw(deg: float, what: str) -> int:
    """The nearest DH0.5 angle integer, with the angle wrapped into [−180°, 180°)."""
    wrapped = (deg + 180.0) % 360.0 - 180.0
    raw = round(wrapped * 32768.0 / 180.0)
    if raw == 32768:
        raw = -32768
    return raw


def _mils(mm: float, what: str) -> int:
    mils = round(mm / MM_PER_MIL)
    if not -32768 <= mils <= 32767:
        raise ValueError(f"{what} = {mm} mm does not fit a DH0.5 int16 in thousandths of an inch")
    return mils


def _six(values: Sequence[int], name: str) -> list[int]:
    out = [int(v) for v in values]
    if len(out) != 6:
        raise ValueError(f"`{name}` must have 6 values (SDK joints 0…5), got {len(out)}")
    return out


def model_from_dh05(
    alpha_raw: Sequence[int],
    a_mils: Sequence[int],
    d_mils: Sequence[int],
    beta_raw: int = 0,
    *,
    tip: str = "point",
    arm: dict[str, Any] | None = None,
    hole_distance_mm: float = 40.05,
) -> KinematicModel:
    """The paper-convention nominal model of an arm whose EEPROM holds this DH0.5 block.

    ``tip`` is ``"point"`` or ``"ball"`` (0.242 in shorter). The model's
    provenance keeps the raw integers, so the file says where it came from.
    """
    alpha = _six(alpha_raw, "alpha_raw")
    a = _six(a_mils, "a_mils")
    d = _six(d_mils, "d_mils")
    if alpha[0] != 0 or a[0] != 0:
        raise ValueError(
            "the DH0.5 block has a base transform "
            f"(alpha_raw[0] = {alpha[0]}, a_mils[0] = {a[0]}); "
            "the paper's model has no place for it, expected both 0"
        )
    if tip not in ("point", "ball"):
        raise ValueError(f"`tip` must be 'point' or 'ball', got {tip!r}")
    d5 = d[5]
    if tip == "ball":
        d5 -= int(math.copysign(BALL_TIP_MILS, d5)) if d5 else 0
    joints = tuple(
        Joint(
            a_mm=a[i] * MM_PER_MIL,
            alpha_deg=raw_to_deg(alpha[i]),
            d_mm=d[i - 1] * MM_PER_MIL,
            beta_deg=raw_to_deg(int(beta_raw)) if i - 1 == BETA_JOINT else 0.0,
        )
        for i in range(1, N_JOINTS + 1)
    )
    provenance = {
        "method": "dh05",
        "source": "the arm's EEPROM block (Format DH0.5), converted by idcmm.calibration.sdk",
        "alpha_raw": alpha,
        "a_mils": a,
        "d_mils": d,
        "beta_raw": int(beta_raw),
        "tip": tip,
    }
    return KinematicModel(
        joints=joints,
        tip_mm=(0.0, 0.0, d5 * MM_PER_MIL),
        hole_distance_mm=hole_distance_mm,
        arm=arm,
        provenance=provenance,
    )


def dh05_from_model(model: KinematicModel) -> tuple[list[int], list[int], list[int], int]:
    """The DH0.5 block (``alpha_raw, a_mils, d_mils, beta_raw``) nearest to ``model``.

    Only models the block can express are accepted: no Eq. 11 corrections
    (``offset_deg`` 0, ``scale`` 1), β on joint 2 only, tip on the stylus axis
    (``hx = hy = 0``). Values are rounded to the block's integers.
    """
    problems = []
    for i, j in enumerate(model.joints, start=1):
        if j.offset_deg != 0.0 or j.scale != 1.0:
            problems.append(f"joint {i} has offset_deg={j.offset_deg}, scale={j.scale}")
        if j.beta_deg != 0.0 and i - 1 != BETA_JOINT:
            problems.append(f"joint {i} has beta_deg={j.beta_deg} (only joint 2 may)")
    hx, hy, hz = model.tip_mm
    if hx != 0.0 or hy != 0.0:
        problems.append(f"tip_mm has hx={hx}, hy={hy} (the block holds only hz)")
    if problems:
        raise ValueError("the model cannot be written as a DH0.5 block: " + "; ".join(problems))
    alpha = [0] + [deg_to_raw(j.alpha_deg, f"alpha{i}") for i, j in enumerate(model.joints, 1)]
    a = [0] + [_mils(j.a_mm, f"a{i}") for i, j in enumerate(model.joints, 1)]
    d = [_mils(j.d_mm, f"d{i}") for i, j in enumerate(model.joints, 1)] + [_mils(hz, "hz")]
    beta = deg_to_raw(model.joints[BETA_JOINT].beta_deg, "beta")
    return alpha, a, d, beta


def _rot_x(t: NDArray[np.float64]) -> NDArray[np.float64]:
    c, s = np.cos(t), np.sin(t)
    m = np.zeros((*t.shape, 4, 4))
    m[..., 0, 0] = 1.0
    m[..., 1, 1], m[..., 1, 2] = c, -s
    m[..., 2, 1], m[..., 2, 2] = s, c
    m[..., 3, 3] = 1.0
    return m


def _rot_y(t: NDArray[np.float64]) -> NDArray[np.float64]:
    c, s = np.cos(t), np.sin(t)
    m = np.zeros((*t.shape, 4, 4))
    m[..., 0, 0], m[..., 0, 2] = c, s
    m[..., 1, 1] = 1.0
    m[..., 2, 0], m[..., 2, 2] = -s, c
    m[..., 3, 3] = 1.0
    return m


def _rot_z(t: NDArray[np.float64]) -> NDArray[np.float64]:
    c, s = np.cos(t), np.sin(t)
    m = np.zeros((*t.shape, 4, 4))
    m[..., 0, 0], m[..., 0, 1] = c, -s
    m[..., 1, 0], m[..., 1, 1] = s, c
    m[..., 2, 2] = 1.0
    m[..., 3, 3] = 1.0
    return m


def _trans(axis: int, v: NDArray[np.float64]) -> NDArray[np.float64]:
    m = np.zeros((*v.shape, 4, 4))
    for k in range(4):
        m[..., k, k] = 1.0
    m[..., axis, 3] = v
    return m


def sdk_tip_and_axis(
    alpha_raw: Sequence[int],
    a_mils: Sequence[int],
    d_mils: Sequence[int],
    beta_raw: int,
    joint_rad: ArrayLike,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Tip (N, 3) in mm and stylus axis (N, 3) by the SDK's own modified-DH chain.

    Full 4×4 products of ``M_0 … M_5`` exactly as the sheet writes them, with
    ``joint_rad`` of shape (N, 6) or (6,) (SDK joints 0…5): an independent
    reference for :func:`model_from_dh05`, sharing no code with the model.
    """
    q = np.asarray(joint_rad, dtype=np.float64)
    if q.ndim == 1:
        q = q[np.newaxis, :]
    if q.ndim != 2 or q.shape[1] != 6:
        raise ValueError(f"`joint_rad` must have shape (N, 6) or (6,), got {q.shape}")
    alpha = np.array(_six(alpha_raw, "alpha_raw"), dtype=np.float64) * math.pi / 32768.0
    a = np.array(_six(a_mils, "a_mils"), dtype=np.float64) * MM_PER_MIL
    d = np.array(_six(d_mils, "d_mils"), dtype=np.float64) * MM_PER_MIL
    beta = int(beta_raw) * math.pi / 32768.0
    n = q.shape[0]
    t = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    for i in range(6):
        m = _rot_x(np.full(n, alpha[i])) @ _trans(0, np.full(n, a[i]))
        if i == 2:
            m = m @ _rot_y(np.full(n, beta))
        m = m @ _rot_z(q[:, i]) @ _trans(2, np.full(n, d[i]))
        t = t @ m
    return t[:, :3, 3].copy(), t[:, :3, 2].copy()


__all__ = [
    "BALL_TIP_MILS",
    "MM_PER_MIL",
    "deg_to_raw",
    "dh05_from_model",
    "model_from_dh05",
    "raw_to_deg",
    "sdk_tip_and_axis",
]
