"""A sweep's output directory: results.jsonl and results.csv, resume, the lock, the final rename.

While running, the output lives in the sibling ``.NAME.partial-sweep`` (the name marks
it as incomplete); ``--resume`` finds it there (or in a complete ``NAME``) and runs
only the points without an ``ok`` row. :func:`finish` renames it onto ``NAME`` once
every point has a row.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from percopt_cli.core.atomic import PARTIAL_TAG, atomic_file, check_output_path, output_lock, replace_onto
from percopt_cli.core.errors import ArgumentError, DataError

from .points import BOUND_FIELDS, BOUND_VARIANTS, METRIC_COLUMNS
from .spec import Point, SweepPlan

PARTIAL_SUFFIX = PARTIAL_TAG + "sweep"


def partial_dir(target: Path) -> Path:
    """The fixed sibling where a sweep into ``target`` runs (found again by --resume)."""
    target = Path(target)
    return target.with_name(f".{target.name}{PARTIAL_SUFFIX}")


def read_results(path: Path) -> list[dict[str, Any]]:
    """The rows of a results.jsonl; a torn last line (a killed writer) is skipped."""
    rows = []
    if not path.exists():
        return rows
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            if not line.endswith("\n"):
                break  # torn write
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(row, dict) and "hash" in row and "status" in row:
                rows.append(row)
    return rows


def json_line(row: dict[str, Any]) -> str:
    """One row of results.jsonl (keys sorted, no NaN)."""
    return json.dumps(row, sort_keys=True, allow_nan=False) + "\n"


# --------------------------------------------------------------------------- the directory


@dataclass(frozen=True)
class Prepared:
    """An output directory ready for :func:`run_sweep`: the partial dir and what is done."""

    target: Path
    work: Path
    done: dict[str, dict[str, Any]]
    pending: tuple[Point, ...]
    resumed_from: Path | None


def _read_identity(d: Path) -> dict[str, Any] | None:
    f = d / "spec.json"
    if not f.exists():
        return None
    try:
        return json.loads(f.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def check_target(plan: SweepPlan, target: Path, resume: bool = False, force: bool = False) -> Path | None:
    """Check the output path of a sweep without touching it; returns the directory to resume from.

    Raises
    ------
    ArgumentError
        The target exists (without --resume/--force), a partial sweep exists (without
        --resume/--force), or the directory holds a different sweep.
    """
    target = Path(target)
    work = partial_dir(target)
    if resume and force:
        raise ArgumentError("--resume and --force contradict each other: --resume keeps the finished points, "
                            "--force starts over; pass one")
    source: Path | None = None
    if resume:
        source = _resume_source(plan, target, work)
    else:
        check_output_path(target, force, "output directory")
        if work.exists() and not force:
            raise ArgumentError(f"{work}: an unfinished sweep into {target} is there; pass --resume to continue it "
                                "or --force to start over")
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise ArgumentError(f"{target}: parent directory {parent} does not exist")
    return source


def _resume_source(plan: SweepPlan, target: Path, work: Path) -> Path | None:
    """The partial or complete directory ``--resume`` continues (None: start afresh), if it holds this sweep."""
    if work.is_dir():
        source = work
    elif target.is_dir():
        source = target
    elif target.exists():
        raise ArgumentError(f"{target}: is a file, not a sweep directory; choose another --out")
    else:
        return None
    ident = _read_identity(source)
    if ident is None:
        raise ArgumentError(f"{source}: is not a percopt sweep directory (no readable spec.json); "
                            "choose another --out or pass --force to replace it")
    if ident.get("sweep_hash") != plan.sweep_hash:
        raise ArgumentError(
            f"{source}: holds a different sweep ({ident.get('name')!r}, {ident.get('points')} points, "
            f"hash {str(ident.get('sweep_hash'))[:12]} vs {plan.sweep_hash[:12]}: the base config, axes or "
            "compute settings differ); choose another --out or pass --force to replace it"
        )
    return source


def prepare_output(plan: SweepPlan, target: Path, resume: bool = False, force: bool = False) -> Prepared:
    """Create (or reopen with ``resume``) the partial output directory of a sweep, and lock it.

    Raises
    ------
    ArgumentError
        As :func:`check_target`, or another sweep is writing to the same directory.
    """
    target = Path(target)
    work = partial_dir(target)
    source = check_target(plan, target, resume, force)
    if source != work:
        if work.exists():
            shutil.rmtree(work)
        work.mkdir()
    lock(target, work)
    done: dict[str, dict[str, Any]] = {}
    if source is not None:
        wanted = {p.hash for p in plan.points}
        for row in read_results(source / "results.jsonl"):
            if row["hash"] in wanted and row["status"] == "ok":
                done[row["hash"]] = row
    # (Re)write the identity and the kept rows; failed rows are dropped and retried.
    with atomic_file(work / "spec.json") as tmp:
        tmp.write_text(json.dumps(plan.identity(), indent=1) + "\n", encoding="utf-8")
    kept = sorted(done.values(), key=lambda r: r["index"])
    with atomic_file(work / "results.jsonl") as tmp:
        tmp.write_text("".join(json_line(r) for r in kept), encoding="utf-8")
    with atomic_file(work / "base.json") as tmp:
        tmp.write_text(json.dumps(plan.base_config, indent=1) + "\n", encoding="utf-8")
    pending = tuple(p for p in plan.points if p.hash not in done)
    return Prepared(target, work, done, pending, source)


_LOCKS: dict[str, Any] = {}


def lock(target: Path, work: Path) -> None:
    """Hold ``target``'s output lock (core/atomic.py: one writer, beside the target) until :func:`unlock`."""
    stack = contextlib.ExitStack()
    stack.enter_context(output_lock(target))  # re-entrant: the CLI took it before check_target
    _LOCKS[str(work)] = stack


