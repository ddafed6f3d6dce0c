"""Compiling the kernels as a step of its own (percopt_cli.imaging.warm) and their portability.

numba compiles a kernel on its first call on a machine; :mod:`percopt_cli.imaging.warm`
makes that call deliberate and tells whether it compiled. The subprocess tests use their
own ``NUMBA_CACHE_DIR`` where they need a cold cache, so they neither read nor disturb the
tree's cache.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from numba import njit

from percopt_cli.core.config import load_config
from percopt_cli.imaging import warm
from percopt_cli.imaging.render import Renderer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(code: str, env: dict | None = None, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, OPENBLAS_NUM_THREADS="1", **(env or {})))


def test_compile_watch_counts_compilations_and_calls_back_once():
    @njit  # a function of this test: compiled here, whatever the cache holds
    def twice(x):
        return 2 * x

    calls = []
    with warm.CompileWatch(lambda: calls.append(1)) as w:
        assert twice(3) == 6
        assert twice(2.5) == 5.0  # a second specialization: one more compilation, no second callback
    assert w.result.compiled >= 2 and calls == [1]
    assert w.result.seconds >= 0
    with warm.CompileWatch(lambda: calls.append(2)) as w:
        assert twice(4) == 8  # compiled already
    assert w.result.compiled == 0 and calls == [1]


def test_a_job_compiles_with_the_garbage_collector_paused_and_restores_it(monkeypatch):
    import gc

    seen = []

    class Kernel:  # stands in for a kernel module's dispatcher: records the collector's state at compile time
        def compile(self, sig):
            seen.append((gc.isenabled(), sig))

    monkeypatch.setattr(warm.importlib, "import_module", lambda name: type("M", (), {"k": Kernel()}))
    job = warm.Job("some.module", "k", ("int64",))
    was = gc.isenabled()
    try:
        gc.enable()
        job.run()
        assert gc.isenabled()
        gc.disable()
        job.run()
        assert not gc.isenabled()  # a caller that had it off keeps it off
    finally:
        (gc.enable if was else gc.disable)()
    assert seen == [(False, ("int64",)), (False, ("int64",))]


def test_prepare_leaves_what_the_renderer_draws_unchanged():
    from conftest import CONFIG

    cfg = load_config(CONFIG, ["render.difficulty=realistic"])
    rng = np.random.default_rng(4)
    states = np.column_stack([rng.uniform(-0.8, 0.8, (40, 2)), rng.uniform(-np.pi, np.pi, 40)])
    a = Renderer.from_config(cfg)
    done = warm.prepare(a)
    assert done.compiled >= 0 and done.seconds > 0
    b = Renderer.from_config(cfg)
    assert np.array_equal(a.render(states, np.random.default_rng(9)), b.render(states, np.random.default_rng(9)))


def test_jobs_of_finds_the_kernels_a_pipeline_calls_without_running_them():
    from conftest import CONFIG
    from numba.extending import is_jitted

    from percopt_cli.imaging import codec, fx_kernels, kernels

    r = Renderer.from_config(load_config(CONFIG, ["render.difficulty=realistic"]))
    before = {m.__name__: {k: v for k, v in vars(m).items() if is_jitted(v)} for m in (kernels, fx_kernels, codec)}
    with warm.CompileWatch() as w:
        jobs = warm.jobs_of(r)
    assert w.result.compiled == 0  # recorded, not run: nothing compiles (or loads) whatever the cache holds
    assert {j.name for j in jobs} == {"draw_fused", "red_objects", "marked_vehicle", "trees", "bridges", "photometric",
                                      "_roundtrip"}
    assert len(jobs) == len(set(jobs)) == 7  # one specialization each
    jpeg = next(j for j in jobs if j.name == "_roundtrip")
    assert jpeg.module == "percopt_cli.imaging.codec" and len(jpeg.sig) == 7
    assert str(jpeg.sig[0]) == "array(uint8, 2d, C)" and str(jpeg.sig[2]) == "int64"
    after = {m.__name__: {k: v for k, v in vars(m).items() if is_jitted(v)} for m in (kernels, fx_kernels, codec)}
    assert after == before  # the kernels are back in their modules
    for preset in ("paper", "hard"):  # the other presets call a subset of the same specializations: no kernel compiles twice
        other = warm.jobs_of(Renderer.from_config(load_config(CONFIG, [f"render.difficulty={preset}"])))
        assert set(other) <= set(jobs), (preset, [j for j in other if j not in jobs])


def test_workers_follow_percopt_threads(monkeypatch):
    monkeypatch.setenv("PERCOPT_THREADS", "3")
    assert warm.workers() == 3
    cores = len(os.sched_getaffinity(0))
    for bad in ("0", "two", ""):
        monkeypatch.setenv("PERCOPT_THREADS", bad)
        assert warm.workers() == cores


def test_the_workers_read_a_job_list_of_plain_data_and_nothing_else():
    import json

    from numba import types

    ro = types.Array(types.float64, 2, "C", readonly=True)
    sig = (types.uint8[:, ::1], types.float32[::1, :], types.int64[:, :, :], ro, types.int64, types.boolean,
           types.float32, types.float64)
    good = warm.Job("percopt_cli.imaging.codec", "_roundtrip", sig)
    odd = warm.Job("percopt_cli.imaging.codec", "_roundtrip", (types.UniTuple(types.int64, 2),))
    line = warm._wire([good, odd])
    assert warm._unwire(line) == [good, None]  # the same numba types back; a type without a spec stays the parent's
    assert [sp[3] for sp in json.loads(line)[0][2][:4]] == ["C", "F", "A", "C"]
    for bad in ([["os", "system", []]],  # not a kernel module
                [["percopt_cli.imaging.codec", "np", []]],  # not a kernel
                [["percopt_cli.imaging.codec", "_roundtrip", [["scalar", "O"]]]],  # objects: refused
                [["percopt_cli.imaging.codec", "_roundtrip", [["scalar", "<U4"]]]],
                [["percopt_cli.imaging.codec", "_roundtrip", [["array", "<f8", 2, "K", False]]]],
                [["percopt_cli.imaging.codec", "_roundtrip", [["call", "<f8"]]]]):
        with pytest.raises(ValueError):
            warm._unwire(json.dumps(bad).encode())


TOY = """
import numpy as np
from numba import njit

