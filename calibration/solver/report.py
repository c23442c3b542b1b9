"""Reports of a solved calibration: a table for people, JSON for machines, a plot.

The plot needs the ``plot`` extra (matplotlib), imported only when asked for.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from idcmm.calibration.fileio import jsonable
from idcmm.calibration.model import PARAMETER_NAMES, PARAMETER_UNITS, reported_value
from idcmm.calibration.solver.calibrate import Calibration


def report_json(cal: Calibration) -> str:
    """The machine report: :meth:`Calibration.summary` plus the parameters."""
    doc = cal.summary()
    x = cal.result.x
    doc["parameters"] = {
        name: {
            "value": reported_value(name, float(x[i])),  # angles in (−180°, 180°]
            "unit": PARAMETER_UNITS[name],
            "uncertainty": cal.result.uncertainty.get(name),
            "fixed": name in cal.result.fixed,
        }
        for i, name in enumerate(PARAMETER_NAMES)
    }
    return json.dumps(jsonable(doc), indent=2, allow_nan=False)


def _fmt(v: float | None, digits: int = 4) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def format_table(cal: Calibration) -> str:
    """The terminal report: stages, validation before/after, parameters, warnings."""
    s = cal.summary()
    lines = [
        f"calibration of session {s['session_digest']} by {s['method']}"
        + (" (the paper's SPSA)" if s["paper"] else ""),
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
    objectives = sorted({st["settings"].get("objective", "") for st in s["stages"]} - {""})
    lines.append(f"(cost: {'; '.join(objectives)})")
    lines.append(_contributions(s["stages"]))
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
    ab, aa = s["articulation_before"], s["articulation_after"]
    if ab and aa:
        lines += [
            f"held-out articulation over {aa['places']} cone-seat places, "
            f"{aa['articulations']} articulations (mm)   before    after",
            f"  largest deviation from the place's mean{'':<10}{ab['max_mm']:>9.4f}"
            f"{aa['max_mm']:>9.4f}",
            f"  2 sigma, pooled{'':<34}{ab['two_sigma_mm']:>9.4f}{aa['two_sigma_mm']:>9.4f}",
        ]
    elif s["articulation_training"]:
        lines.append("no held-out cone-seat places: --validate SESSION with cone-seat records")
    if s["articulation_training"]:
        at = s["articulation_training"]
        lines.append(
            f"training articulation after: largest deviation {at['max_mm']:.4f} mm, "
            f"2 sigma {at['two_sigma_mm']:.4f} mm over {at['places']} places"
        )
    lines.append(
        f"predicted hole-distance standard uncertainty: {_fmt(s['predicted_distance_sd_mm'])} mm"
    )
    lines += _noise_lines(s)
    lines.append(s["tip_offset_along_stylus"]["message"])
    lines += ["", f"{'parameter':<10}{'value':>14}{'± std':>11}  unit"]
    for i, name in enumerate(PARAMETER_NAMES):
        unc = s["uncertainty"].get(name)
        note = "  held (not identifiable)" if name in s["fixed"] else ""
        lines.append(
            f"{name:<10}{reported_value(name, float(cal.result.x[i])):>14.5f}{_fmt(unc, 5):>11}  "
            f"{PARAMETER_UNITS[name]}{note}"
        )
    lines += ["", "held by construction (no fixture can see them):"]
    lines += [f"  {h['parameter']:<24} {h['reason']}" for h in s["held_by_construction"]]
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
    lines += _outlier_lines(s["outliers"])
    lines += _verdict_lines(s["verdict"])
    if s["warnings"]:
        lines += ["", *(f"warning: {w}" for w in s["warnings"])]
    return "\n".join(lines)


def _noise_lines(s: dict[str, Any]) -> list[str]:
    """The noise model, and the budget: each part's share per joint and per term."""
    noise, chi2 = s["noise"], s["chi2"]
    src = noise["sources"]
    lines = [
        "joint noise (deg): "
        + ", ".join(f"{v:.4f}" for v in noise["joint_sd_deg"])
        + f"; chi-squared {chi2['holes'] + chi2['articulations']:.1f}"
        f" on {chi2['degrees_of_freedom']} degrees of freedom",
        f"  resolution (q/√12 from {'/'.join(map(str, noise['counts_per_rev']))} counts/rev, "
        f"{src['resolution']}): " + ", ".join(f"{v:.4f}" for v in noise["resolution_deg"]),
        f"  repeatability ({src['repeatability']}): "
        + ", ".join(f"{v:.4f}" for v in noise["repeatability_deg"]),
        f"  seating: {noise['seating_hole_mm']:.4f} mm in a hole, "
        f"{noise['seating_cone_mm']:.4f} mm in the cone ({src['seating']})",
    ]
    if s["budget"]:
        lines += ["", f"{'noise budget (RMS sd)':<30}{'joint 1…5':>45}{'seating':>10}{'total':>10}"]
        for term, b in s["budget"].items():
            unit = next(k for k in b if k.startswith("total_")).removeprefix("total_")
            for part in ("resolution", "repeatability"):
                values = " ".join(f"{v:8.5f}" for v in b[f"{part}_{unit}"])
                lines.append(f"  {term.replace('_', ' ')} ({unit}), {part:<14}{values:>45}")
            lines.append(
                f"  {term.replace('_', ' ')} ({unit}){'':<16}{'':>45}"
                f"{b[f'seating_{unit}']:>10.5f}{b[f'total_{unit}']:>10.5f}"
            )
        lines.append(
            "  largest part: "
            + "; ".join(f"{t.replace('_', ' ')}: {b['dominant']}" for t, b in s["budget"].items())
        )
    return lines


