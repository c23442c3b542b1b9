"""Run a command under the confinement the unit file asks for, without systemd as PID 1.

CI and the developers' machines have no running systemd, so ``systemd-run -p …`` cannot
apply ``systemd/idcmmd.service``. This module applies the parts of it that decide whether
the daemon can still work, the way systemd itself does:

* ``SystemCallFilter=`` (an allow list, then ``~`` lines removed from it) and
  ``SystemCallErrorNumber=``: a seccomp filter from libseccomp, the groups expanded
  by ``systemd-analyze syscall-filter`` (so they are systemd's own lists);
* ``RestrictAddressFamilies=``: ``socket()`` of any other family fails with
  ``EAFNOSUPPORT``, as under systemd;
* ``ProcSubset=pid`` and ``ProtectProc=invisible``: a private mount namespace
  (``unshare -m``) whose ``/proc`` is mounted with ``subset=pid,hidepid=invisible``.

``IPAddressAllow=``/``IPAddressDeny=`` (a cgroup BPF program) are not applied: every test
talks to 127.0.0.1 only, which ``IPAddressAllow=localhost`` admits.

Use it as ``[*command(UNIT), program, args…]``; the module's ``main`` sets everything up
and ``exec``s the program.
"""

from __future__ import annotations

import ctypes
import errno
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

SCMP_ACT_ALLOW = 0x7FFF0000
SCMP_CMP_EQ = 4
AF_MAX = 46  # one past the highest address family Linux knows (AF_MCTP = 45)


def _act_errno(code: int) -> int:
    return 0x00050000 | (code & 0xFFFF)


class _ArgCmp(ctypes.Structure):
    _fields_ = [
        ("arg", ctypes.c_uint),
        ("op", ctypes.c_int),
        ("datum_a", ctypes.c_uint64),
        ("datum_b", ctypes.c_uint64),
    ]


def unit_values(text: str, key: str) -> list[str]:
    """Every value of ``key=`` in a unit's text, in order (comments skipped)."""
    prefix = key + "="
    return [
        line.strip()[len(prefix) :] for line in text.splitlines() if line.strip().startswith(prefix)
    ]


def expand(names: list[str], analyze: str) -> set[str]:
    """System call names of ``@group``s and plain names, as systemd-analyze lists them."""
    out: set[str] = set()
    for name in names:
        if not name.startswith("@"):
            out.add(name)
            continue
        listing = subprocess.run(
            [analyze, "syscall-filter", name], capture_output=True, text=True, check=True
        ).stdout
        lines = [w.strip() for w in listing.splitlines()[1:]]
        out |= expand([w for w in lines if w and not w.startswith("#")], analyze)
    return out


def allowed_syscalls(text: str, analyze: str) -> set[str]:
    """The unit's ``SystemCallFilter=`` lines: the first is an allow list, ``~`` lines deny."""
    allowed: set[str] = set()
    for value in unit_values(text, "SystemCallFilter"):
        if value.startswith("~"):
            allowed -= expand(value[1:].split(), analyze)
        else:
            allowed |= expand(value.split(), analyze)
    return allowed


def allowed_families(text: str) -> set[int]:
    names = " ".join(unit_values(text, "RestrictAddressFamilies")).split()
    assert names and not names[0].startswith("~"), "expected an allow list of address families"
    return {int(getattr(socket, n)) for n in names}


def error_number(text: str) -> int:
    """``SystemCallErrorNumber=`` (systemd's default action kills; the unit names EPERM)."""
    (name,) = unit_values(text, "SystemCallErrorNumber")
    return int(getattr(errno, name))


def _load_filter(syscalls: set[str], families: set[int], refuse: int) -> None:
    lib = ctypes.CDLL("libseccomp.so.2", use_errno=True)
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_rule_add_array.argtypes = [
        ctypes.c_void_p,
        ctypes.c_uint32,
        ctypes.c_int,
        ctypes.c_uint,
        ctypes.POINTER(_ArgCmp),
    ]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    ctx = lib.seccomp_init(_act_errno(refuse))
    assert ctx, "seccomp_init failed"

    def rule(action: int, name: str, family: int | None = None) -> None:
        nr = lib.seccomp_syscall_resolve_name(name.encode())
        if nr < 0:  # a name this architecture does not have
            return
        args = (_ArgCmp * 1)(_ArgCmp(0, SCMP_CMP_EQ, family, 0)) if family is not None else None
        rc = lib.seccomp_rule_add_array(ctx, action, nr, 0 if args is None else 1, args)
        assert rc == 0, f"seccomp_rule_add({name}) = {rc}"

    for name in sorted(syscalls - {"socket"}):
        rule(SCMP_ACT_ALLOW, name)
    if "socket" in syscalls:  # as systemd does: a family not listed gets EAFNOSUPPORT
        for family in range(AF_MAX):
            action = SCMP_ACT_ALLOW if family in families else _act_errno(errno.EAFNOSUPPORT)
            rule(action, "socket", family)
    assert lib.seccomp_load(ctx) == 0, "seccomp_load failed"


def command(unit: Path) -> list[str]:
    """The prefix that runs a program under ``unit``'s confinement."""
    unshare = shutil.which("unshare")
    assert unshare, "unshare (util-linux) is needed for a private /proc"
    return [unshare, "-m", "--propagation", "private", sys.executable, __file__, str(unit), "--"]


def main(argv: list[str]) -> None:
    unit, sep, *program = argv
    assert sep == "--" and program, "usage: unit_sandbox.py UNIT -- PROGRAM [ARGS…]"
    text = Path(unit).read_text()
    analyze = shutil.which("systemd-analyze")
    assert analyze, "systemd-analyze is needed to expand the system call groups"
    if "pid" in unit_values(text, "ProcSubset"):
        hide = "invisible" if "invisible" in unit_values(text, "ProtectProc") else "off"
        subprocess.run(
            ["mount", "-t", "proc", "-o", f"subset=pid,hidepid={hide}", "proc", "/proc"],
            check=True,
        )
    _load_filter(allowed_syscalls(text, analyze), allowed_families(text), error_number(text))
    os.execvp(program[0], program)


if __name__ == "__main__":
    main(sys.argv[1:])
