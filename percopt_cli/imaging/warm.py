"""Compile the renderer's kernels once, as a step of its own: ``python -m percopt_cli.imaging.warm``.

numba compiles each kernel (:mod:`.kernels`, :mod:`.fx_kernels`) on its
first call on a machine and caches the machine code on disk (``cache=True``); later
processes load it in about a second. Where the cache goes is numba's choice: the
``__pycache__`` folder beside each module, numba's user cache directory when that folder
is not writable (a system-wide ``pip install``), or ``NUMBA_CACHE_DIR`` when it is set.
The cache is per source tree and per CPU, and a changed module is compiled again.

This module makes the first call deliberate, so that no timed work pays for it, and
spreads it over the machine's cores:

* :func:`jobs_of` finds which kernels a renderer's pipeline calls, and with which argument
  types, without running them: it draws a block of images with every kernel of the three
  modules replaced by a recorder of its argument types (:func:`numba.typeof`). Each
  distinct call is a :class:`Job`.
* :func:`compile_jobs` compiles (or loads) the jobs with numba's public
  ``Dispatcher.compile(signature)``, slowest first (:data:`SLOWEST_FIRST`). It loads them
  in this process until one needs compiling; then it starts :func:`workers` - 1 more
  processes (:class:`_Workers`), and each process (this one too) takes the next job from a
  shared counter until none is left. The workers write numba's cache, and this process
  loads what they compiled from it at the end. numba compiles on one core per process, so
  on 2 cores this about halves the first use (``make install``'s step: 13.8 against 26.4 s on the
  2-core AMD EPYC, medians; benchmarks/bench_compile.py), and with as
  many cores as kernels it is the slowest kernel's compile (the JPEG codec's, 6-7 s). The
  work itself is not less: the CPU time is that of one process, plus each worker's start.
* :func:`warm` does this for every preset (:data:`PRESETS`); ``make install`` runs it.
  :func:`prepare` does it for one renderer's pipeline (a configuration with effects
  switched on or off beyond the presets may need more); ``percopt gen-data``,
  ``simulate``, ``train`` and ``evaluate`` call it before they start their clocks.
* :class:`CompileWatch` tells whether, and for how long, numba compiled inside a block of
  work (numba's documented event API, :mod:`numba.core.event`: one ``numba:compile``
  event per compilation), so that the CLI shows "compiling kernels (first use on this
  machine)" only when it happens.

The recorders are swapped into the kernel modules only while :func:`jobs_of` draws, in
this thread: do not draw images in another thread at the same time. Nothing here prints
except :func:`main`.
"""

from __future__ import annotations

import gc
import importlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numba
import numpy as np
from numba.core import event
from numba.extending import is_jitted

__all__ = ["PRESETS", "WARM_IMAGES", "KERNEL_MODULES", "SLOWEST_FIRST", "CompileWatch", "Job", "Warmed",
           "compile_jobs", "jobs_of", "prepare", "warm", "workers", "main"]

PRESETS = ("paper", "realistic", "hard")
"""The presets whose kernels :func:`warm` compiles (``render.difficulty``)."""

WARM_IMAGES = 256
"""Images drawn per pipeline: enough that every effect's kernel runs (an occlusion bridge
has probability 0.05 per image; the draws are seeded, so the same kernels run every time)."""

KERNEL_MODULES = ("percopt_cli.imaging.kernels", "percopt_cli.imaging.fx_kernels")
"""The modules whose compiled kernels the renderer calls."""

SLOWEST_FIRST = ("red_objects", "marked_vehicle", "draw_fused", "photometric", "bridges", "trees")
"""Kernels by first-use compile time, longest first (about 6.5, 3.3, 2.9, 2.0, 1.1, 1.0 and 0.6 s
here, numba 0.68, AMD EPYC); others come after them. Starting the longest first keeps the
processes of :func:`compile_jobs` finishing together."""


@dataclass(frozen=True)
class Warmed:
    """What a warm-up did: ``compiled`` numba compilations (0: every kernel came from the cache) in ``seconds``.

    ``by_workers`` of them ran in worker processes (:func:`compile_jobs`), in ``processes`` processes in all.
    """

    compiled: int
    seconds: float
    by_workers: int = 0
    processes: int = 1


