"""The executors behind one ``concurrent.futures.Executor`` interface, and the loop that streams rows.

=============== ==================================================================
``--scheduler`` the ``concurrent.futures.Executor`` that runs the points
=============== ==================================================================
``sequential``  :class:`InProcessExecutor`: this process, one point after the other
``local``       ``ProcessPoolExecutor`` over a ``forkserver`` that imported percopt once
``local:N``     ``distributed.Client.get_executor()`` on a Dask ``LocalCluster`` started here
``tcp://...``   ``distributed.Client.get_executor()`` on an existing Dask scheduler
=============== ==================================================================

:func:`open_executor` starts one (what differs between them: starting, stopping, and
how many points to submit ahead) and :func:`stream_rows` is the one code path that
submits the points to it and yields each row as its point finishes. A future that raises
(the point function raised, a worker process died, a Dask worker was lost) is an error
row; the other points go on.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import itertools
import os
import queue
from collections.abc import Callable, Iterator
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from percopt_cli.core.errors import ArgumentError, PercoptError

from .points import checked_row, error_row

PointFn = Callable[[dict[str, Any]], dict[str, Any]]

#: What a worker imports before its first point (the pool's forkserver and every Dask
#: worker), so no point pays the imports.
PRELOAD = ("percopt_cli.runs.sweep.points", "percopt_cli.runs.simulate", "percopt_cli.control.bounds")


@dataclass(frozen=True)
class SchedulerSpec:
    """Parsed ``--scheduler``: kind (a key of :data:`SCHEDULERS`), workers, address."""

    kind: str
    workers: int | None = None
    address: str | None = None

    def describe(self) -> str:
        if self.kind == "dask-local":
            return f"Dask LocalCluster with {self.workers} workers"
        if self.kind == "dask":
            return f"Dask scheduler {self.address}"
        if self.kind == "local":
            return f"local process pool with {self.workers or os.cpu_count() or 1} workers"
        return "sequential (this process)"


def parse_scheduler(text: str, workers: int | None = None) -> SchedulerSpec:
    """``local`` | ``local:N`` | ``tcp://HOST:PORT`` | ``sequential`` -> :class:`SchedulerSpec`.

    ``workers`` sizes the local process pool (default: the number of cores).
    """
    t = text.strip()
    if t == "local":
        return SchedulerSpec("local", workers)
    if t == "sequential":
        return SchedulerSpec("sequential")
    if t.startswith("local:"):
        n = t[len("local:"):]
        if not n.isdigit() or int(n) < 1:
            raise ArgumentError(f"--scheduler {text}: local:N needs a worker count N >= 1 (e.g. local:4)")
        return SchedulerSpec("dask-local", int(n))
    if t.startswith(("tcp://", "tls://", "ws://", "wss://", "inproc://")):
        rest = t.split("://", 1)[1]
        if not rest or (t.startswith(("tcp://", "tls://")) and ":" not in rest):
            raise ArgumentError(f"--scheduler {text}: expected tcp://HOST:PORT (the Dask scheduler's address)")
        return SchedulerSpec("dask", address=t)
    raise ArgumentError(
        f"--scheduler {text}: unknown scheduler; expected local, local:N (Dask LocalCluster), "
        "tcp://HOST:PORT (an existing Dask scheduler) or sequential"
    )


# --------------------------------------------------------------------------- the interface


class InProcessExecutor(cf.Executor):
    """A ``concurrent.futures.Executor`` in this process: ``submit`` runs the call now and
    returns its finished future. With one point submitted at a time it is the sequential
    sweep, the reference for the others (and the one to debug in)."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> cf.Future:
        fut: cf.Future = cf.Future()
        fut.set_running_or_notify_cancel()
        try:
            result = fn(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - as in a pool: the future holds it (Ctrl-C still stops)
            fut.set_exception(exc)
        else:
            fut.set_result(result)
        return fut


@dataclass(frozen=True)
class SweepExecutor:
    """An opened executor: the ``concurrent.futures.Executor`` that runs the points,
    how many points to keep submitted (``None``: all at once) and how to stop it."""

    spec: SchedulerSpec
    executor: cf.Executor
    in_flight: int | None
    stop: Callable[[bool], None]
    client: Any = None  #: the Dask client (``local:N``, ``tcp://``): its workers' memory limits

    def close(self, abort: bool = False) -> None:
        """Stop the executor; ``abort``: cancel the points not yet run, all at once, without waiting."""
        self.stop(abort)


def stream_rows(ex: SweepExecutor, fn: PointFn, tasks: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    """Submit ``fn(task)`` for each task to ``ex.executor``; yield each row as its point finishes.

    ``ex.in_flight`` points are submitted ahead and one more as each row comes back
    (a done-callback queue, as ``concurrent.futures.as_completed`` but open to new
    futures), so the in-process executor computes a point only when the previous row has
    been written, and a pool or a cluster gets every point at once.
    """
    finished: queue.SimpleQueue[cf.Future] = queue.SimpleQueue()
    todo = iter(tasks)
    running: dict[cf.Future, dict[str, Any]] = {}
    ahead = ex.in_flight or len(tasks)

    def top_up() -> None:
        for task in itertools.islice(todo, ahead - len(running)):
            fut = ex.executor.submit(fn, task)
            running[fut] = task
            fut.add_done_callback(finished.put)

    top_up()
    while running:
        fut = finished.get()
        yield _row_of(fut, running.pop(fut))
        top_up()


def _row_of(fut: cf.Future, task: dict[str, Any]) -> dict[str, Any]:
    """The finished future's row (checked: garbage is an error row), or the error row of its task."""
    try:
        return checked_row(fut.result(), task)
    except BrokenProcessPool as exc:
        return error_row(task, f"worker process died ({type(exc).__name__}); rerun with --resume")
    except Exception as exc:  # noqa: BLE001 - a raising point function, an unpicklable result, a lost worker
        return error_row(task, f"{type(exc).__name__}: {exc}")


# --------------------------------------------------------------------------- opening each kind


def _open_sequential(spec: SchedulerSpec, connect_timeout: float) -> SweepExecutor:
    return SweepExecutor(spec, InProcessExecutor(), 1, lambda abort: None)


_ONE_THREAD = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


@contextlib.contextmanager
def _env(values: dict[str, str]) -> Iterator[None]:
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _open_pool(spec: SchedulerSpec, connect_timeout: float) -> SweepExecutor:
    """A ``ProcessPoolExecutor`` over ``workers`` processes (default: all cores), every worker started."""
    import multiprocessing

    n = spec.workers or os.cpu_count() or 1
    # forkserver: workers are forked from a clean server that has imported percopt once,
    # not from this process (whose threads, e.g. the progress bar's, must not be forked).
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(PRELOAD))
    with _env(_ONE_THREAD):  # one BLAS thread per worker process, like Dask's nanny
        pool = cf.ProcessPoolExecutor(max_workers=n, mp_context=ctx)
        # Start every worker now (as a Dask cluster does), so a broken start fails before any output.
        try:
            for f in [pool.submit(os.getpid) for _ in range(n)]:
                f.result()
        except BrokenProcessPool:
            pool.shutdown(wait=False, cancel_futures=True)
            raise PercoptError(
                "--scheduler local: the process pool's workers died while starting; a script that runs a "
                "sweep must guard its main code with `if __name__ == '__main__':`"
            ) from None

    def stop(abort: bool) -> None:
        if abort:  # interrupted: do not wait for the points in flight
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                with contextlib.suppress(Exception):
                    proc.terminate()
        pool.shutdown(wait=not abort, cancel_futures=True)

    return SweepExecutor(spec, pool, None, stop)


def _preload() -> None:
    """Import :data:`PRELOAD` in a Dask worker before timing starts (the pool's forkserver
    preloads the same modules), so no point pays the imports."""
    import importlib

    for name in PRELOAD:
        importlib.import_module(name)


def _open_dask(spec: SchedulerSpec, connect_timeout: float) -> SweepExecutor:
    """``Client.get_executor()`` on a ``LocalCluster`` started here (``local:N``) or an
    existing scheduler (``tcp://``), every worker preloaded.

    Connecting happens here, so an unreachable address fails (within
    ``connect_timeout`` seconds) before any output exists.
    """
    import importlib.util
    import logging

    if importlib.util.find_spec("distributed") is None:
        raise ArgumentError(f"--scheduler {spec.describe()}: needs Dask, which is not installed; "
                            "install percopt with its extra: pip install 'percopt[dask]'")
    for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker"):
        logging.getLogger(name).setLevel(logging.ERROR)
    client, cluster = _local_cluster(spec) if spec.kind == "dask-local" else (_connect(spec, connect_timeout), None)
    client.run(_preload)
    # pure=False: a point is not hashed into its key (its task is unique already).
    executor = client.get_executor(pure=False)

    def stop(abort: bool) -> None:
        # abort: ClientExecutor.shutdown(wait=False) cancels every point not yet done in
        # one client.cancel (one message), not one per future.
        with contextlib.suppress(Exception):
            executor.shutdown(wait=not abort)
        with contextlib.suppress(Exception):
            client.close()
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close()

    return SweepExecutor(spec, executor, None, stop, client)


def _local_cluster(spec: SchedulerSpec) -> tuple[Any, Any]:
    """A quiet ``LocalCluster`` of ``spec.workers`` one-thread processes and its client."""
    import dask
    from distributed import Client, LocalCluster

    # The worker's statistical profiler samples every running thread's stack every
    # 10 ms while holding the GIL: for CPU-bound Python points that is pure overhead.
    # The event loop's tick and the monitors wake it up less often too.
    quiet = {"distributed.worker.profile.enabled": False,
             "distributed.admin.tick.interval": "1s",
             "distributed.admin.system-monitor.interval": "5s",
             "distributed.worker.memory.monitor-interval": "1s"}
    with dask.config.set(quiet), _env(_ONE_THREAD):
        cluster = LocalCluster(n_workers=spec.workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
    # direct_to_workers: the client fetches each row from the worker that holds it,
    # instead of asking the scheduler to fetch and relay it (two messages fewer per
    # point in this process; docs/performance-sweep.md).
    return Client(cluster, direct_to_workers=True), cluster


def _connect(spec: SchedulerSpec, connect_timeout: float) -> Any:
    """A client of the scheduler at ``spec.address`` that has at least one worker."""
    from percopt_cli.runs import dask_peer

    # Every failure of the handshake (refused, silent, garbage, a huge frame length, TLS)
    # is one line naming the address, within connect_timeout (runs/dask_peer.py).
    client = dask_peer.connect(spec.address, connect_timeout)
    try:
        client.wait_for_workers(1, timeout=connect_timeout)
    except Exception:  # noqa: BLE001 - a timeout, or the scheduler went away
        client.close()
        raise ArgumentError(
            f"--scheduler {spec.address}: the scheduler has no workers after {connect_timeout:g} s; "
            "start some with `dask worker ADDRESS` in an environment where percopt is installed"
        ) from None
    return client


#: --scheduler kinds -> openers: ``opener(spec, connect_timeout)`` returns a :class:`SweepExecutor`.
SCHEDULERS: dict[str, Callable[[SchedulerSpec, float], SweepExecutor]] = {
    "sequential": _open_sequential,
    "local": _open_pool,
    "dask-local": _open_dask,
    "dask": _open_dask,
}


@contextlib.contextmanager
def open_executor(spec: SchedulerSpec, connect_timeout: float = 10.0) -> Iterator[SweepExecutor]:
    """Start (or connect to) the executor ``spec`` names; closed when the block ends
    (aborted, without waiting for the points in flight, when it ends by an exception).

    Raises
    ------
    ArgumentError
        A ``tcp://`` scheduler that cannot be reached, or has no worker, within
        ``connect_timeout`` seconds.
    """
    ex = SCHEDULERS[spec.kind](spec, connect_timeout)
    try:
        yield ex
    except BaseException:
        ex.close(abort=True)
        raise
    ex.close()
