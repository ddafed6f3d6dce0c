"""``percopt report RUN_DIR``: figures and summary.json again, from run.mcap alone."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from percopt_cli.cli.common import ForceOpt, JsonOpt, ThreadsOpt, err_console, handle_errors, set_threads
from percopt_cli.cli.simulate import finish
from percopt_cli.core.atomic import PARTIAL_TAG, output_lock, remove_stale_partials
from percopt_cli.core.errors import ArgumentError
from percopt_cli.io.rundir import REPORT_FILES

RunDirArg = Annotated[Path, typer.Argument(metavar="RUN_DIR", help="Run directory written by percopt simulate (or its run.mcap).",
                                           show_default=False)]
SalvageOpt = Annotated[bool, typer.Option("--salvage", help="Redraw from the readable part of a truncated or "
                                          "corrupt run.mcap instead of refusing it.")]


OUTPUTS = REPORT_FILES


def _targets(run_dir: Path, out: Path | None, salvage: bool = False) -> tuple[Path, Path]:
    """``(run.mcap, output directory)`` of a RUN_DIR (or a .mcap file) and ``--out``.

    With ``salvage``, a directory without run.mcap whose log a killed simulate left half
    written (``.run.mcap.partial-*``, in the run's ``.RUN.partial-*`` directory) is read.
    """
    partials = sorted(run_dir.glob(".run.mcap" + PARTIAL_TAG + "*")) if run_dir.is_dir() else []
    if run_dir.is_file() and (run_dir.suffix == ".mcap" or (salvage and ".mcap" + PARTIAL_TAG in run_dir.name)):
        mcap, default = run_dir, run_dir.parent
    elif run_dir.is_dir() and salvage and not (run_dir / "run.mcap").exists() and partials:
        err_console.print(f"note: {run_dir} has no run.mcap; reading the log a killed simulate left, "
                          f"{partials[-1].name}", markup=False)
        mcap, default = partials[-1], run_dir
    elif run_dir.is_dir():
        mcap, default = run_dir / "run.mcap", run_dir
    elif not run_dir.exists():
        raise ArgumentError(f"{run_dir}: no such run directory")
    else:
        raise ArgumentError(f"{run_dir}: expected a run directory or a .mcap file")
    if out is None:
        return mcap, default
    if out.exists() and not out.is_dir():
        raise ArgumentError(f"--out {out}: is a file, not a directory")
    if not out.parent.is_dir():
        raise ArgumentError(f"--out {out}: parent directory {out.parent} does not exist")
    return mcap, out


@handle_errors
def main(run_dir: RunDirArg, salvage: SalvageOpt = False,
         out: Annotated[Optional[Path], typer.Option("--out", metavar="DIR", help="Write the report here (default: "
                                                     "RUN_DIR itself).")] = None,
         force: ForceOpt = False, threads: ThreadsOpt = None, as_json: JsonOpt = False) -> None:
    """Rebuild trajectory.png, error.png and summary.json from RUN_DIR/run.mcap and print
    the summary table. Existing report files are replaced only with --force. Exit 0 when
    every episode ended ok, 1 otherwise, 2 when the file is missing, not MCAP, truncated
    or corrupt (unless --salvage), or the report exists without --force."""
    mcap, target = _targets(Path(run_dir), out, salvage)
    # One writer of the report's directory (not beside a simulate --force of it or another
    # report), taken before the outputs are checked.
    outputs = OUTPUTS + (("bounds.png",) if (mcap.parent / "bounds.mcap").is_file() else ())
    with output_lock(target):
        for name in outputs:
            remove_stale_partials(target / name)  # a killed report's half-written files
        existing = [name for name in outputs if (target / name).exists()]
        if existing and not force:
            raise ArgumentError(f"{target / existing[0]}: exists (report outputs: {', '.join(existing)}); pass --force "
                                "to rewrite the report, or --out DIR to write it elsewhere")
        set_threads(threads)
        _report(mcap, target, salvage, as_json)


def _report(mcap: Path, target: Path, salvage: bool, as_json: bool) -> None:
    from percopt_cli.io.rundir import read_bounds_entry, rebuild_report, redraw_bounds

    def warn(line: str) -> None:
        err_console.print(line, markup=False)

    def bounds(mcap, target, log, loop):
        got = read_bounds_entry(mcap.parent, log, warn)
        if got is not None:
            redraw_bounds(mcap, target, log, got[1], loop)
        return None if got is None else got[0]

    rep = rebuild_report(mcap, target, salvage=salvage, warn=warn, bounds=bounds)
    run, log = rep.log.run, rep.log
    finish(rep.summary, f"{log.config().name}: {run.perception.episodes} episode(s), "
                        f"{run.perception.samples - 1} samples (percopt {log.version})",
           f"wrote {target}/summary.json, trajectory.png, error.png" + (", bounds.png (from bounds.mcap)"
                                                                        if "bounds.png" in rep.written else ""),
           as_json=as_json, out=target)