@njit(cache=True)
def twice(x):
    return 2 * x

@njit(cache=True)
def total(a):
    s = 0.0
    for v in a:
        s += v
    return s
"""

SHARE = """
import json, sys
import numba, numpy as np
from numba import types
from percopt_cli.imaging import warm
if sys.argv[1] == "dead":  # workers that die at once: this process compiles everything itself
    warm._SERVE = "import sys; sys.exit(3)"
run = warm.Job.run
def slow(job):  # this process lingers after each job it compiles, so the workers (a second to start) get some
    with warm.CompileWatch() as w:
        run(job)
    if w.compiled:
        __import__("time").sleep(1.5)
warm.Job.run = slow
jobs = [warm.Job("toy", "total", (types.float64[::1],)), warm.Job("toy", "twice", (types.int64,)),
        warm.Job("toy", "twice", (types.float64,)), warm.Job("toy", "total", (types.int64[::1],))]
out = []
for _ in range(2):  # the second time, every job comes from the cache
    done = warm.compile_jobs(jobs, processes=3)
    out.append({"compiled": done.compiled, "by_workers": done.by_workers, "processes": done.processes})
import toy
assert toy.twice(3) == 6 and toy.total(np.arange(4.0)) == 6.0
with warm.CompileWatch() as w:
    toy.twice(2.5), toy.total(np.arange(3))
