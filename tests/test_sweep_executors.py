"""The sweep's executors: one concurrent.futures interface, one streaming loop, error rows, aborts."""

from __future__ import annotations

import concurrent.futures as cf
import os
import time
from pathlib import Path

import pytest

from percopt_cli.runs import sweep
from percopt_cli.runs.sweep.points import error_row

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "configs" / "roundabout.yaml"

# Module-level point functions (a process pool and Dask pickle them by reference).


def square_row(task):
    """A row whose metric is x^2 (an independent reference below); x = 3 raises."""
    x = task["values"]["x"]
    if x == 3:
        raise ValueError("three")
    return {"index": task["index"], "hash": task["hash"], "values": task["values"], "status": "ok", "error": None,
            "metrics": {"sq": x * x}, "bounds": {}, "seconds": 0.0}


def slow_row(task):
    time.sleep(0.25)
    return square_row(task)


def dies_at_2(task):
    if task["index"] == 2:
        os._exit(3)  # the worker process dies without a word
    time.sleep(0.05)
    return square_row(task)


def slow_toy(task):
    """A point function of the resolved config: z_tail = tau * eta, after a pause."""
    time.sleep(0.1)
    cfg = task["config"]
    return {"index": task["index"], "hash": task["hash"], "values": task["values"], "status": "ok", "error": None,
            "metrics": {"z_tail": cfg["simulation"]["tau"] * cfg["controller"]["eta"]}, "bounds": {},
            "seconds": 0.0}


CALLS: list[int] = []


def counting_row(task):
    CALLS.append(task["index"])
    return square_row(task)


def tasks(n: int) -> list[dict]:
    return [{"index": i, "hash": f"h{i:02d}", "values": {"x": i}, "config": {}, "compute": {}} for i in range(n)]


def expected(task: dict) -> dict:
    """The row of ``square_row`` computed here without it: the reference for every executor."""
    x = task["values"]["x"]
    if x == 3:
        return error_row(task, "ValueError: three")
    return {"index": task["index"], "hash": task["hash"], "values": {"x": x}, "status": "ok", "error": None,
            "metrics": {"sq": x * x}, "bounds": {}, "seconds": 0.0}


@pytest.fixture(scope="module")
def dask_address():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    yield cluster.scheduler_address
    cluster.close()


def specs(dask_address: str) -> list[sweep.SchedulerSpec]:
    return [sweep.SchedulerSpec("sequential"), sweep.SchedulerSpec("local", 2), sweep.parse_scheduler(dask_address)]


def test_every_executor_is_a_concurrent_futures_executor(dask_address):
    for spec in specs(dask_address):
        with sweep.open_executor(spec) as ex:
            assert isinstance(ex.executor, cf.Executor), spec
            assert ex.executor.submit(pow, 2, 10).result(timeout=30) == 1024
            assert list(ex.executor.map(pow, [2, 3], [3, 2])) == [8, 9]
            with pytest.raises(ValueError):
                ex.executor.submit(int, "x").result(timeout=30)


def test_the_three_executors_stream_the_same_rows_as_the_reference(dask_address):
    todo = tasks(10)
    ref = [expected(t) for t in todo]
    for spec in specs(dask_address):
        with sweep.open_executor(spec) as ex:
            rows = list(sweep.stream_rows(ex, square_row, todo))
        assert len(rows) == 10, spec  # one row per task, none twice
        assert sorted(rows, key=lambda r: r["index"]) == ref, spec


def test_the_real_point_function_gives_the_same_rows_on_every_executor(tmp_path, dask_address):
    # exact points complete; the network point fails (no model): the error row is the same everywhere
    (tmp_path / "s.yaml").write_text(
        f"base: {BASE}\nset: {{simulation.horizon: 6, simulation.substeps: 1}}\n"
        "axes:\n  controller.eta: [0.1, 0.3]\n  perception.kind: [exact, network]\n"
        "compute: {simulate: {episodes: 2}, bounds: {derive: true}}\n")
    plan = sweep.load_sweep(tmp_path / "s.yaml")
    todo = [sweep.task_of(p, plan.compute) for p in plan.points]

    def timeless(rows):
        return sorted(({k: v for k, v in r.items() if k != "seconds"} for r in rows), key=lambda r: r["index"])

    here = timeless(sweep.evaluate_point(t) for t in todo)
    assert [r["status"] for r in here] == ["ok", "error", "ok", "error"]
    assert here[1]["error"] == "perception.kind is network: pass --model MODEL_DIR"
    for spec in specs(dask_address):
        with sweep.open_executor(spec) as ex:
            assert timeless(sweep.stream_rows(ex, sweep.evaluate_point, todo)) == here, spec


