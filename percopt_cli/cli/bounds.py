"""``percopt bounds CONFIG``: Theorem 1's constants, conditions and tracking bound, checked on a run (docs/theory.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import numpy as np
import typer

from percopt_cli.cli import bounds_view as view
from percopt_cli.cli.bounds_inputs import covering_check, eps_spec, region_of
from percopt_cli.cli.common import (
    ConfigArg,
    SeedOpt,
    SetOpt,
    ThreadsOpt,
    claim,
    err_console,
    handle_errors,
    json_text,
    set_threads,
)
from percopt_cli.control.bounds import VARIANTS, EpsSpec, compute_report, resolve_inputs
from percopt_cli.control.bounds.apriori import apriori_for, apriori_json
from percopt_cli.control.bounds.certificate import (
    Certificate,
    certificate_json,
    certify_run,
    contradictions,
    dense_errors,
    verdict_lines,
)
from percopt_cli.control.bounds.derive import loop_scales, scheduled_drift
from percopt_cli.control.bounds.region import RunArrays
from percopt_cli.control.plugin import THEOREM_SCOPE
from percopt_cli.core.config import ExperimentConfig, config_to_dict, flat_fields, load_config
from percopt_cli.core.errors import ArgumentError, Verdict
from percopt_cli.core.resources import format_bytes
from percopt_cli.runs.experiment import Experiment

DeriveOpt = Annotated[bool, typer.Option("--derive", help="Derive the constants the config leaves out from the plant, cost, perception and schedule.")]
VariantOpt = Annotated[
    Optional[str],
    typer.Option("--variant", metavar="NAME", help="printed | corrected | tight | all (default: bounds.variant, itself 'corrected')."),
]
LogOpt = Annotated[
    Optional[Path],
    typer.Option("--log", metavar="RUN.mcap", help="RUN_DIR/run.mcap of percopt simulate: check the run against the derivation's region and "
                               "the bound; takes tau, eta, plant, cost and scene from the log; writes bounds.mcap and "
                               "bounds.png next to it."),
]
ModelOpt = Annotated[Optional[Path], typer.Option("--model", metavar="DIR", help="Model directory: eps from its model.json (bounds.eps.kind).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of tables.")]
KOpt = Annotated[Optional[int], typer.Option("--k", metavar="K", min=0, help="Length of the bound sequence (default: bounds.k).")]
EpsLogOpt = Annotated[bool, typer.Option("--eps-from-log", help="eps = the largest perception error the --log run saw "
                                                                "(an a posteriori check).")]
DesignOpt = Annotated[bool, typer.Option("--design", help="Search tau and eta (and the ranges given) for the smallest "
                                                          "certified asymptotic radius; needs --derive.")]
OutOpt = Annotated[Optional[Path], typer.Option("--out", metavar="DIR", help="Directory for bounds.mcap and bounds.png (without --log); "
                                                             "with --design: design.yaml (the best point's overlay) and "
                                                             "design-config.yaml.")]


def _range(opt: str) -> Any:
    return Annotated[Optional[str], typer.Option(opt, metavar="LO:HI", help=f"--design: search {opt[2:]} in [LO, HI].")]


TauOpt, EtaOpt, KappaOpt, Lambda0Opt, SafetyOpt = (_range(o) for o in ("--tau", "--eta", "--kappa", "--lambda0",
                                                                         "--safety"))

#: Config fields the bound uses: with --log they come from the log, and CONFIG may not contradict them.
USED_FIELDS = ("scene", "plant", "cost", "controller", "simulation.tau", "simulation.start_spread", "render.vehicle_size")


def parse_range(opt: str, text: str) -> tuple[float, float]:
    """``"LO:HI"`` -> ``(lo, hi)``, ``lo < hi`` both finite (ArgumentError otherwise: empty or inverted)."""
    try:
        lo, hi = (float(p) for p in text.split(":"))
    except ValueError:
        raise ArgumentError(f"{opt} {text!r}: expected LO:HI (two numbers)") from None
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise ArgumentError(f"{opt} {text}: LO and HI must be finite")
    if not lo < hi:
        raise ArgumentError(f"{opt} {text}: an {'empty' if lo == hi else 'inverted'} range; expected LO < HI")
    return lo, hi



def config_differences(cli: ExperimentConfig, logged: ExperimentConfig) -> list[str]:
    """The :data:`USED_FIELDS` leaves in which two configs differ (dotted paths)."""
    a, b = flat_fields(config_to_dict(cli)), flat_fields(config_to_dict(logged))
    used = [p for p in sorted(set(a) | set(b)) if any(p == f or p.startswith(f + ".") for f in USED_FIELDS)]
    return [p for p in used if a.get(p) != b.get(p)]


def _model_check(model: Path | None, runlog) -> None:
    if model is None or not runlog.model_hash:
        return
    from percopt_cli.io.rundir import model_hash

    if model_hash(model) != runlog.model_hash:
        err_console.print(f"warning: --model {model}: its files differ from those of the model the run was made "
                          "with (run.mcap model_hash); eps may not be the run's", markup=False)


def _certify(cfg_cli: ExperimentConfig, log: Path, name: str, derive: bool, model: Path | None,
             eps_from_log: bool) -> tuple[Certificate, ExperimentConfig, RunArrays, np.ndarray, Any]:
    from percopt_cli.io.boundslog import read_log, run_arrays

    runlog = read_log(log)
    run, x_star = run_arrays(log, runlog)
    cfg_log = runlog.config()
    diffs = config_differences(cfg_cli, cfg_log)
    if diffs:
        shown = ", ".join(diffs[:8]) + (f" and {len(diffs) - 8} more" if len(diffs) > 8 else "")
        raise ArgumentError(f"CONFIG differs from the config stored in {log} in fields the bound uses: {shown}; with "
                            "--log they come from the log (drop them or --set them to the run's values)")
    _model_check(model, runlog)
    cfg = cfg_log.model_copy(update={"bounds": cfg_cli.bounds})
    loop = Experiment.from_config(cfg).loop
    eps = eps_spec(cfg, model, eps_from_log, run)
    log_dict = {"u_star": run.u_star, "z_norm": run.z_norm}
    inp = resolve_inputs(loop, cfg.bounds, cfg.perception, derive=derive, eps=eps, log=None if derive else log_dict)
    eps = eps or EpsSpec(inp.eps, "sup", inp.sources.get("eps", "config"))
    region = region_of(cfg, loop, inp, derive, eps)
    verdict = apriori_for(cfg, loop, inp, compute_report(inp, variant=name, k=0), variant=name, eps=eps)
    cert = certify_run(loop, inp, run, variant=name, region=region, eps=eps,
                       sc=loop_scales(loop, cfg.bounds.delta), x_star=x_star, verdict=verdict)
    return cert, cfg, run, x_star, loop


def _write_outputs(where: Path, cert_or_report, t: np.ndarray, run: RunArrays | None, x_star, loop, cfg,
                   log: Path | None, extra: dict | None = None) -> tuple[Path, Path]:
    from percopt_cli.io.boundslog import BOUNDS_FILE, write_bounds

    claim(where / BOUNDS_FILE, True, check=False)  # one writer of bounds.mcap (and bounds.png beside it)
    if isinstance(cert_or_report, Certificate):
        cert = cert_or_report
        seqs, report = cert.sequences(), cert.apriori
        meta = certificate_json(cert)
        per_ep = dict(cert.posterior)
    else:
        report, seqs, meta, per_ep = cert_or_report, {}, {}, {}
        for n, v in report.variants.items():
            if v.bound is not None:
                seqs[n] = v.bound
    meta = {**meta, **(extra or {}), "report": report.to_dict(), "config_yaml": _yaml(cfg),
            "run": str(log) if log else ""}
    betas = {n: (0.0 if n == "printed" else report.inputs.beta) for n in seqs}
    z_max = None if run is None else np.nanmax(np.where(run.live, run.z_norm, np.nan), axis=0)
    mcap = write_bounds(where / BOUNDS_FILE, meta=meta, t=t, sequences=seqs, betas=betas, z_max=z_max,
                        per_episode=per_ep, episodes=cfg.simulation.log_episodes or 4)
    dense = None
    if run is not None and (dz := dense_errors(loop, run, x_star)) is not None:
        dense = (run.dense_t, dz[0][0], dz[1])
    png = where / "bounds.png"
    uncertified = [n for n, v in report.variants.items() if v.bound is None]
    view.plot_bounds(png, t, seqs, None if run is None else np.where(run.live, run.z_norm, np.nan), dense, betas,
                     uncertified)
    return mcap, png


def _yaml(cfg: ExperimentConfig) -> str:
    from percopt_cli.core.config import config_to_yaml

    return config_to_yaml(cfg)


def _check_options(derive: bool, design: bool, log: Path | None, eps_from_log: bool, model: Path | None,
                   ranges: dict[str, str | None]) -> dict[str, tuple[float, float]]:
    """Every option problem before any work starts (ArgumentError: exit 2, nothing written)."""
    if design and not derive:
        raise ArgumentError("--design needs --derive (it searches the derived constants)")
    if eps_from_log and log is None:
        raise ArgumentError("--eps-from-log needs --log RUN_DIR/run.mcap (the run whose largest error it takes)")
    given = {k: v for k, v in ranges.items() if v is not None}
    if given and not design:
        raise ArgumentError(f"--{next(iter(given))}: a search range needs --design")
    if model is not None and not Path(model).is_dir():
        raise ArgumentError(f"--model {model}: not a directory; pass a model directory written by percopt train")
    return {k: parse_range(f"--{k}", v) for k, v in given.items()}


@handle_errors
def main(
    config: ConfigArg,
    derive: DeriveOpt = False,
    variant: VariantOpt = None,
    log: LogOpt = None,
    model: ModelOpt = None,
    as_json: JsonOpt = False,
    k: KOpt = None,
    eps_from_log: EpsLogOpt = False,
    design: DesignOpt = False,
    tau: TauOpt = None,
    eta: EtaOpt = None,
    kappa: KappaOpt = None,
    lambda0: Lambda0Opt = None,
    safety: SafetyOpt = None,
    out: OutOpt = None,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    threads: ThreadsOpt = None,
) -> None:
    """Theorem 1 as printed and as derived: constants, conditions, r_M1 / c_M1 and the bound on |z_k|.

    With --log, the run is checked against the region the derivation assumed, and two verdicts
    are given side by side: certified a priori (the region contains the run) and certified for
    this run (the constants over the visited region). Exit 0 when the selected variant
    certifies (with 'all': the corrected one; with --log: a priori, no violated assumption), 1
    when it does not (one line per reason), 2 for bad input.
    """
    cfg = load_config(config, set_, seed)
    if cfg.controller.kind != "algorithm1":  # the one line (control/plugin.py THEOREM_SCOPE): keep it
        err_console.print(f"note: {THEOREM_SCOPE}", markup=False)
    set_threads(threads)
    name = variant if variant is not None else cfg.bounds.variant
    if name not in VARIANTS + ("all",):
        raise ArgumentError(f"--variant {name}: unknown; expected printed, corrected, tight or all")
    ranges = _check_options(derive, design, log, eps_from_log, model,
                            {"tau": tau, "eta": eta, "kappa": kappa, "lambda0": lambda0, "safety": safety})
    if out is not None and not (Path(out).is_dir() or Path(out).parent.is_dir()):
        raise ArgumentError(f"--out {out}: neither a directory nor in an existing one")
    if design:
        from percopt_cli.cli.bounds_design import run_design

        return run_design(cfg, name, ranges, model, out, as_json)
    if log is not None:
        return _main_log(cfg, Path(log), name, derive, model, eps_from_log, as_json)
    return _main_plain(cfg, name, derive, model, k, out, as_json)


MAX_K = 100_000
"""Longest bound sequence ``bounds`` computes (10^5 samples: about a second, 5 MB per array)."""


def _main_plain(cfg: ExperimentConfig, name: str, derive: bool, model: Path | None, k: int | None, out: Path | None,
                as_json: bool) -> None:
    k_seq = cfg.bounds.k if k is None else k
    if k_seq > MAX_K:  # before any array of k + 1 samples exists (issue 33: 10^12 asked for 14.6 TiB)
        raise ArgumentError(f"{'--k' if k is not None else 'bounds.k'} {k_seq:,}: at most {MAX_K:,} samples of the "
                            f"bound sequence (it would need about {format_bytes(48 * (k_seq + 1))} and minutes; "
                            "the bound settles to its asymptotic radius long before)")
    loop = Experiment.from_config(cfg).loop
    eps = eps_spec(cfg, model, False, None)
    inp = resolve_inputs(loop, cfg.bounds, cfg.perception, derive=derive, eps=eps)
    eps = eps or EpsSpec(inp.eps, "sup", inp.sources.get("eps", "config"))
    report = compute_report(inp, variant=name, k=k_seq)
    K = cfg.simulation.horizon + 1
    scheduled = {}
    if derive and inp.sources.get("drift", "").startswith("derived"):
        from percopt_cli.control.bounds import scheduled_bound

        seq = scheduled_drift(loop, loop_scales(loop, cfg.bounds.delta), inp.mu, k_seq + 1)
        if seq is not None and compute_report(inp, variant="tight", k=0).variants["tight"].certified:
            scheduled["scheduled"] = scheduled_bound(inp, "tight", seq)
    files = None
    if out is not None:
        Path(out).mkdir(exist_ok=True)
        extra = {"eps": eps.to_dict(K), "guarantee": eps.guarantee(K),
                 "verdicts": {"variant": "corrected" if name == "all" else name, "certified": report.certified}}
        files = _write_outputs(Path(out), report, np.arange(k_seq + 1) * loop.tau, None, None, loop, cfg, None, extra)
    region = region_of(cfg, loop, inp, derive, eps).lines()
    verdict = apriori_for(cfg, loop, inp, report, variant=name, eps=eps)
    covering = None
    if eps.kind == "covering" and verdict.tube is not None and verdict.tube.ok:
        from dataclasses import replace

        covering = covering_check(cfg, model, verdict.tube, eps)
        if not covering.verified:
            verdict = replace(verdict, certified=False, reasons=verdict.reasons + (covering.line(),))
    if verdict.tube is not None:
        scheduled["held_aware"] = verdict.tube.bound
    if as_json:
        d = apriori_json(report, verdict, eps, K, region, scheduled, covering, loop.tau)
        if files:
            d["files"] = [str(f) for f in files]
        typer.echo(json_text(d))
    else:
        view.print_report(report, eps.guarantee(K), scheduled)
        view.print_region(region, "region the constants are valid on (percopt bounds --log checks a run):")
        view.print_apriori(verdict, loop.tau, covering)
    if not verdict.certified:
        raise Verdict(*(verdict.reasons or report.verdict_lines()))


def _main_log(cfg_cli: ExperimentConfig, log: Path, name: str, derive: bool, model: Path | None, eps_from_log: bool,
              as_json: bool) -> None:
    cert, cfg, run, x_star, loop = _certify(cfg_cli, log, name, derive, model, eps_from_log)
    mcap, png = _write_outputs(log.parent, cert, run.t, run, x_star, loop, cfg, log)
    if as_json:
        d = cert.apriori.to_dict()
        d.update(certificate_json(cert))
        d["log"] = {"path": str(log), "figure": str(png), "bounds_mcap": str(mcap),
                    "comparisons": [c.to_dict() for c in cert.comparisons.values()]}
        typer.echo(json_text(d))
    else:
        view.print_certificate(cert, log)
    if not cert.certified_apriori or contradictions(cert):
        raise Verdict(*verdict_lines(cert))