out.append({"compiled_after": w.result.compiled, "signatures": sum(len(f.signatures) for f in (toy.twice, toy.total))})
print(json.dumps(out))
"""


@pytest.mark.parametrize("workers", ["alive", "dead"])
def test_compile_jobs_shares_the_jobs_with_worker_processes(tmp_path, workers):
    (tmp_path / "toy.py").write_text(TOY)
    res = subprocess.run([sys.executable, "-c", SHARE, workers], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, OPENBLAS_NUM_THREADS="1", NUMBA_CACHE_DIR=str(tmp_path / "cache"),
                                  PYTHONPATH=str(tmp_path)))  # (the workers find toy.py on PYTHONPATH too)
    assert res.returncode == 0, res.stderr[-2000:]
    first, second, after = json.loads(res.stdout.strip().splitlines()[-1])
    assert first["compiled"] >= 4  # every job compiled once, somewhere
    if workers == "alive":
        assert first["by_workers"] >= 1 and first["processes"] >= 2  # the workers took some
    else:
        assert first["by_workers"] == 0 and first["processes"] == 1  # this process took them all
    assert second == {"compiled": 0, "by_workers": 0, "processes": 1}  # loaded from the cache, no worker started
    assert after == {"compiled_after": 0, "signatures": 4}  # all four are loaded in the parent


def test_ending_a_dead_worker_with_input_still_buffered_for_it_raises_nothing(monkeypatch):
    monkeypatch.setattr(warm, "_SERVE", "import sys; sys.exit(3)")  # a worker that dies at once
    pool = warm._Workers(1)
    proc = pool.procs[0]
    assert proc.wait(timeout=60) == 3
    proc.stdin.write(b"x" * 100)  # buffered: closing the pipe flushes it to a reader that is gone (EPIPE)
    pool.terminate()
    assert proc.stdin.closed and proc.stdout.closed


ENTRY_POINTS = """
import json
import numpy as np
from percopt_cli.core.config import ExperimentConfig
from percopt_cli.imaging import codec, fx_kernels, kernels, warm
from percopt_cli.imaging.render import Renderer
done = warm.warm(processes=2)
entry = {"kernels": ["draw_fused"], "codec": ["_roundtrip"],
         "fx_kernels": ["red_objects", "marked_vehicle", "trees", "bridges", "photometric"]}
mods = {"kernels": kernels, "codec": codec, "fx_kernels": fx_kernels}
missing = {m: [f for f in fs if not getattr(mods[m], f).signatures] for m, fs in entry.items()}
# afterwards nothing a preset draws compiles: clean images, blocks of any size (one object
# of a kind, one image), other seeds
with warm.CompileWatch() as w:
    for preset in warm.PRESETS:
        cfg = ExperimentConfig()
        cfg.render.difficulty = preset
        r = Renderer.from_config(cfg)
        rng = np.random.default_rng(8)
        states = np.column_stack([rng.uniform(-0.9, 0.9, (1500, 2)), rng.uniform(-np.pi, np.pi, 1500)])
        r.render(states[:3])
        for n in (1, 2, 3, 5, 13):
            for seed in range(4):
                r.render(states[:n], np.random.default_rng(seed))
        r.render(states, np.random.default_rng(5), out=np.empty((1500,) + r.image_shape, np.uint8))
print(json.dumps({"missing": missing, "compiled_after": w.result.compiled, "by_workers": done.by_workers,
                  "processes": done.processes}))
"""


@pytest.mark.slow
def test_warm_compiles_every_kernel_the_presets_call_in_two_processes(tmp_path):
    res = _run(ENTRY_POINTS, env={"NUMBA_CACHE_DIR": str(tmp_path / "cache")})  # an empty cache: all compiled here
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["missing"] == {"kernels": [], "codec": [], "fx_kernels": []}  # loaded in the parent at the end
    assert out["compiled_after"] == 0
    assert out["processes"] == 2 and out["by_workers"] > 0


@pytest.mark.slow
def test_gen_data_shows_the_compile_step_only_with_a_cold_cache(tmp_path):
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    cmd = [sys.executable, "-m", "percopt_cli", "gen-data", "configs/paper.yaml", "--n", "60", "--threads", "1"]
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), OPENBLAS_NUM_THREADS="1")
    first = subprocess.run(cmd + ["--out", str(tmp_path / "a")], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=600)
    assert first.returncode == 0, first.stderr[-2000:]
    assert "compiled kernels in" in first.stderr and "first use on this machine" in first.stderr
    second = subprocess.run(cmd + ["--out", str(tmp_path / "b")], cwd=ROOT, env=env, capture_output=True, text=True,
                            timeout=600)
    assert second.returncode == 0, second.stderr[-2000:]
    assert "compil" not in second.stderr  # every kernel from the cache: no step shown
    for d in ("a", "b"):
        assert "60 images" in (first if d == "a" else second).stdout
    assert (tmp_path / "a" / "images-00000.npy").read_bytes() == (tmp_path / "b" / "images-00000.npy").read_bytes()


PORTABLE = """
import hashlib, numpy as np
from percopt_cli.core.config import ExperimentConfig
from percopt_cli.imaging.render import Renderer
out = []
for preset in ("paper", "realistic", "hard"):
    cfg = ExperimentConfig()
    cfg.render.difficulty = preset
    rng = np.random.default_rng(2)
    states = np.column_stack([rng.uniform(-0.8, 0.8, (300, 2)), rng.uniform(-np.pi, np.pi, 300)])
    out.append(hashlib.sha256(Renderer.from_config(cfg).render(states, np.random.default_rng(3)).tobytes()).hexdigest())
