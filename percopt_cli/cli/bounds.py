"""``percopt bounds CONFIG``: Theorem 1's constants, conditions and tracking bound (docs/theory.md)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any, Optional

import numpy as np
import typer
from rich.table import Table

from percopt_cli.cli.common import ConfigArg, SeedOpt, SetOpt, console, err_console, handle_errors
from percopt_cli.control.bounds import VARIANTS, BoundReport, compare_with_log, compute_report, resolve_inputs
from percopt_cli.core.atomic import atomic_file
from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ArgumentError, DataError, PercoptError, Verdict
from percopt_cli.runs.experiment import Experiment

DeriveOpt = Annotated[bool, typer.Option("--derive", help="Derive the constants the config leaves out from the plant, cost, perception and schedule.")]
VariantOpt = Annotated[
    Optional[str],
    typer.Option("--variant", metavar="NAME", help="printed | corrected | tight | all (default: bounds.variant, itself 'corrected')."),
]
LogOpt = Annotated[
    Optional[Path],
    typer.Option("--log", metavar="RUN.mcap", help="RUN_DIR/run.mcap of percopt simulate: compare its |z_k| with the bound; writes bounds.png next to it."),
]
ModelOpt = Annotated[Optional[Path], typer.Option("--model", metavar="DIR", help="Model directory: eps is its model.json eps_hat.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of tables.")]
KOpt = Annotated[Optional[int], typer.Option("--k", metavar="K", min=0, help="Length of the bound sequence (default: bounds.k).")]


def read_log(path: Path) -> dict[str, np.ndarray]:
    """``{'z_norm': (E, K+1), 'u_star': (E, K+1, m)}`` of the perception loop of a percopt run log.

    Raises :class:`DataError` for a file that is missing, not a percopt run, or lacks the
    optimal trajectory ``u*_k``.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file; --log takes RUN_DIR/run.mcap written by percopt simulate")
    try:
        from percopt_cli.io.runlog import read_run
    except ImportError as exc:  # pragma: no cover - the logging module ships with percopt
        raise DataError(f"{path}: cannot read run logs ({exc})") from None
    try:
        got = read_run(path)
    except PercoptError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parser failure means: not a percopt run
        raise DataError(f"{path}: not a percopt run log ({exc.__class__.__name__}: {exc})") from None
    run = getattr(got, "run", got)
    traj = getattr(run, "perception", None)
    if traj is None:
        raise DataError(f"{path}: has no perception loop; not a percopt run log")
    return log_arrays(path, getattr(traj, "z_norm", None), getattr(traj, "u_star", None))


def log_arrays(path: Path, z_norm: Any, u_star: Any) -> dict[str, np.ndarray]:
    """Validate the arrays read from a log (the part of :func:`read_log` tested with synthetic arrays)."""
    if z_norm is None:
        raise DataError(f"{path}: has no |z_k| (metrics z_norm); --log needs a run.mcap written by percopt simulate")
    z = np.atleast_2d(np.asarray(z_norm, dtype=np.float64))
    if u_star is None:
        raise DataError(f"{path}: lacks the optimal trajectory u*_k; --log needs a run.mcap written by percopt simulate")
    u = np.asarray(u_star, dtype=np.float64)
    if u.ndim == 2:
        u = u[None]
    if u.ndim != 3 or u.shape[:2] != z.shape or not np.isfinite(u).any():
        raise DataError(f"{path}: lacks the optimal trajectory u*_k (got shape {list(u.shape)} for z of "
                        f"shape {list(z.shape)}); --log needs a run.mcap written by percopt simulate")
    if not np.isfinite(z).any():
        raise DataError(f"{path}: every |z_k| is missing or non-finite")
    return {"z_norm": z, "u_star": u}


