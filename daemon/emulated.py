"""The emulator presets that need a kinematic model: the paper's arm and DAN's 3DX.

The driver builds every emulated arm from an ``emulator://`` URL
(:mod:`idcmm.driver.urlhandler.protocol_emulator`) but cannot import the
calibration layer, where the virtual arms live; this module, which may import
both, supplies the two presets (declared as ``idcmm.emulator_presets`` entry
points, so ``--port 'emulator://?preset=paper'`` works in any command) and
:func:`build_emulator`, the daemon's way to ask for one.

* ``paper``: the paper's nominal Table 1 in the EEPROM block (DH0.5 form), the
  joints moving as its true Table 2 arm would;
* ``3dx``: DAN's real 3DX, its identity strings and block, joints from a
  virtual arm built from that block, stylus pointing down at a part.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from idcmm.driver.emulator import Emulator
    from idcmm.driver.urlhandler.protocol_emulator import EmulatedArm

#: The paper arm's identity: a MicroScribe protocol, the preset's serial.
PAPER_IDENTITY = {"model_name": "paper", "serial": "paper", "comment": "Standard"}
#: The serial of the emulated paper arm in every idcmmd command (``run --emulate``, the
#: guided ``calibrate``/``verify``/``probe pivot --emulate``): a calibration one of them
#: writes is the arm's that the others serve. ``emulator://?preset=paper`` keeps ``paper``.
EMULATED_SERIAL = "EMU-PAPER"


def paper(seed: int | None) -> EmulatedArm:
    """The paper's arm: nominal Table 1 in EEPROM, joints of the true Table 2 arm."""
    from idcmm.calibration.presets import load_preset
    from idcmm.calibration.sdk import dh05_from_model
    from idcmm.calibration.simulation.demo_arm import DemoArm
    from idcmm.driver.params import DH05Block
    from idcmm.driver.urlhandler.protocol_emulator import EmulatedArm

    alpha, a, d, beta = dh05_from_model(load_preset("paper-nominal"))
    return EmulatedArm(
        DemoArm(load_preset("paper-true"), seed=seed),
        identity=PAPER_IDENTITY,
        dh05=DH05Block(tuple(alpha), tuple(a), tuple(d), beta),
    )


def dx3(seed: int | None) -> EmulatedArm:
    """DAN's 3DX: its identity and block, joints of the arm that block describes."""
    from idcmm.calibration.sdk import model_from_dh05
    from idcmm.calibration.simulation.demo_arm import DemoArm
    from idcmm.driver.params import DAN_3DX_BLOCK as b
    from idcmm.driver.urlhandler.protocol_emulator import EmulatedArm

    true_model = model_from_dh05(b.alpha_raw, b.a_mils, b.d_mils, b.beta_raw)
    return EmulatedArm(DemoArm(true_model, seed=seed, center_deg=DemoArm.CENTER_3DX_DEG), dh05=b)


#: The presets of ``idcmmd emulate --preset`` (also the entry points in pyproject.toml).
PRESETS = {"paper": paper, "3dx": dx3}


def build_emulator(
    preset: str, *, seed: int | None, baudrate: int, serial: str | None = None
) -> Emulator:
    """The emulator of a preset, not yet serving (the daemon knows both layers' sides);
    ``serial`` replaces the preset's."""
    from idcmm.driver.urlhandler.protocol_emulator import emulator_for_url, emulator_url

    url = emulator_url(preset, seed=seed, baud=baudrate, serial=serial)
    factory = PRESETS.get(preset)
    return emulator_for_url(url, arm=None if factory is None else factory(seed))
