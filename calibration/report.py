"""Reports of a solved calibration: a table for people, JSON for machines, a plot.

The plot needs the ``plot`` extra (matplotlib), imported only when asked for.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .model import PARAMETER_NAMES, PARAMETER_UNITS
from .solve import Calibration, _jsonable


def report_json(cal: Calibration) -> str:
    """The machine report: :meth:`Calibration.summary` plus the parameters."""
    doc = cal.summary()
    x = cal.result.x
    doc["parameters"] = {
        name: {
            "value": float(x[i]),
            "unit": PARAMETER_UNITS[name],
            "uncertainty": cal.result.uncertainty.get(name),
            "fixed": name in cal.result.fixed,
        }
        for i, name in enumerate(PARAMETER_NAMES)
    }
    return json.dumps(_jsonable(doc), indent=2, allow_nan=False)


def _fmt(v: float | None, digits: int = 4) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def format_table(cal: Calibration) -> str:
    """The terminal report: stages, validation before/after, parameters, warnings."""
    s = cal.summary()
    lines = [
        f"calibration of session {s['session_digest']} by {s['method']}"
        + (" (paper mode)" if s["paper"] else ""),
        f"training locations: {s['training_locations']}, validation locations: "
        f"{s['validation_locations']}",
        "",
        f"{'stage':<16}{'cost before':>14}{'cost after':>14}{'iter':>7}{'evals':>8}{'wall s':>9}",
    ]
    for st in s["stages"]:
        lines.append(
            f"{st['method']:<16}{st['cost_before']:>14.6g}{st['cost_after']:>14.6g}"
            f"{st['iterations']:>7}{st['evaluations']:>8}{st['wall_s']:>9.3f}"
        )
    lines.append("(cost: Eq. 13 with the default weights)")
    vb, va = s["validation_before"], s["validation_after"]
    if vb and va:
        lines += [
            "",
            f"held-out |D - |p0 - p1|| over {vb['n']} locations (mm)   before    after",
            f"  mean{'':<44}{vb['mean_mm']:>9.4f}{va['mean_mm']:>9.4f}",
            f"  standard deviation{'':<30}{vb['sd_mm']:>9.4f}{va['sd_mm']:>9.4f}",
            f"  maximum{'':<41}{vb['max_mm']:>9.4f}{va['max_mm']:>9.4f}",
            f"  parallelism error, mean (deg){'':<19}{vb['parallelism_mean_deg']:>9.4f}"
            f"{va['parallelism_mean_deg']:>9.4f}",
        ]
    else:
        lines += ["", "no held-out data: use --holdout K or --validate SESSION for before/after"]
    lines.append(
        f"predicted hole-distance standard uncertainty: {_fmt(s['predicted_distance_sd_mm'])} mm"
    )
    lines += ["", f"{'parameter':<10}{'value':>14}{'± std':>11}  unit"]
    for i, name in enumerate(PARAMETER_NAMES):
        unc = s["uncertainty"].get(name)
        note = "  held (not identifiable)" if name in s["fixed"] else ""
        lines.append(
            f"{name:<10}{cal.result.x[i]:>14.5f}{_fmt(unc, 5):>11}  {PARAMETER_UNITS[name]}{note}"
        )
    if s["unidentifiable"]:
        lines += ["", "not identifiable from this fixture (held at nominal):"]
        lines += [f"  {u['direction']:<24} {u['reason']}" for u in s["unidentifiable"]]
    if s["singular_at_solution"]:
        lines += ["", "numerically singular at the solution:"]
        lines += [
            f"  {u['direction']:<24} relative singular value "
            f"{u['relative_singular_value']:.2g}: {u['reason']}"
            for u in s["singular_at_solution"]
        ]
    if s["weak"]:
        lines += ["", "weakly identified (the prior keeps them near nominal):"]
        lines += [
            f"  {w['direction']:<24} relative singular value {w['relative_singular_value']:.2g}"
            for w in s["weak"]
        ]
    if s["warnings"]:
        lines += ["", *(f"warning: {w}" for w in s["warnings"])]
    return "\n".join(lines)


def plot(cal: Calibration, path: str | Path) -> None:
    """Cost history per stage (the paper's Fig. 5) and per-location errors (Fig. 6)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    end = 0
    for st in cal.result.stages:
        if st.history:
            ax1.semilogy(range(end, end + len(st.history)), st.history, label=st.method)
            end += len(st.history) - 1
        else:  # least squares: its start and end, a few iterations wide
            ax1.semilogy(
                [end, end + st.nit], [st.cost_before, st.cost_after], "o-", label=st.method
            )
            end += st.nit
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("cost F (Eq. 13)")
    ax1.set_title("cost history")
    if ax1.lines:
        ax1.legend()
    vb, va = cal.validation_before, cal.validation_after
    if vb and va:
        k = range(len(vb["per_location_mm"]))
        ax2.plot(k, vb["per_location_mm"], "o-", label="before")
        ax2.plot(k, va["per_location_mm"], "s-", label="after")
        ax2.legend()
    ax2.set_xlabel("held-out location")
    ax2.set_ylabel("|D - |p0 - p1|| (mm)")
    ax2.set_title("measurement error")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def as_dict(cal: Calibration) -> dict[str, Any]:
    return json.loads(report_json(cal))