def test_in_process_a_point_runs_only_once_the_previous_row_is_taken():
    CALLS.clear()
    with sweep.open_executor(sweep.SchedulerSpec("sequential")) as ex:
        rows = sweep.stream_rows(ex, counting_row, tasks(5))
        assert CALLS == []
        assert next(rows)["index"] == 0 and CALLS == [0]
        assert next(rows)["index"] == 1 and CALLS == [0, 1]
        rows.close()
    assert CALLS == [0, 1]


def test_in_process_an_interrupt_stops_the_sweep_instead_of_becoming_a_row():
    def interrupted(task):
        raise KeyboardInterrupt

    ex = sweep.InProcessExecutor()
    assert ex.submit(int, "x").exception().__class__ is ValueError  # an error is the future's
    with pytest.raises(KeyboardInterrupt):
        ex.submit(interrupted, {})


def test_a_dead_worker_process_is_an_error_row_and_every_task_still_gets_one():
    todo = tasks(6)
    with sweep.open_executor(sweep.SchedulerSpec("local", 2)) as ex:
        rows = {r["index"]: r for r in sweep.stream_rows(ex, dies_at_2, todo)}
    assert sorted(rows) == list(range(6))
    died = error_row(todo[2], "worker process died (BrokenProcessPool); rerun with --resume")
    assert rows[2] == died
    for t in todo:  # the points the broken pool did not finish are marked the same way
        assert rows[t["index"]] in (expected(t), error_row(t, died["error"]))


def test_an_abort_on_dask_cancels_the_pending_points_in_one_call(dask_address, monkeypatch):
    import distributed

    calls = []
    cancel = distributed.Client.cancel

    def counted(self, futures, *args, **kwargs):
        calls.append(len(list(futures)) if not isinstance(futures, distributed.Future) else 1)
        return cancel(self, futures, *args, **kwargs)

    with distributed.Client(dask_address) as watcher:
        with pytest.raises(KeyboardInterrupt):
            with sweep.open_executor(sweep.parse_scheduler(dask_address)) as ex:
                rows = sweep.stream_rows(ex, slow_row, tasks(12))
                assert next(rows)["status"] == "ok"
                monkeypatch.setattr(distributed.Client, "cancel", counted)
                raise KeyboardInterrupt  # as Ctrl-C in the CLI's loop
        monkeypatch.undo()
        assert len(calls) == 1 and calls[0] >= 8  # every pending point, in one message

        def n_tasks(dask_scheduler):
            return len(dask_scheduler.tasks)

        deadline = time.monotonic() + 20
        while watcher.run_on_scheduler(n_tasks) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert watcher.run_on_scheduler(n_tasks) == 0  # nothing left queued on the cluster


def test_an_interrupted_pool_sweep_resumes_to_the_rows_of_an_uninterrupted_one(tmp_path):
    (tmp_path / "s.yaml").write_text(f"base: {BASE}\naxes:\n  controller.eta: {{linspace: [0.1, 0.8, 8]}}\n")
    plan = sweep.load_sweep(tmp_path / "s.yaml")
    out = tmp_path / "out"

    seen = []

    def stop_after_2(n=1, **info):
        seen.append(n)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        with sweep.open_executor(sweep.SchedulerSpec("local", 2)) as ex:
            prep = sweep.prepare_output(plan, out)
            sweep.run_sweep(plan, prep, ex, point_fn=slow_toy, progress=stop_after_2, figures=False)
    work = sweep.partial_dir(out)
    assert not out.exists()
    assert 2 <= len(sweep.read_results(work / "results.jsonl")) < 8
    with sweep.open_executor(sweep.SchedulerSpec("local", 2)) as ex:
        prep = sweep.prepare_output(plan, out, resume=True)
        done = len(prep.done)
        outcome = sweep.run_sweep(plan, prep, ex, point_fn=slow_toy, figures=False)
    assert outcome.computed == 8 - done and outcome.skipped == done
    with sweep.open_executor(sweep.SchedulerSpec("sequential")) as ex:
        sweep.run_sweep(plan, sweep.prepare_output(plan, tmp_path / "ref"), ex, point_fn=slow_toy, figures=False)
    assert (out / "results.csv").read_bytes() == (tmp_path / "ref" / "results.csv").read_bytes()


def test_a_dask_scheduler_without_dask_installed_is_one_line(monkeypatch):
    """Dask is the `percopt[dask]` extra: without it, a Dask scheduler is bad input naming the fix."""
    import importlib.util

    from percopt_cli.core.errors import ArgumentError
    from percopt_cli.runs.sweep import executors

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "distributed" else real(name, *a))
    with pytest.raises(ArgumentError, match=r"pip install 'percopt\[dask\]'"):
        executors.SCHEDULERS["dask-local"](executors.parse_scheduler("local:2"), 1.0)
