"""Running a sweep: stream the pending points' rows, then results.csv, the figures and the rename."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from percopt_cli.core.atomic import atomic_file, sigterm_as_interrupt
from percopt_cli.core.reprs import short_repr

from .executors import PointFn, SweepExecutor, stream_rows
from .figures import draw_figures
from .points import evaluate_point, task_of
from .results import Prepared, final_rows, finish, json_line, unlock, write_csv
from .spec import SweepPlan, label


@dataclass(frozen=True)
class SweepOutcome:
    """What a finished sweep wrote: directory, counts and the figure paths."""

    __repr__ = short_repr

    out: Path
    points: int
    computed: int
    skipped: int
    failed: int
    failures: tuple[str, ...] = ()
    figures: tuple[str, ...] = ()
    seconds: float = 0.0
    scheduler: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)


def run_sweep(
    plan: SweepPlan,
    prepared: Prepared,
    executor: SweepExecutor,
    *,
    point_fn: PointFn = evaluate_point,
    progress: Callable[..., None] | None = None,
    figures: bool = True,
) -> SweepOutcome:
    """Evaluate the pending points, stream their rows, then finish the output directory.

    Parameters
    ----------
    plan, prepared : from :func:`load_sweep` and :func:`prepare_output`.
    executor : from :func:`open_executor`.
    point_fn : the point function (module-level, picklable); :func:`evaluate_point`.
    progress : called as ``progress(1, failed=n)`` after each finished point.
    figures : draw ``stability_map.png`` / ``sweep.png``.

    Notes
    -----
    Rows go to ``results.jsonl`` in completion order (append + flush). If the run is
    interrupted the directory keeps its ``.partial-sweep`` name (it never looks
    complete) and ``--resume`` continues it. A point that fails is a row with its error.
    """
    t0 = time.perf_counter()
    tasks = [task_of(p, plan.compute) for p in prepared.pending]
    failures: list[str] = []
    try:
        with sigterm_as_interrupt(), open(prepared.work / "results.jsonl", "a", encoding="utf-8") as fh:
            for row in stream_rows(executor, point_fn, tasks):
                fh.write(json_line(row))
                fh.flush()
                if row["status"] != "ok":
                    failures.append(f"point {row['index']} ({label(row['values'])}): {row['error']}")
                if progress is not None:
                    progress(1, failed=len(failures))
        rows = final_rows(plan, prepared.work)
        with atomic_file(prepared.work / "results.csv") as tmp:
            tmp.write_text(write_csv(plan, rows), encoding="utf-8", newline="")
        drawn, notes = draw_figures(plan, rows, prepared.work) if figures else ([], [])
        finish(prepared)
    finally:
        unlock(prepared.work)
    return SweepOutcome(
        out=prepared.target, points=len(plan.points), computed=len(tasks), skipped=len(prepared.done),
        failed=sum(1 for r in rows if r["status"] != "ok"), failures=tuple(failures), figures=tuple(drawn),
        seconds=time.perf_counter() - t0, scheduler=executor.spec.describe(), notes=tuple(notes),
    )
