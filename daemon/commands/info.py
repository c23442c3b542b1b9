"""``idcmmd info``: what an arm says about itself, and its nominal calibration.

Signs on, prints the identity strings, counts per revolution and the DH0.5
block (raw, and in the SDK's own units), and with ``--nominal-out`` writes the
block converted to the paper's convention as an ``idcmm-calibration/1`` file:
a starting model for a real arm without typing a table. Exit status: 0 done,
1 the arm has no DH0.5 block or the file cannot be written, 2 bad input or no
arm (a port that will not open, no sign-on), as ``calibrate``, ``verify`` and
``probe``.
"""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING, Any

from idcmm.calibration.files import write_calibration
from idcmm.daemon.errors import Failure, UsageError
from idcmm.daemon.outputs import check_output, keep_backup

if TYPE_CHECKING:  # imported when run, so that building the parser stays fast
    from idcmm.daemon.commands import Subparsers
    from idcmm.driver.arm import ArmInfo


def register(subparsers: Subparsers) -> None:
    p = subparsers.add_parser(
        "info",
        help="print an arm's identity and parameters; write its nominal calibration",
        description="Sign on to the arm on URL and print what it reports.",
    )
    p.add_argument(
        "--port", required=True, metavar="URL", help="/dev/ttyUSB0, socket://host:port …"
    )
    p.add_argument("--baud", type=int, default=115200, help="line rate (default 115200)")
    p.add_argument("--nominal-out", metavar="CAL", help="write the nominal calibration file here")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace CAL if it exists (the old one is kept as CAL.bak)",
    )
    p.add_argument(
        "--tip",
        choices=("point", "ball"),
        default="point",
        help="the stylus the nominal calibration's tip is for: the arm's pointed tip, or its "
        "ball tip, 0.242 in (6.15 mm) shorter (point)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON document instead of text")
    p.set_defaults(run=run)


def describe(info: ArmInfo) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "product_id": info.product_id,
        "product_name": info.product_name,
        "model_name": info.model_name,
        "serial": info.serial,
        "comment": info.comment,
        "param_format": info.param_format,
        "version": info.version,
        "counts_per_rev": list(info.counts_per_rev),
        "supported_buttons": info.supported_buttons,
        "dh05": None,
    }
    if info.dh05 is not None:
        b = info.dh05
        doc["dh05"] = {
            "alpha_raw": list(b.alpha_raw),
            "a_mils": list(b.a_mils),
            "d_mils": list(b.d_mils),
            "beta_raw": b.beta_raw,
        }
    return doc


def _text(info: ArmInfo) -> str:
    lines = [
        f"product     {info.product_name} ({info.product_id}), model {info.model_name}",
        f"serial      {info.serial}",
        f"comment     {info.comment}",
        f"format      {info.param_format}, {info.version}",
        f"counts/rev  {' '.join(str(c) for c in info.counts_per_rev)}",
        f"buttons     0x{info.supported_buttons:02X}",
    ]
    if info.dh05 is None:
        lines.append("DH params   none (not Format DH0.5)")
        return "\n".join(lines)
    b = info.dh05
    lines.append("DH0.5 block (SDK modified DH, joints 0-5):")
    lines.append("  i   alpha raw  alpha deg    A mils     A mm    D mils     D mm")
    for i in range(6):
        lines.append(
            f"  {i}  {b.alpha_raw[i]:9d}  {b.alpha_raw[i] * 180 / 32768:9.4f}  {b.a_mils[i]:8d}"
            f" {b.a_mils[i] * 0.0254:8.3f}  {b.d_mils[i]:8d} {b.d_mils[i] * 0.0254:8.3f}"
        )
    lines.append(f"  beta raw {b.beta_raw} ({b.beta_raw * 180 / 32768:.6f} deg, on the elbow)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from idcmm.calibration.sdk import model_from_dh05
    from idcmm.driver.arm import Arm
    from idcmm.driver.errors import ArmError

    if args.nominal_out:  # before signing on: a file that cannot be written is refused now
        check_output("--nominal-out", args.nominal_out, overwrite=args.overwrite)
    try:
        with Arm(args.port, baudrate=args.baud) as arm:
            info = arm.info
    except (ArmError, ValueError) as exc:  # no arm there: exit 2, as calibrate, verify, probe
        raise UsageError(str(exc)) from None
    assert info is not None
    if args.nominal_out:  # written before anything is printed (a closed stdout costs nothing)
        if info.dh05 is None:
            raise Failure(
                f"the arm's parameters are {info.param_format!r}, not 'Format DH0.5'; "
                "no nominal calibration written"
            )
        b = info.dh05
        model = model_from_dh05(
            b.alpha_raw, b.a_mils, b.d_mils, b.beta_raw, tip=args.tip, arm=info.identity()
        )
        if args.overwrite:
            keep_backup(args.nominal_out)
        try:
            write_calibration(model, args.nominal_out)
        except OSError as exc:
            raise Failure(
                f"--nominal-out {args.nominal_out}: cannot write: {exc.strerror or exc}"
            ) from None
    print(json.dumps(describe(info), indent=2) if args.json else _text(info))
    if args.nominal_out and not args.json:
        print(f"nominal calibration written to {args.nominal_out}")
    return 0