class CompileWatch(event.Listener):
    """Count the numba compilations inside a ``with`` block; ``on_first()`` is called when the first one starts.

    Nested compilations (a kernel's helpers, numba's own implementations) are counted too.
    After the block, :attr:`result` holds the count and the block's wall time.
    """

    def __init__(self, on_first: Callable[[], None] | None = None) -> None:
        self._on_first = on_first
        self.compiled = 0
        self.result: Warmed | None = None

    def on_start(self, ev: event.Event) -> None:
        self.compiled += 1
        if self.compiled == 1 and self._on_first is not None:
            self._on_first()

    def on_end(self, ev: event.Event) -> None:
        pass

    def __enter__(self) -> CompileWatch:
        self._t0 = time.perf_counter()
        event.register("numba:compile", self)
        return self

    def __exit__(self, *exc) -> None:
        event.unregister("numba:compile", self)
        self.result = Warmed(self.compiled, time.perf_counter() - self._t0)


@dataclass(frozen=True)
class Job:
    """One specialization of a kernel: ``module.name`` for the argument types ``sig`` (numba types)."""

    module: str
    name: str
    sig: tuple

    def run(self) -> None:
        """Compile the specialization, or load it from numba's cache (``Dispatcher.compile``), with :func:`_gc_paused`."""
        with _gc_paused():
            getattr(importlib.import_module(self.module), self.name).compile(self.sig)


@contextmanager
def _gc_paused() -> Iterator[None]:
    """Python's cyclic garbage collector off within the block (as it was before, after it).

    numba's compiler makes and drops millions of small objects (its IR inliner deep-copies
    each inlined helper's IR), and the collector's passes over them are a tenth of a
    kernel's compile time. What they would free is freed by reference counting anyway,
    or by the first collection after the block.
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


class _CtrlC:
    """Ctrl-C while numba compiles: raised where it lands, and raised again after the job where numba swallowed it.

    LLVM calls back into Python while it compiles (llvmlite's object cache, a ctypes
    callback), and a KeyboardInterrupt raised inside a ctypes callback is only printed
    ("Exception ignored ...") and dropped: the compile would go on and the warm-up end
    as if nothing had happened. Within the block, SIGINT raises KeyboardInterrupt as usual
    and also sets :attr:`hit`; :meth:`check` (after each job) raises it again, and the
    dropped one is not printed. Only in the main thread and only over Python's own
    handler: a caller's handler (a trainer's, which defers Ctrl-C) is left alone.
    """

    def __init__(self) -> None:
        self.hit = False
        self._on = False

    def __enter__(self) -> _CtrlC:
        self._on = (threading.current_thread() is threading.main_thread()
                    and signal.getsignal(signal.SIGINT) is signal.default_int_handler)
        if self._on:
            self._hook = sys.unraisablehook
            signal.signal(signal.SIGINT, self._handler)
            sys.unraisablehook = self._unraisable
        return self

    def _handler(self, signum: int, frame: Any) -> None:
        self.hit = True
        raise KeyboardInterrupt

    def _unraisable(self, info: Any) -> None:
        if not (self.hit and isinstance(info.exc_value, KeyboardInterrupt)):
            self._hook(info)

    def check(self) -> None:
        """Raise KeyboardInterrupt if Ctrl-C came within the block (it may have been swallowed)."""
        if self.hit:
            raise KeyboardInterrupt

    def __exit__(self, *exc: Any) -> None:
        if self._on:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            sys.unraisablehook = self._hook


def _slowest_first(job: Job) -> int:
    return SLOWEST_FIRST.index(job.name) if job.name in SLOWEST_FIRST else len(SLOWEST_FIRST)


@contextmanager
def _recording() -> Iterator[list[Job]]:
    """Within the block, every kernel of :data:`KERNEL_MODULES` appends its call's :class:`Job` to the list yielded, instead of running."""
    jobs: list[Job] = []
    swapped: list[tuple[Any, str, Any]] = []
    for name in KERNEL_MODULES:
        mod = importlib.import_module(name)
        swapped += [(mod, k, v) for k, v in vars(mod).items() if is_jitted(v) and v.py_func.__module__ == name]

    def recorder(module: str, name: str) -> Callable[..., None]:
        def record(*args: Any) -> None:
            job = Job(module, name, tuple(numba.typeof(a) for a in args))
            if job not in jobs:
                jobs.append(job)

        return record

    try:
        for mod, k, _ in swapped:
            setattr(mod, k, recorder(mod.__name__, k))
        yield jobs
    finally:
        for mod, k, v in swapped:
            setattr(mod, k, v)