def plot_overlay(target: Path, report: BoundReport, z_norm: np.ndarray, tau: float) -> None:
    """Write ``bounds.png``: every episode's ``|z_k|`` and each certified bound, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    k = np.arange(z_norm.shape[1])
    for e in range(z_norm.shape[0]):
        ax.plot(k * tau, z_norm[e], color="0.3", lw=0.8, alpha=0.6, label="simulated |z_k|" if e == 0 else None)
    colors = {"printed": "tab:red", "corrected": "tab:blue", "tight": "tab:green"}
    for name, v in report.variants.items():
        if v.bound is not None:
            ax.plot(k * tau, v.bound[: k.size], color=colors[name], lw=1.6, label=f"{name} bound")
    uncertified = [name for name, v in report.variants.items() if v.bound is None]
    if uncertified:
        ax.text(0.99, 0.02, "no bound from " + ", ".join(uncertified) + " (certifies nothing: see the table)",
                transform=ax.transAxes, ha="right", va="bottom", fontsize=8, color="tab:red")
    ax.set_yscale("log")
    ax.set_xlabel("t = k tau [s]")
    ax.set_ylabel("|z_k|")
    ax.set_title("Theorem 1: simulated tracking error and bound")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    with atomic_file(target) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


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


def print_tables(report: BoundReport, comparisons: list[dict]) -> None:
    d = report.to_dict()
    t = Table(title="Theorem 1: constants", title_justify="left")
    t.add_column("constant")
    t.add_column("value", justify="right")
    t.add_column("source")
    for name, c in d["constants"].items():
        t.add_row(name, _f(c["value"]), c["source"])
    console.print(t)
    t = Table(title="shared quantities and conditions", title_justify="left")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    t.add_column("meaning")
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
    t = Table(title="variants", title_justify="left")
    t.add_column("")
    for name in report.variants:
        t.add_column(name, justify="right")
    rows = [("M1", lambda v: _mat(v.M1)), ("M2", lambda v: _mat(v.M2)), ("M3", lambda v: _mat(v.M3)),
            ("rho(M1)", lambda v: _f(v.rho)), ("Schur", lambda v: _f(v.schur)), ("r_M1", lambda v: _f(v.r_M1)),
            ("c_M1", lambda v: _f(v.c_M1)), ("K", lambda v: _f(v.K)), ("r (Lyapunov)", lambda v: _f(v.r_lyap)),
            ("b", lambda v: _f(v.b)), ("N1, N2", lambda v: "-" if v.N1 is None else f"{v.N1:.4g}, {v.N2:.4g}"),
            ("transient (k=0)", lambda v: _f(v.transient)), ("asymptotic", lambda v: _f(v.asymptotic)),
            ("bound k=0 .. end", lambda v: "-" if v.bound is None else f"{v.bound[0]:.4g} .. {v.bound[-1]:.4g}"),
            ("certified", lambda v: _f(v.certified))]
    for label, fn in rows:
        t.add_row(label, *[fn(v) for v in report.variants.values()])
    console.print(t)
    for w in report.warnings:
        err_console.print(f"warning: {w}", markup=False)
    for name, v in report.variants.items():
        if not v.certified:
            console.print(f"{name}: certifies nothing: {v.reason}", markup=False, highlight=False)
    for cmp in comparisons:
        n = len(cmp["violations"])
        console.print(
            f"log vs {cmp['variant']}: max |z_k| / bound = {_f(cmp['max_ratio'])} at episode {cmp['argmax'][0]}, "
            f"k = {cmp['argmax'][1]}; {n} of {cmp['samples']} samples violate the bound", markup=False)
        for viol in cmp["violations"][:20]:
            console.print(f"  violation: episode {viol['episode']} k {viol['k']}: |z| = {viol['z']:.6g} > "
                          f"bound {viol['bound']:.6g}", markup=False)
        if n > 20:
            console.print(f"  ... {n - 20} more (all in --json)", markup=False)


@handle_errors
def main(
    config: ConfigArg,
    derive: DeriveOpt = False,
    variant: VariantOpt = None,
    log: LogOpt = None,
    model: ModelOpt = None,
    as_json: JsonOpt = False,
    k: KOpt = None,
    set_: SetOpt = None,
    seed: SeedOpt = None,
) -> None:
    """Theorem 1 as printed and as derived: constants, conditions, r_M1 / c_M1 and the bound on |z_k|.

    Exit 0 when the selected variant certifies a bound (with 'all': the corrected one), 1 when it
    does not (the output says which condition fails and by how much), 2 for bad input.
    """
    cfg = load_config(config, set_, seed)
    name = variant if variant is not None else cfg.bounds.variant
    if name not in VARIANTS + ("all",):
        raise ArgumentError(f"--variant {name}: unknown; expected printed, corrected, tight or all")
    if model is not None and not Path(model).is_dir():
        raise ArgumentError(f"--model {model}: not a directory; pass a model directory written by percopt train")
    arrays = read_log(log) if log is not None else None
    exp = Experiment.from_config(cfg, model_dir=model)
    inputs = resolve_inputs(exp.loop, cfg.bounds, cfg.perception, derive=derive, model_dir=model, log=arrays)
    k_seq = cfg.bounds.k if k is None else k
    if arrays is not None:
        k_seq = max(k_seq, arrays["z_norm"].shape[1] - 1)
    report = compute_report(inputs, variant=name, k=k_seq)
    comparisons = []
    if arrays is not None:
        for vname, v in report.variants.items():
            if v.bound is not None:
                comparisons.append(compare_with_log(vname, v.bound, arrays["z_norm"]).to_dict())
        plot_overlay(Path(log).parent / "bounds.png", report, arrays["z_norm"], cfg.simulation.tau)
    if as_json:
        out = report.to_dict()
        if arrays is not None:
            out["log"] = {"path": str(log), "figure": str(Path(log).parent / "bounds.png"), "comparisons": comparisons}
        typer.echo(json.dumps(out, indent=2, allow_nan=False))
    else:
        print_tables(report, comparisons)
    if not report.certified:
        raise Verdict(*report.verdict_lines())
