"""What ``percopt bounds`` prints and draws: tables, the verdicts side by side, ``bounds.png``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from rich.table import Table

from percopt_cli.cli.common import console, err_console
from percopt_cli.control.bounds import BoundReport
from percopt_cli.control.bounds.certificate import Certificate
from percopt_cli.io.boundsfig import COLORS, plot_bounds  # noqa: F401 - the CLI's names


def _f(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(v)
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v:.6g}"


def _mat(M: np.ndarray | None) -> str:
    if M is None:
        return "-"
    return "[" + "; ".join(" ".join(f"{x:.4g}" for x in row) for row in M) + "]"


def _say(text: str) -> None:
    console.print(text, markup=False, highlight=False)


def constants_table(report: BoundReport, title: str = "Theorem 1: constants") -> None:
    t = Table(title=title, title_justify="left")
    for col, kw in (("constant", {}), ("value", {"justify": "right"}), ("source", {})):
        t.add_column(col, **kw)
    for name, c in report.to_dict()["constants"].items():
        t.add_row(name, _f(c["value"]), c["source"])
    console.print(t)


def conditions_table(report: BoundReport) -> None:
    t = Table(title="shared quantities and conditions", title_justify="left")
    for col, kw in (("quantity", {}), ("value", {"justify": "right"}), ("meaning", {})):
        t.add_column(col, **kw)
    t.add_row("l", _f(report.l), "l_u + l_hu^2 l_x")
    t.add_row("c_w", _f(report.c_w), "exp(-d3 tau / 2) sqrt(d2 / d1)")
    t.add_row("c_P", _f(report.c_P), "sqrt(1 - eta (2 mu - eta l^2))")
    t.add_row("m1, m2", f"{_f(report.m1)}, {_f(report.m2)}", "min(1, sqrt d1), max(1, sqrt d2)")
    c = report.conditions
    tc, ec = c["tau_condition"], c["eta_condition"]
    t.add_row("tau > log(d2/d1)/d3", f"{_f(tc['holds'])} (margin {_f(tc['margin'])})", "paper; only gives c_w < 1")
    t.add_row("0 < eta < 2 mu/l^2", f"{_f(ec['holds'])} (margin {_f(ec['margin'])})", "paper; c_P < 1")
    for fam, v in c["tau_min_schur"].items():
        t.add_row(f"tau_min_schur ({fam})", _f(v), "smallest tau for which some eta makes M1 Schur")
    for fam, v in c["eta_max_schur"].items():
        t.add_row(f"eta_max_schur ({fam})", _f(v), "largest eta with M1 Schur at this tau")
    console.print(t)


def variants_table(report: BoundReport, title: str = "variants") -> None:
    t = Table(title=title, title_justify="left")
    t.add_column("")
    for name in report.variants:
        t.add_column(name, justify="right")
    rows = [("M1", lambda v: _mat(v.M1)), ("M2", lambda v: _mat(v.M2)), ("M3", lambda v: _mat(v.M3)),
            ("l_e (perception)", lambda v: _f(v.l_e)), ("rho(M1)", lambda v: _f(v.rho)),
            ("Schur", lambda v: _f(v.schur)), ("r_M1", lambda v: _f(v.r_M1)), ("c_M1", lambda v: _f(v.c_M1)),
            ("K", lambda v: _f(v.K)), ("r (Lyapunov)", lambda v: _f(v.r_lyap)), ("b", lambda v: _f(v.b)),
            ("N1, N2", lambda v: "-" if v.N1 is None else f"{v.N1:.4g}, {v.N2:.4g}"),
            ("transient (k=0)", lambda v: _f(v.transient)), ("asymptotic", lambda v: _f(v.asymptotic)),
            ("bound k=0 .. end", lambda v: "-" if v.bound is None else f"{v.bound[0]:.4g} .. {v.bound[-1]:.4g}"),
            ("certified", lambda v: _f(v.certified))]
    for label, fn in rows:
        t.add_row(label, *[fn(v) for v in report.variants.values()])
    console.print(t)


def print_report(report: BoundReport, eps_line: str, scheduled: dict[str, np.ndarray] | None = None) -> None:
    """The a priori report: constants, conditions, variants, why a variant certifies nothing, eps's sense."""
    constants_table(report)
    conditions_table(report)
    variants_table(report)
    for w in report.warnings:
        err_console.print(f"warning: {w}", markup=False)
    for name, v in report.variants.items():
        if not v.certified:
            _say(f"{name}: certifies nothing: {v.reason}")
    for name, b in (scheduled or {}).items():
        _say(f"{name} (a priori, tight recursion driven by the time schedule's drift): bound {b[0]:.4g} at k = 0, largest "
             f"{np.max(b):.4g}, {b[-1]:.4g} at the end")
    _say(f"perception bound: {eps_line}")