def _states(renderer, n: int) -> np.ndarray:
    """``n`` seeded states spread over the camera view (positions and headings)."""
    a0, a1, b0, b1 = renderer.camera.bounds
    rng = np.random.default_rng(0)
    return np.column_stack([rng.uniform(a0, a1, n), rng.uniform(b0, b1, n), rng.uniform(-np.pi, np.pi, n)])


def jobs_of(renderer, n: int = WARM_IMAGES) -> list[Job]:
    """The kernel calls of drawing ``n`` seeded images with ``renderer``, found without running (or compiling) a kernel.

    The images drawn are thrown away (the kernels do not run, so they are not images), and
    the renderer's state is unchanged: nothing the caller draws afterwards changes.
    """
    with _recording() as jobs:
        renderer.render(_states(renderer, n), np.random.default_rng(1))
    return jobs


def workers() -> int:
    """Processes to compile in: the CLI's ``--threads`` (``PERCOPT_THREADS``), else the cores this process may use."""
    given = os.environ.get("PERCOPT_THREADS", "")
    if given.isdigit() and int(given) > 0:
        return int(given)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


_SERVE = "from percopt_cli.imaging.warm import _serve; _serve()"

_LAYOUTS = ("C", "F", "A")


def _prototype(spec: list) -> Any:
    """A numpy value whose :func:`numba.typeof` is the argument type ``spec`` describes (ValueError: not a spec).

    ``["scalar", dtype]`` or ``["array", dtype, ndim, layout, readonly]``, ``dtype`` a numpy
    dtype string of a boolean, integer or float kind: plain data, so a job list can cross a
    pipe as JSON and a worker builds nothing but numpy arrays from it.
    """
    kind, dt = spec[0], np.dtype(str(spec[1]))
    if dt.kind not in "biuf":
        raise ValueError(f"not a numeric dtype: {spec[1]!r}")
    if kind == "scalar" and len(spec) == 2:
        return np.zeros((), dt)[()]
    if kind != "array" or len(spec) != 5 or spec[3] not in _LAYOUTS or not 0 <= int(spec[2]) <= 8:
        raise ValueError(f"not an argument spec: {spec!r}")
    ndim, layout = int(spec[2]), spec[3]
    if layout == "C" or ndim == 0:
        a = np.zeros((1,) * ndim, dt)
    elif layout == "F":
        a = np.zeros((2,) * ndim, dt, order="F")
    else:
        a = np.zeros((1,) * (ndim - 1) + (3,), dt)[..., ::2]
    a.setflags(write=not spec[4])
    return a


def _spec(t: Any) -> list | None:
    """The plain-data description of the numba type ``t`` (:func:`_prototype` gives it back), or None if it has none."""
    if isinstance(t, numba.types.Array):
        spec = ["array", str(t.dtype), t.ndim, t.layout, not t.mutable]
    elif isinstance(t, (numba.types.Number, numba.types.Boolean)):
        spec = ["scalar", str(t)]
    else:
        return None
    try:
        return spec if numba.typeof(_prototype(spec)) == t else None
    except (TypeError, ValueError):
        return None


def _wire(jobs: list[Job]) -> bytes:
    """The job list as one JSON line; a job with an argument type that has no spec is sent as null (the parent's)."""
    out = []
    for job in jobs:
        specs = [_spec(t) for t in job.sig]
        out.append(None if any(sp is None for sp in specs) else [job.module, job.name, specs])
    return json.dumps(out).encode() + b"\n"


def _unwire(line: bytes, modules: tuple[str, ...] = KERNEL_MODULES) -> list[Job | None]:
    """The job list a worker reads (ValueError: anything but compiled functions of ``modules`` and argument specs)."""
    jobs: list[Job | None] = []
    for item in json.loads(line):
        if item is None:
            jobs.append(None)
            continue
        module, name, specs = item
        if module not in modules or not is_jitted(getattr(importlib.import_module(module), str(name), None)):
            raise ValueError(f"not a kernel: {module}.{name}")
        jobs.append(Job(module, name, tuple(numba.typeof(_prototype(sp)) for sp in specs)))
    return jobs