print(" ".join(out))
"""


@pytest.mark.slow
def test_the_kernels_compiled_for_baseline_x86_64_draw_the_same_bytes(tmp_path):
    """Portable code: compiled for the oldest x86-64 (SSE2 only; no AVX), the presets draw the same bytes."""
    import platform

    if platform.machine() not in ("x86_64", "AMD64"):  # pragma: no cover - the CI machines are x86-64
        pytest.skip("x86-64 only")
    host = _run(PORTABLE)
    assert host.returncode == 0, host.stderr[-2000:]
    (tmp_path / "c").mkdir()
    base = _run(PORTABLE, env={"NUMBA_CPU_NAME": "x86-64", "NUMBA_CPU_FEATURES": "", "NUMBA_CACHE_DIR": str(tmp_path / "c")},
                timeout=900)
    assert base.returncode == 0, base.stderr[-2000:]
    assert host.stdout.split() == base.stdout.split()


@pytest.mark.slow
def test_an_interrupted_warm_up_says_so_in_one_line_and_ends_its_workers(tmp_path):
    import signal
    import time
    from pathlib import Path

    if not Path("/proc/self/environ").exists():  # pragma: no cover - the CI machines are Linux
        pytest.skip("needs /proc")
    cache = str(tmp_path / "cache")
    proc = subprocess.Popen([sys.executable, "-m", "percopt_cli.imaging.warm"], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=dict(os.environ, NUMBA_CACHE_DIR=cache, PERCOPT_THREADS="2", OPENBLAS_NUM_THREADS="1"),
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # (Ctrl-C's disposition)

    def workers() -> list[int]:  # processes that run with this test's cache folder: the warm-up's workers
        found = []
        for d in Path("/proc").iterdir():
            try:
                if d.name.isdigit() and int(d.name) != proc.pid and cache.encode() in (d / "environ").read_bytes():
                    found.append(int(d.name))
            except OSError:
                pass
        return found

    deadline = time.monotonic() + 60
    while not workers() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert workers(), "no worker process started"
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (out, err)
    assert err.strip().splitlines() == ["interrupted: the kernels not compiled yet compile on first use"]
    time.sleep(0.5)
    assert workers() == []


def _qsort_calling(callback) -> None:
    """libc's qsort of two ints with ``callback`` as its comparison: Python called back from C (as LLVM calls llvmlite's cache)."""
    import ctypes
    import ctypes.util

    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    cmp = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int))

    def compare(a, b) -> int:
        callback()
        return a[0] - b[0]

    keep = cmp(compare)
    arr = (ctypes.c_int * 2)(2, 1)
    libc.qsort(arr, 2, ctypes.sizeof(ctypes.c_int), keep)


def test_ctrl_c_that_a_c_callback_swallows_is_raised_after_the_job(monkeypatch):
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers are set in the main thread")
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # (a test runner's worker may ignore SIGINT)
    try:
        _swallowed_ctrl_c_is_raised_after_the_job(monkeypatch)
    finally:
        signal.signal(signal.SIGINT, previous)


def _swallowed_ctrl_c_is_raised_after_the_job(monkeypatch) -> None:
    import signal

    dropped: list[BaseException] = []
    monkeypatch.setattr(sys, "unraisablehook", lambda info: dropped.append(info.exc_value))

    def ctrl_c() -> None:
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(1000):  # the handler runs at the next bytecode, inside the callback
            pass

    _qsort_calling(ctrl_c)  # the reference: without the guard, the KeyboardInterrupt is dropped (and only reported)
    assert len(dropped) == 1 and isinstance(dropped[0], KeyboardInterrupt)
    hook = sys.unraisablehook
    with pytest.raises(KeyboardInterrupt):
        with warm._CtrlC() as guard:
            _qsort_calling(ctrl_c)  # dropped again inside the callback ...
            assert guard.hit
            guard.check()  # ... and raised here, after the job
    assert len(dropped) == 1  # the dropped one was not reported
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler and sys.unraisablehook is hook
    with warm._CtrlC() as guard:  # no Ctrl-C: nothing raised
        _qsort_calling(lambda: None)
        guard.check()
    assert not guard.hit