def print_apriori(verdict, tau: float, covering=None) -> None:
    """The a priori verdict: the tube's margins, the body's clearance and every reason it fails."""
    if verdict.tube is not None:
        t = verdict.tube
        _say(f"a priori tube ({'every hold pattern with at most ' + str(t.max_held) + ' holds in a row' if t.max_held is not None else 'a step at every sample'}): "
             f"bound on |z_k| at most {float(t.bound.max()):.4g}, the body's corners >= {t.body_clearance:.4g} m from "
             "every obstacle" + ("" if t.ok else " (not in the region: see below)"))
    if covering is not None:
        _say(f"covering: {covering.line()}")
    for line in verdict.notes:
        _say(f"note: {line}")
    _say("certified a priori" if verdict.certified else "not certified a priori")


def print_region(lines: list[str], title: str) -> None:
    _say(title)
    for line in lines:
        _say(f"  {line}")


def print_certificate(cert: Certificate, log_path: Path) -> None:
    """With ``--log``: the region, the violations, the verdicts side by side, the run's constants, the checks."""
    print_report(cert.apriori, cert.eps.guarantee(cert.K), cert.scheduled)
    print_region(cert.region.lines(), f"region the derivation assumed (checked on {log_path}):")
    for v in cert.violations:
        _say(f"  violated: {v.line()}")
    ri = cert.run_info
    _say(f"the run's region: smallest slack {ri['min_slack']:.4g} m at episode {ri['min_slack_at'][0]}, sample "
         f"{ri['min_slack_at'][1]}; l_x {ri['l_x']:.4g}, l_F {ri['l_F']:.4g}, l_self {ri['l_self']:.4g}, "
         f"jump {ri['jump']:.4g} (position units), mu {ri['mu']:.4g} (psi's Hessian >= I everywhere in F_k); "
         f"measured drift {ri['drift']:.4g}, |z_0| {ri['z0']:.4g}, largest perception error {ri['eps']:.4g}")
    variants_table(cert.run_report, title="variants at the constants of the region the run visited (for this run)")
    d = cert.deciding
    t = Table(title=f"verdicts ({d})", title_justify="left")
    t.add_column("certified a priori")
    t.add_column("certified for this run")
    t.add_row(_f(cert.certified_apriori), _f(cert.certified_run))
    console.print(t)
    _say("bounds against the simulated |z_k| (and |z(t)| between samples):")
    for name, cmp in cert.comparisons.items():
        dn = cert.dense.get(name)
        ti = cert.ratios.get(name, {})
        dense = "" if not dn else f", {dn['above']} of {dn['points']} dense points above"
        b_end, ratio = ti.get("bound_end"), ti.get("bound_over_z_last_half")
        if b_end is None:
            end = ""
        elif not np.isfinite(b_end):
            end = "; at the end unbounded (an assumption failed on the way)"
        else:
            end = f"; at the end {b_end:.4g}" + ("" if ratio is None or not np.isfinite(ratio) else
                                                f" ({ratio:.3g}x the largest |z| over the last half)")
        _say(f"  {name}: max |z|/bound {_f(cmp.max_ratio)}, {len(cmp.violations)} of {cmp.samples} samples "
             f"above{dense}{end}")