def _serve() -> None:
    """A worker process of :class:`_Workers`: compile the jobs the parent hands out, one at a time, over stdin and stdout.

    It reads the job list (one JSON line, :func:`_unwire`), then asks for a job ("next"),
    compiles the index it gets back and asks again, until it gets -1; then it reports its
    compilations ("done N"). A job sent as null is skipped (the parent compiles it).
    Before the list comes it imports the kernel modules and compiles a trivial function,
    so that numba's one-off set-up is done while the parent is still finding the jobs. An
    empty list: nothing to do.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it ends the workers
    modules = tuple(sys.argv[1:]) or KERNEL_MODULES  # the modules the parent named when it started this process
    for name in modules:
        importlib.import_module(name)
    numba.njit(lambda x: x + 1)(1)
    inp = sys.stdin.buffer
    jobs = _unwire(inp.readline(), modules)
    if not jobs:
        return
    with CompileWatch() as watch:
        while True:
            print("next", flush=True)
            i = int(inp.readline())
            if i < 0:
                break
            if jobs[i] is not None:
                jobs[i].run()
    print(f"done {watch.compiled}", flush=True)


class _Workers:
    """``n`` processes (``python -c``, :func:`_serve`) that compile jobs beside this one; started at once, fed by :meth:`go`.

    Plain subprocesses rather than :mod:`multiprocessing`: its portable start method
    (spawn) imports the caller's ``__main__`` again in every child, which runs a user's
    unguarded script twice. One thread per worker hands out the jobs: the next index of
    the list, shared with this process (:meth:`take`), so each process takes the next job
    as soon as it is free.
    """

    def __init__(self, n: int, modules: tuple[str, ...] = KERNEL_MODULES) -> None:
        """``modules``: the only modules whose functions a worker will compile (they import them at start)."""
        root = str(Path(__file__).resolve().parents[2])  # this source tree: numba's cache is per source file
        path = os.pathsep.join([root] + [q for q in os.environ.get("PYTHONPATH", "").split(os.pathsep) if q])
        self.procs = [subprocess.Popen([sys.executable, "-c", _SERVE, *modules], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                       stderr=subprocess.DEVNULL, env=dict(os.environ, PYTHONPATH=path),
                                       start_new_session=True) for _ in range(n)]
        self.lock = threading.Lock()
        self.next = self.total = self.compiled = 0
        self.threads: list[threading.Thread] = []

    def take(self) -> int | None:
        """The next job's index (None when every job is taken)."""
        with self.lock:
            if self.next >= self.total:
                return None
            self.next += 1
            return self.next - 1

    def go(self, jobs: list[Job] | None, start: int = 0) -> None:
        """Let the workers compile ``jobs[start:]`` (None: nothing; they exit)."""
        with self.lock:
            self.next, self.total = start, len(jobs or ())
        data = _wire(list(jobs or ()))
        for proc in self.procs:
            self.threads.append(threading.Thread(target=self._feed, args=(proc, data), daemon=True))
            self.threads[-1].start()

    def _feed(self, proc: subprocess.Popen, data: bytes) -> None:
        try:
            proc.stdin.write(data)
            proc.stdin.flush()
            for line in proc.stdout:
                word, _, value = line.decode().partition(" ")
                if word.strip() == "next":
                    i = self.take()
                    proc.stdin.write(b"%d\n" % (-1 if i is None else i))
                    proc.stdin.flush()
                elif word == "done":
                    with self.lock:
                        self.compiled += int(value)
        except (OSError, ValueError):  # a worker that died: its job is left to the parent's final loads
            pass

    def close(self) -> int:
        """Wait for the workers to finish; their compilations."""
        for thread in self.threads:
            thread.join()
        for proc in self.procs:
            proc.wait()
        return self.compiled

    def terminate(self) -> None:
        """Stop every worker still running (an interrupted warm-up); a partly compiled kernel is not cached."""
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            for stream in (proc.stdin, proc.stdout):
                try:
                    stream.close()
                except OSError:  # a dead worker's stdin: what was still buffered for it cannot be flushed
                    pass


