"""``percopt report RUN_DIR``: figures and summary.json again, from run.mcap alone."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from percopt_cli.cli.common import err_console, handle_errors
from percopt_cli.cli.simulate import finish
from percopt_cli.core.atomic import PARTIAL_TAG, atomic_file, output_lock, remove_stale_partials
from percopt_cli.core.errors import ArgumentError

OUTPUTS = ("summary.json", "trajectory.png", "error.png")

RunDirArg = Annotated[Path, typer.Argument(help="Run directory written by percopt simulate (or its run.mcap).",
                                           show_default=False)]
SalvageOpt = Annotated[bool, typer.Option("--salvage", help="Redraw from the readable part of a truncated or "
                                          "corrupt run.mcap instead of refusing it.")]


def _keep_timings(summary: dict, old_path: Path) -> None:
    """Carry the time per phase over from the summary.json simulate wrote.

    run.mcap holds no wall-clock figures (the same run gives the same bytes), so the
    timings can only come from the earlier summary; without one they stay empty.
    """
    try:
        old = json.loads(old_path.read_text())
        for label, loop in summary["loops"].items():
            if not loop["timings"]:
                loop["timings"] = dict(old["loops"][label]["timings"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass


@handle_errors
def main(run_dir: RunDirArg, salvage: SalvageOpt = False) -> None:
    """Rebuild trajectory.png, error.png and summary.json from RUN_DIR/run.mcap and print
    the summary table. Exit 0 when every episode ended ok, 1 otherwise, 2 when the file
    is missing, not MCAP, truncated or corrupt (unless --salvage)."""
    mcap, out = _locate(Path(run_dir), salvage)
    # One writer of the run directory: not beside a simulate --force or another report of it.
    with output_lock(out, hint="wait for it to finish, then rerun the report"):
        for name in OUTPUTS:
            remove_stale_partials(out / name)  # a killed report's half-written files
        _report(mcap, out, salvage)


def _locate(run_dir: Path, salvage: bool) -> tuple[Path, Path]:
    """``(run.mcap, the directory the report goes to)`` of a RUN_DIR or a .mcap file.

    With ``salvage``, a directory without run.mcap whose log a killed simulate left half
    written (``.run.mcap.partial-*``, in the run's ``.RUN.partial-*`` directory) is read.
    """
    if run_dir.is_file() and (run_dir.suffix == ".mcap" or (salvage and ".mcap" + PARTIAL_TAG in run_dir.name)):
        return run_dir, run_dir.parent
    if run_dir.is_dir():
        mcap = run_dir / "run.mcap"
        partials = sorted(run_dir.glob(".run.mcap" + PARTIAL_TAG + "*"))
        if salvage and not mcap.exists() and partials:
            err_console.print(f"note: {run_dir} has no run.mcap; reading the log a killed simulate left, "
                              f"{partials[-1].name}", markup=False)
            return partials[-1], run_dir
        return mcap, run_dir
    if not run_dir.exists():
        raise ArgumentError(f"{run_dir}: no such run directory")
    raise ArgumentError(f"{run_dir}: expected a run directory or a .mcap file")


def _report(mcap: Path, out: Path, salvage: bool) -> None:
    from percopt_cli.io.runlog import read_run
    from percopt_cli.perception.estimators import ExactEstimator
    from percopt_cli.runs.experiment import Experiment
    from percopt_cli.runs.report import summarize, write_figures

    log = read_run(mcap, salvage=salvage)
    if not log.complete:
        err_console.print(f"warning: {log.problem}: redrawing from {log.samples_read} of {log.samples_total} "
                          "samples", markup=False)
    cfg = log.config()
    summary = summarize(log.run)
    _keep_timings(summary, out / "summary.json")
    if not log.complete:
        summary["salvaged"] = {"samples_read": log.samples_read, "samples_total": log.samples_total,
                               "problem": log.problem}
    try:
        with atomic_file(out / "summary.json") as tmp:
            tmp.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
        write_figures(log.run, Experiment.from_config(cfg, estimator=ExactEstimator()), out)
    except OSError as exc:
        raise ArgumentError(f"{out}: cannot write the report there ({exc.strerror or exc})") from None
    run = log.run
    finish(summary, f"{cfg.name}: {run.perception.episodes} episode(s), "
                    f"{run.perception.samples - 1} samples (percopt {log.version})",
           f"wrote {out}/summary.json, trajectory.png, error.png")
