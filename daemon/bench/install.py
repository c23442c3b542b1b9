"""Putting a calibration where the daemon reads it (``--install``), for every bench flow.

The target is ``--install-to``, else the calibration file the daemon's
settings name (``--config``, or the default settings), else — for an
emulated arm — the user's state folder, where ``idcmmd verify --emulate``
looks. :func:`check_installable` refuses a target that cannot be written
before any work starts; :func:`put_in_place` writes atomically, keeps the
old file as ``.bak`` and tells the daemon to reload.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

from idcmm.calibration.fileio import atomic_write_text
from idcmm.calibration.files import write_calibration
from idcmm.calibration.model import KinematicModel
from idcmm.daemon.bench.display import Display
from idcmm.daemon.bench.errors import GuideError
from idcmm.daemon.bench.options import InstallOptions
from idcmm.daemon.calspec import file_of


def emulated_install_path() -> Path:
    """Where ``calibrate --emulate --install`` puts the emulated arm's calibration, and
    where ``verify --emulate`` looks for it: the user's state folder, not a temporary one."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "idcmm" / "emulated" / "calibration.json"


def daemon_calibration(config: str | None) -> tuple[str | None, str | None]:
    """(the ``calibration`` the daemon's settings name, where those settings came from)."""
    from idcmm.daemon.config import ConfigError, load_settings

    try:
        settings, source = load_settings(config)
    except ConfigError as exc:
        raise GuideError(str(exc)) from None
    return settings.calibration, (str(source) if source else None)


def install_target(opts: InstallOptions, *, own: Path | None) -> Path:
    """Where the daemon reads its calibration: ``--install-to``, the settings' file, or ``own``
    (an emulated arm's state-folder file) when no ``--config`` is given."""
    if opts.install_to:
        return Path(opts.install_to)
    if own is not None and not opts.config:
        return own
    spec, source = daemon_calibration(opts.config)
    path = file_of(spec)
    if path is None:
        raise GuideError(
            f"{source or 'the daemon settings'}: `calibration` is {spec!r}, not a file; "
            "set it to a path such as /var/lib/idcmmd/calibration.json or use --install-to"
        )
    return path


def check_installable(target: Path) -> None:
    """The install target's nearest existing folder must be writable (install makes the rest)."""
    if target.is_dir():
        raise GuideError(f"--install: {target} is a folder, expected the calibration file's path")
    folder = target.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():  # /etc/passwd/cal.json: a file where a folder must be
        raise GuideError(f"--install: cannot write {target}: {folder} is a file, not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise GuideError(f"--install: cannot write {target} (no permission in {folder})")


def install(cal: Any, target: Path, display: Display, *, reload_pid: int | None) -> bool:
    """Put the calibration at ``target`` atomically (old file kept as ``.bak``), reload the daemon.

    Refuses a calibration that measures the held-out locations worse than
    the nominal model did.
    """
    before, after = cal.validation_before, cal.validation_after
    if not before or not after:
        display.line("not installed: no held-out locations to show the calibration is better")
        return False
    if after["mean_mm"] > before["mean_mm"]:
        display.line(
            f"not installed: held-out mean error {after['mean_mm']:.4f} mm is worse than the "
            f"nominal's {before['mean_mm']:.4f} mm — re-measure (see the outliers above)"
        )
        return False
    put_in_place(
        cal.model,
        target,
        display,
        reload_pid=reload_pid,
        why=f"held-out mean {before['mean_mm']:.4f} → {after['mean_mm']:.4f} mm",
    )
    return True


def put_in_place(
    model: KinematicModel, target: Path, display: Display, *, reload_pid: int | None, why: str
) -> None:
    """Write ``model`` to ``target`` atomically, keep the old file as ``.bak``, reload."""
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists():
        backup = target.with_name(target.name + ".bak")
        atomic_write_text(backup, target.read_text(encoding="utf-8"))
        display.line(f"previous calibration kept as {backup}")
    write_calibration(model, target)
    display.line(f"installed {target} ({why})")
    if reload_pid is not None:
        try:
            os.kill(reload_pid, signal.SIGHUP)
        except OSError as exc:
            display.line(f"could not signal daemon {reload_pid}: {exc.strerror or exc}")
            return
        display.line(f"told idcmmd (pid {reload_pid}) to reload (SIGHUP)")
    else:
        display.line(
            "a running idcmmd that watches the file reloads it by itself; "
            "otherwise: systemctl reload idcmmd"
        )