def unlock(work: Path) -> None:
    stack = _LOCKS.pop(str(work), None)
    if stack is not None:
        stack.close()


def final_rows(plan: SweepPlan, work: Path) -> list[dict[str, Any]]:
    """The latest row of every point, in index order.

    Raises
    ------
    DataError
        A point has no row (the run did not finish).
    """
    latest: dict[str, dict[str, Any]] = {}
    for row in read_results(work / "results.jsonl"):
        latest[row["hash"]] = row
    missing = [p.index for p in plan.points if p.hash not in latest]
    if missing:
        raise DataError(f"{work}/results.jsonl: points {missing[:10]} have no row; rerun with --resume")
    return [latest[p.hash] for p in plan.points]


def finish(prepared: Prepared) -> None:
    """Rename the partial directory onto the target (replacing an old one)."""
    replace_onto(prepared.work, prepared.target)  # an input is never moved aside; signals deferred from here


# --------------------------------------------------------------------------- results.csv


def csv_columns(plan: SweepPlan) -> list[str]:
    """Header of results.csv: index, axes, status, error, metrics, bounds per variant, hash."""
    cols = ["index"] + [a.path for a in plan.axes] + ["status", "error"]
    if plan.compute.get("simulate") is not None:
        cols += list(METRIC_COLUMNS)
    if plan.compute.get("bounds") is not None:
        cols += [f"{f}_{v}" for v in BOUND_VARIANTS for f in BOUND_FIELDS]
    return cols + ["hash"]


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=True)
    return str(v)


def write_csv(plan: SweepPlan, rows: list[dict[str, Any]]) -> str:
    """results.csv text: one row per point in index order; empty cells for missing values.

    Timings are left out (they are in results.jsonl), so the file is identical
    whichever executor produced it.
    """
    cols = csv_columns(plan)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for row in sorted(rows, key=lambda r: r["index"]):
        flat = {"index": row["index"], "status": row["status"], "error": row.get("error"), "hash": row["hash"]}
        flat.update(row.get("values", {}))
        flat.update(row.get("metrics", {}))
        flat.update(row.get("bounds", {}))
        w.writerow([_cell(flat.get(c)) for c in cols])
    return buf.getvalue()
