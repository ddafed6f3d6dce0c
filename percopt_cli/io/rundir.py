"""A run directory: ``run.mcap``, ``summary.json``, ``trajectory.png`` and ``error.png``.

:func:`write_run_dir` writes one from a finished run (``percopt simulate``), atomically;
:func:`rebuild_report` redraws the summary and figures from ``run.mcap`` alone
(``percopt report``), carrying over the timings of an earlier summary (the log holds no
wall-clock figures: the same run gives the same bytes).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from percopt_cli.core.atomic import atomic_dir, atomic_file
from percopt_cli.core.errors import ArgumentError, PercoptError

RUN_FILES = ("run.mcap", "summary.json", "trajectory.png", "error.png")
REPORT_FILES = ("summary.json", "trajectory.png", "error.png")
"""What ``percopt report`` writes (into RUN_DIR, or --out)."""


def model_hash(model_dir: Path | None) -> str | None:
    """SHA-256 over the model directory's files (names and bytes, sorted by name)."""
    if model_dir is None or not Path(model_dir).is_dir():
        return None
    h = hashlib.sha256()
    for f in sorted(p for p in Path(model_dir).iterdir() if p.is_file()):
        h.update(f.name.encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def write_run_dir(out: Path, run: Any, exp: Any, *, force: bool = False, model_dir: Path | None = None,
                  log_progress: Any = None) -> dict:
    """Write ``run`` (a RunResult of ``exp``) into the run directory ``out``; returns the summary.

    ``log_progress(description, total)``: a context manager yielding ``advance(n)`` for the
    log writer (None: none)."""
    from percopt_cli.core.safepaths import check_overlap
    from percopt_cli.io.runlog import write_run
    from percopt_cli.runs.report import summarize, write_figures

    check_overlap(Path(out), [("model directory", model_dir)])  # from Python too: never over the model
    summary = summarize(run)
    with atomic_dir(out, force=force) as tmp:
        if log_progress is None:
            write_run(tmp / "run.mcap", run, exp.config, model_hash=model_hash(model_dir))
        else:
            with log_progress("log", run.perception.samples) as advance:
                write_run(tmp / "run.mcap", run, exp.config, model_hash=model_hash(model_dir), progress=advance)
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
        write_figures(run, exp, tmp)
    return summary


@dataclass
class Report:
    """What :func:`rebuild_report` read and wrote: the summary, the log, the files."""

    summary: dict
    log: Any
    written: list[str]


def keep_timings(summary: dict, old_path: Path) -> None:
    """Carry the time per phase over from the summary.json simulate wrote (none: they stay empty)."""
    try:
        old = json.loads(old_path.read_text())
        for label, loop in summary["loops"].items():
            if not loop["timings"]:
                loop["timings"] = dict(old["loops"][label]["timings"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass


def rebuild_report(mcap: Path, target: Path, *, salvage: bool = False, warn: Callable[[str], None] = print,
                   bounds: Callable[..., Any] | None = None) -> Report:
    """summary.json, trajectory.png and error.png of ``mcap`` into ``target``.

    ``salvage``: read the valid part of a truncated log (``warn`` says so). ``bounds(mcap,
    target, log, loop)``: the caller's redraw of a certificate beside the run, whose entry
    (or None) goes into the summary's ``bounds``."""
    from percopt_cli.io.runlog import read_run
    from percopt_cli.perception.estimators import ExactEstimator
    from percopt_cli.runs.experiment import Experiment
    from percopt_cli.runs.report import summarize, write_figures

    log = read_run(mcap, salvage=salvage)
    if not log.complete:
        warn(f"warning: {log.problem}: redrawing from {log.samples_read} of {log.samples_total} samples")
    summary = summarize(log.run)
    keep_timings(summary, mcap.parent / "summary.json")
    if not log.complete:
        summary["salvaged"] = {"samples_read": log.samples_read, "samples_total": log.samples_total,
                               "problem": log.problem}
    exp = Experiment.from_config(log.config(), estimator=ExactEstimator())
    written = list(REPORT_FILES)
    try:
        target.mkdir(exist_ok=True)
        redraw = bounds(mcap, target, log, exp.loop) if bounds is not None else None
        if redraw is not None:
            summary["bounds"] = redraw
            written.append("bounds.png")
        with atomic_file(target / "summary.json") as tmp:
            tmp.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
        write_figures(log.run, exp, target)
    except OSError as exc:
        raise ArgumentError(f"{target}: cannot write the report there ({exc.strerror or exc})") from None
    return Report(summary, log, written)


def read_bounds_entry(out: Path, log: Any, warn: Callable[[str], None] = print):
    """``(summary entry, BoundsLog)`` from ``out/bounds.mcap`` when it is there and belongs to this run, else None."""
    from percopt_cli.io.boundslog import BOUNDS_FILE, read_bounds

    path = out / BOUNDS_FILE
    if not path.is_file():
        return None
    try:
        b = read_bounds(path)
    except PercoptError as exc:
        warn(f"warning: {exc.problems[0]}; bounds.png not redrawn")
        return None
    if b["t"].shape != log.run.perception.t.shape:
        warn(f"warning: {path}: its samples do not match this run's; not used")
        return None
    meta = b["meta"]
    entry = {"file": str(path), **(meta.get("verdicts") or {}), "guarantee": meta.get("guarantee"),
             "violations": [v["line"] for v in meta.get("violations") or []],
             "tightness": meta.get("tightness"), "variants": {
                 n: {"certified": v.get("certified"), "asymptotic": v.get("asymptotic")}
                 for n, v in (meta.get("report") or {}).items() if isinstance(v, dict) and "certified" in v}}
    return entry, b


def redraw_bounds(mcap: Path, out: Path, log, b, loop) -> None:
    """bounds.png again from bounds.mcap and run.mcap (the dense path from the run)."""
    import numpy as np

    from percopt_cli.control.bounds.certificate import dense_errors
    from percopt_cli.io.boundsfig import plot_bounds
    from percopt_cli.io.boundslog import run_arrays

    run, x_star = run_arrays(mcap, log)
    seqs = {n: v for n, v in b["sequences"].items() if "/" not in n and n != "simulated"}
    beta = float((b["meta"].get("report") or {}).get("tight", {}).get("between_samples", {}).get("beta") or 0.0)
    betas = {n: (0.0 if n == "printed" else beta) for n in seqs}
    dz = dense_errors(loop, run, x_star)
    dense = None if dz is None else (run.dense_t, dz[0][0], dz[1])
    uncertified = [n for n, v in (b["meta"].get("report") or {}).items()
                   if isinstance(v, dict) and v.get("certified") is False]
    plot_bounds(out / "bounds.png", run.t, seqs, np.where(run.live, run.z_norm, np.nan), dense, betas, uncertified)