def _outlier_lines(outliers: list[dict[str, Any]]) -> list[str]:
    if not outliers:
        return []
    lines = ["", f"gross errors excluded from the fit ({len(outliers)}):"]
    for o in outliers:
        if o["kind"] == "hole pair":
            what = f"location {o['location']}" + (f", hole {o['hole']}" if "hole" in o else "")
            off = f"distance off by {o['distance_residual_mm']:+.3f} mm"
        else:
            what = f"cone-seat place {o['place']}, articulation {o['articulation']}"
            off = f"tip {o['tip_deviation_mm']:.3f} mm from the place's point"
        lines.append(f"  {what}: {o['score']:.1f} sigma, {off}")
        lines.append(f"    {o['command']}")
    return lines


def _verdict_lines(verdict: dict[str, Any] | None) -> list[str]:
    if verdict is None:
        return []
    c = verdict["consistency"]
    lo, hi = c["band"]
    lines = [
        "",
        f"consistency: chi-squared {c['chi2']:.1f} on {c['degrees_of_freedom']} degrees of "
        f"freedom (band {lo:.1f}–{hi:.1f}), {c['excluded']} of {c['records']} records excluded",
    ]
    if verdict["accepted"]:
        lines.append("verdict: accepted (consistent, and better than the nominal where held out)")
    else:
        lines += ["verdict: REFUSED, nothing to write:", *(f"  {r}" for r in verdict["reasons"])]
    return lines


def _contributions(stages: list[dict[str, Any]]) -> str:
    """One line: what each stage did to the cost it started from."""
    parts = []
    for st in stages:
        before, after = st["cost_before"], st["cost_after"]
        share = (1.0 - after / before) * 100.0 if before > 0 else 0.0
        parts.append(f"{st['method']} {before:.6g} -> {after:.6g} (removed {share:.2f}%)")
    return "stages: " + "; ".join(parts)


def plot(cal: Calibration, path: str | Path) -> None:
    """Cost history per stage (the paper's Fig. 5) and per-location errors (Fig. 6)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4))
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
    ax1.set_ylabel("cost (see the report)")
    ax1.set_title("cost history")
    if ax1.lines:
        ax1.legend()
    panels = (
        (ax2, cal.validation_before, cal.validation_after, "per_location_mm", "held-out location",
         "|D - |p0 - p1|| (mm)", "measurement error"),
        (ax3, cal.articulation_before, cal.articulation_after, "per_place_max_mm",
         "held-out cone-seat place", "largest tip deviation (mm)", "articulation spread"),
    )  # fmt: skip
    for ax, before, after, key, xlabel, ylabel, title in panels:
        if before and after:
            k = range(len(before[key]))
            ax.plot(k, before[key], "o-", label="before")
            ax.plot(k, after[key], "s-", label="after")
            ax.legend()
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def as_dict(cal: Calibration) -> dict[str, Any]:
    return json.loads(report_json(cal))
