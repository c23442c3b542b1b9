"""The verification report as a metrology lab prints it: tables, U, summary, the rule, verdicts.

Every figure of a model that states its uncertainty is printed ``value ±U``
(expanded, k = 2); a model without a covariance prints the value alone, and
its verdict under the guarded rule is "no U". The decision rule is named
above the verdicts (:mod:`.decision`).
"""

from __future__ import annotations

from collections.abc import Sequence

from idcmm.calibration.decision import Conformance, DecisionRule
from idcmm.calibration.features import K_COVERAGE
from idcmm.calibration.verify import LengthResult, SpatResult, Verification


def _verdict(decision: Conformance | None, rule: DecisionRule, has_u: bool) -> str:
    if decision is None:
        return "no U" if rule is DecisionRule.GUARDED and not has_u else ""
    return decision.upper()


def _with_u(value: str, u: float | None) -> str:
    return value if u is None else f"{value} ±{u:.4f}"


class _Table:
    """Rows of one label and one cell per model, right-aligned."""

    def __init__(self, names: Sequence[str]) -> None:
        self.width = max(17, *(len(n) + 8 for n in names))

    def row(self, label: str, cells: Sequence[str]) -> str:
        return f"  {label:<10s}" + "".join(f"{c:>{self.width}s}" for c in cells)

    def verdicts(self, results: Sequence[LengthResult | SpatResult]) -> list[str]:
        mpe = results[0].mpe_mm
        if mpe is None:
            return []
        cells = [_verdict(r.decision, r.rule, r.expanded_mm is not None) for r in results]
        return [self.row(f"MPE {mpe:g}", cells)]


def _length_lines(t: _Table, res: Sequence[LengthResult]) -> list[str]:
    lines = [
        "",
        f"Length test (E_Uni-like): certified length {res[0].certified_mm:.4f} mm, "
        f"{res[0].n} locations; E = measured − certified",
        t.row("location", ["E/mm" for _ in res]),
    ]
    for k, loc in enumerate(res[0].locations):
        cells = [
            _with_u(f"{r.errors_mm[k]:+.4f}", None if r.expanded_mm is None else r.expanded_mm[k])
            for r in res
        ]
        lines.append(t.row(str(loc), cells))
    lines.append(
        t.row("max |E|", [_with_u(f"{r.max_abs_mm:.4f}", r.max_abs_expanded_mm) for r in res])
    )
    lines.append(t.row("mean E", [f"{r.mean_mm:+.4f}" for r in res]))
    lines.append(t.row("std E", [f"{r.std_mm:.4f}" for r in res]))
    return lines + t.verdicts(res)


def _spat_lines(t: _Table, sp: Sequence[SpatResult]) -> list[str]:
    lines = [
        "",
        f"Single-point articulation test (SPAT, L_Dia-like): {len(sp[0].places)} places, "
        f"{sp[0].n} articulations; δ = distance from the mean of its place",
        t.row("place.art", ["δ/mm" for _ in sp]),
    ]
    for i, place in enumerate(sp[0].places):
        for k, art in enumerate(place.articulations):
            cells = []
            for r in sp:
                p = r.places[i]
                u = None if p.expanded_mm is None else float(p.expanded_mm[k])
                cells.append(_with_u(f"{p.deviations_mm[k]:.4f}", u))
            lines.append(t.row(f"{place.place}.{art}", cells))
        cells = [_with_u(f"{r.places[i].max_mm:.4f}", r.places[i].max_expanded_mm) for r in sp]
        lines.append(t.row(f"{place.place} max", cells))
    lines.append(t.row("max δ", [_with_u(f"{r.max_mm:.4f}", r.max_expanded_mm) for r in sp]))
    lines.append(
        t.row("2σ", [_with_u(f"{r.two_sigma_mm:.4f}", r.two_sigma_expanded_mm) for r in sp])
    )
    lines.append(t.row("max span", [_with_u(f"{r.span_mm:.4f}", r.span_expanded_mm) for r in sp]))
    return lines + t.verdicts(sp)


_GAINS = {
    "length_max_abs": "length max |E|",
    "length_rms": "length RMS E",
    "spat_max": "SPAT max δ",
    "spat_two_sigma": "SPAT 2σ",
}


_WHY = {
    Conformance.INDETERMINATE: (
        " (a figure lies within its U of the MPE: neither conformance nor "
        "non-conformance is proven)"
    ),
}


def format_report(v: Verification) -> str:
    """The verification report: every model side by side, figures ±U, the rule, the verdict."""
    names = list(v.models)
    t = _Table(names)
    lines: list[str] = ["Performance verification (after ISO 10360-12 / ASME B89.4.22)"]
    for n in names:
        src = v.models[n]["source"]
        lines.append(f"  {n}: {src + ', ' if src else ''}digest {v.models[n]['digest']}")
    if v.session:
        lines.append(f"  readings: {v.session['path']} (digest {v.session['digest']})")
    stated = [n for n in names if v.models[n].get("uncertainty") == "from its covariance"]
    lines.append(
        f"  ±U: expanded uncertainty (k = {K_COVERAGE:g}) from the calibration's covariance, "
        "the joint noise and the seating"
        + (f"; stated by {', '.join(stated)} only" if stated else "; no model states one")
    )
    lines.append(t.row("", names))
    if v.length:
        lines += _length_lines(t, [v.length[n] for n in names])
    if v.spat:
        lines += _spat_lines(t, [v.spat[n] for n in names])
    gains = v.improvement(names[0], names[-1]) if len(names) >= 2 else {}
    if gains:
        lines += ["", f"What the calibration bought ({names[0]} ÷ {names[-1]}):"]
        lines += [f"  {_GAINS[k]:<15s} {val:7.1f}×" for k, val in gains.items()]
    results: list[LengthResult | SpatResult] = [*v.length.values(), *v.spat.values()]
    mpes = [r.mpe_mm for r in results]
    if any(m is not None for m in mpes):
        lines += ["", f"Decision rule: {v.rule} — {v.rule.text}"]
    verdict = v.decision
    if verdict is not None:
        lines += [f"Verdict for {names[-1]}: {verdict.upper()}{_WHY.get(verdict, '')}"]
    elif any(m is not None for m in mpes):
        lines += [
            f"Verdict for {names[-1]}: none (it states no uncertainty; the guarded rule needs U)"
        ]
    return "\n".join(lines)
