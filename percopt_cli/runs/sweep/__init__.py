"""Parameter studies over the closed loop: a sweep file, its points, executors, results, figures.

A sweep file names a base experiment, axes over config paths and what to compute at
each point. :func:`load_sweep` validates the file and *every* point before anything
runs and returns a :class:`SweepPlan`; :func:`open_executor` starts the executor
(sequential, a local process pool, a Dask ``LocalCluster`` or an existing Dask
scheduler, all behind one ``concurrent.futures.Executor`` interface);
:func:`prepare_output` creates (or reopens with ``--resume``) and locks the output
directory; :func:`run_sweep` streams one JSON line per finished point to
``results.jsonl`` and, when all points have a row, writes ``results.csv`` and the
figures and renames the directory onto its target.

Owns, one module each:

- :mod:`.spec`: the sweep file (``SweepSpec``), axes, their expansion, the plan and the
  point and sweep hashes;
- :mod:`.points`: one point's evaluation (simulate + Theorem 1) and its row;
- :mod:`.executors`: the executors and the loop that submits points and streams rows;
- :mod:`.results`: results.jsonl and results.csv, resume, the output directory and its lock;
- :mod:`.figures`: ``stability_map.png`` and ``sweep.png``;
- :mod:`.run`: :func:`run_sweep`, which ties them together.

Each point is a pure function of its resolved config and the compute settings
(:func:`evaluate_point`), so the rows do not depend on the executor, the number of
workers or the completion order.
"""

from .executors import (
    SCHEDULERS,
    InProcessExecutor,
    SchedulerSpec,
    SweepExecutor,
    open_executor,
    parse_scheduler,
    stream_rows,
)
from .figures import draw_figures
from .points import BOUND_VARIANTS, METRIC_COLUMNS, evaluate_point, task_of, trajectory_metrics
from .results import Prepared, check_target, csv_columns, partial_dir, prepare_output, read_results, write_csv
from .run import SweepOutcome, run_sweep
from .spec import Axis, Point, SweepPlan, SweepSpec, expand_axes, load_sweep

__all__ = [
    "SweepSpec",
    "Axis",
    "Point",
    "SweepPlan",
    "SweepOutcome",
    "Prepared",
    "load_sweep",
    "expand_axes",
    "evaluate_point",
    "task_of",
    "trajectory_metrics",
    "parse_scheduler",
    "SchedulerSpec",
    "SweepExecutor",
    "InProcessExecutor",
    "open_executor",
    "stream_rows",
    "check_target",
    "prepare_output",
    "partial_dir",
    "run_sweep",
    "read_results",
    "write_csv",
    "csv_columns",
    "draw_figures",
    "SCHEDULERS",
    "METRIC_COLUMNS",
    "BOUND_VARIANTS",
]
