"""``percopt sweep SWEEP.yaml --out SWEEP_DIR [--scheduler local | local:N | tcp://HOST:PORT] [--resume]``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from percopt_cli.cli.common import (
    ForceOpt,
    JsonOpt,
    SeedOpt,
    SetOpt,
    ThreadsOpt,
    choices,
    claim,
    err_console,
    handle_errors,
    progress_bar,
    set_threads,
)
from percopt_cli.core.errors import ArgumentError
from percopt_cli.runs import sweep as sweep_mod
from percopt_cli.runs.footprint import check_points_fit, check_points_fit_workers


def _report(outcome, as_json: bool) -> None:
    """Notes and failures on stderr; the sweep's summary (or ``--json``) on stdout."""
    for note in outcome.notes:
        err_console.print(note, markup=False)
    for line in outcome.failures:
        err_console.print(f"failed: {line}", markup=False)
    if as_json:
        typer.echo(json.dumps({"out": str(outcome.out), "points": outcome.points, "computed": outcome.computed,
                               "kept": outcome.skipped, "failed": outcome.failed, "failures": list(outcome.failures),
                               "figures": list(outcome.figures), "seconds": round(outcome.seconds, 3),
                               "scheduler": outcome.scheduler, "results": str(Path(outcome.out) / "results.csv")},
                              indent=2))
        return
    typer.echo(
        f"{outcome.out}: {outcome.points} points ({outcome.computed} computed, {outcome.skipped} kept, "
        f"{outcome.failed} failed) in {outcome.seconds:.1f} s; results.csv"
        + "".join(f", {f}" for f in outcome.figures)
    )


@handle_errors
def main(
    sweep_file: Annotated[Path, typer.Argument(help="Sweep YAML file (configs/sweeps/*.yaml).", show_default=False, metavar="SWEEP_FILE")],
    out: Annotated[Optional[Path], typer.Option("--out", metavar="DIR", help="Output sweep directory.", show_default=False)] = None,
    scheduler: Annotated[
        str,
        typer.Option(
            "--scheduler", metavar="SCHEDULER", autocompletion=choices("local", "sequential", "local:2", "tcp://"),
            help="local (process pool over all cores), local:N (Dask LocalCluster, N workers), "
            "tcp://HOST:PORT (an existing Dask scheduler) or sequential.",
        ),
    ] = "local",
    workers: Annotated[
        Optional[int], typer.Option("--workers", metavar="N", min=1, help="Processes of the local pool (default: all cores).")
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue an unfinished (or finished) sweep in --out: run only the "
                           "points without an ok row.")
    ] = False,
    force: ForceOpt = False,
    connect_timeout: Annotated[
        float, typer.Option("--connect-timeout", metavar="SECONDS", min=0.1, help="Seconds to reach a tcp:// scheduler and a worker.")
    ] = 10.0,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Validate the sweep and every point; run nothing.")] = False,
    no_figures: Annotated[bool, typer.Option("--no-figures", help="Skip stability_map.png / sweep.png.")] = False,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    threads: ThreadsOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Run a parameter study: every point of the sweep file's axes, on a pool or a Dask cluster.

    Writes SWEEP_DIR/results.jsonl (streamed), results.csv, spec.json, base.json and
    stability_map.png (2 axes) or sweep.png (1 axis). Exit 0: every point ran; 1: some
    points failed (rows with their error); 2: bad input.
    """
    spec = sweep_mod.parse_scheduler(scheduler, workers)
    if workers is not None and spec.kind != "local":
        raise ArgumentError(f"--workers {workers}: only sizes the local pool; with --scheduler {scheduler} "
                            "the cluster decides (local:N sets N)")
    set_threads(threads or 1)  # this process's points (sequential); pool and Dask workers run one thread each
    plan = sweep_mod.load_sweep(sweep_file, set_, seed)
    if dry_run:
        if as_json:
            typer.echo(json.dumps({"ok": True, "sweep": str(sweep_file), "points": len(plan.points),
                                   "axes": [a.path for a in plan.axes], "mode": plan.spec.mode}, indent=2))
            return
        typer.echo(f"{sweep_file}: {len(plan.points)} points over {', '.join(a.path for a in plan.axes)} "
                   f"({plan.spec.mode}); all valid")
        return
    if out is None:
        raise ArgumentError("--out SWEEP_DIR is required (or pass --dry-run)")
    if plan.spec.base is not None:  # the base config the sweep file names is an input too
        from percopt_cli.core.safepaths import check_overlap

        base = Path(plan.spec.base)
        check_overlap(out, [("base config", base if base.is_absolute() else Path(sweep_file).parent / base)])
    claim(out, force, check=False)  # one writer of --out, before its state is looked at
    sweep_mod.check_target(plan, out, resume=resume, force=force)
    check_points_fit(plan, spec)
    prepared = None
    try:
        # Connect first: an unreachable scheduler fails before any output exists.
        with sweep_mod.open_executor(spec, connect_timeout) as executor:
            check_points_fit_workers(plan, executor)
            prepared = sweep_mod.prepare_output(plan, out, resume=resume, force=force)
            if prepared.resumed_from is not None:
                err_console.print(f"resuming from {prepared.resumed_from}: {len(prepared.done)} of "
                                  f"{len(plan.points)} points done, {len(prepared.pending)} to run", markup=False)
            err_console.print(f"{len(prepared.pending)} points on {spec.describe()}", markup=False)
            with progress_bar("sweep", len(prepared.pending), unit="pt") as advance:
                outcome = sweep_mod.run_sweep(plan, prepared, executor, progress=advance, figures=not no_figures)
    except KeyboardInterrupt:
        where = prepared.work if prepared is not None else out
        err_console.print(f"interrupted: the finished points are kept in {where}; rerun with --resume "
                          "to complete the sweep", markup=False)
        raise typer.Exit(130) from None
    _report(outcome, as_json)
    if outcome.failed:
        raise typer.Exit(1)