def compile_jobs(jobs: list[Job], on_compile: Callable[[], None] | None = None, processes: int | None = None,
                 started: _Workers | None = None) -> Warmed:
    """Compile or load every job, in up to ``processes`` processes (default :func:`workers`) once one needs compiling.

    ``on_compile()`` is called when the first compilation starts (not at all when every
    job comes from numba's cache). ``started``: workers started already (by :func:`warm`);
    otherwise they start when the first compilation does. On return every job is loaded in
    this process. A worker that fails or is stopped leaves its jobs to this process's final
    loads, which compile whatever the cache does not hold.
    """
    order = sorted(dict.fromkeys(jobs), key=_slowest_first)
    extra = min(processes or workers(), len(order)) - 1
    pool = started
    at = [0]  # the job this process is on (read by first())

    def first() -> None:
        nonlocal pool
        if on_compile is not None:
            on_compile()
        if pool is None and extra > 0:
            pool = _Workers(extra, tuple(dict.fromkeys((*KERNEL_MODULES, *(job.module for job in order)))))
        if pool is not None:
            pool.go(order, at[0] + 1)  # the job this process compiles now is taken

    t0 = time.perf_counter()
    try:
        with CompileWatch(first) as watch, _CtrlC() as ctrl_c:
            for k, job in enumerate(order):
                at[0] = k
                job.run()
                ctrl_c.check()
                if pool is not None and watch.compiled:
                    break  # the workers have started on the jobs after this one
            more = 0
            if pool is not None and not watch.compiled:
                pool.go(None)
            elif pool is not None:
                while (k := pool.take()) is not None:
                    order[k].run()
                    ctrl_c.check()
                more = pool.close()
                for job in order:  # load what the workers compiled (from the cache: nothing compiles)
                    job.run()
                    ctrl_c.check()
    finally:
        if pool is not None:
            pool.terminate()
    return Warmed(watch.compiled + more, time.perf_counter() - t0, more, 1 + (len(pool.procs) if more else 0))


def prepare(renderer, on_compile: Callable[[], None] | None = None, n: int = WARM_IMAGES) -> Warmed:
    """Compile (or load from numba's cache) the kernels of ``renderer``'s pipeline: :func:`compile_jobs` of :func:`jobs_of`.

    Nothing the caller draws afterwards changes. ``on_compile()`` is called when the first
    compilation starts (not at all when every kernel is in the cache).
    """
    t0 = time.perf_counter()
    done = compile_jobs(jobs_of(renderer, n), on_compile)
    return replace(done, seconds=time.perf_counter() - t0)


def warm(presets: tuple[str, ...] = PRESETS, on_compile: Callable[[], None] | None = None,
         processes: int | None = None) -> Warmed:
    """:func:`compile_jobs` for the default experiment at each of ``presets``: every kernel they use, compiled once."""
    from percopt_cli.core.config import ExperimentConfig
    from percopt_cli.imaging.render import Renderer

    t0 = time.perf_counter()
    extra = min(processes or workers(), len(SLOWEST_FIRST)) - 1  # (no more processes than the presets' kernels)
    pool = _Workers(extra) if extra > 0 else None  # they start while the jobs are found (usually a cold cache here)
    try:
        jobs: list[Job] = []
        for preset in presets:
            cfg = ExperimentConfig()
            cfg.render.difficulty = preset
            jobs += jobs_of(Renderer.from_config(cfg))
        done = compile_jobs(jobs, on_compile, processes, started=pool)
    finally:
        if pool is not None:
            pool.terminate()
    return replace(done, seconds=time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    """``python -m percopt_cli.imaging.warm``: compile the kernels of every preset, saying how long it took."""
    args = sys.argv[1:] if argv is None else argv
    if args:
        print("usage: python -m percopt_cli.imaging.warm  (compiles the renderer's kernels for "
              + ", ".join(PRESETS) + ")", file=sys.stderr)
        return 2

    def started() -> None:
        print("compiling the renderer's kernels (first use on this machine) ...", flush=True)

    try:
        done = warm(on_compile=started)
    except KeyboardInterrupt:  # the workers are ended; what they finished is cached, the rest compiles on first use
        print("interrupted: the kernels not compiled yet compile on first use", file=sys.stderr)
        return 130
    if done.compiled:
        print(f"compiled the kernels of the {', '.join(PRESETS)} presets in {done.seconds:.1f} s "
              f"({done.compiled} numba compilations in {done.processes} process(es)); later runs load them "
              "from numba's cache")
    else:
        print(f"the kernels of the {', '.join(PRESETS)} presets are compiled already "
              f"(loaded from numba's cache in {done.seconds:.1f} s)")
    return 0


if __name__ == "__main__":
    code = main()
    if code == 130:
        # Interrupted: a second Ctrl-C is ignored, and the process exits with the code now. At
        # its normal exit CPython sometimes kills itself with SIGINT after a KeyboardInterrupt
        # that was caught (6 of 34 Ctrl-Cs in the first 2.5 s of a warm-up; strace: kill(self,
        # SIGINT) after finalizing), which a caller reads as "killed", not 130.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    raise SystemExit(code)
