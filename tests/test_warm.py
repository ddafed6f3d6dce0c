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



COVERS = """
import json, numpy as np
from percopt_cli.core.config import ExperimentConfig
from percopt_cli.imaging import warm
from percopt_cli.imaging.render import Renderer
done = warm.warm()
after = 0
for preset in warm.PRESETS:
    cfg = ExperimentConfig()
    cfg.render.difficulty = preset
    r = Renderer.from_config(cfg)
    rng = np.random.default_rng(5)
    states = np.column_stack([rng.uniform(-0.8, 0.8, (700, 2)), rng.uniform(-np.pi, np.pi, 700)])
    with warm.CompileWatch() as w:
        r.render(states, np.random.default_rng(6))  # a block large enough for the streaming stores
    after += w.result.compiled
print(json.dumps({"compiled": done.compiled, "compiled_after": after}))
"""


@pytest.mark.slow
def test_warm_compiles_every_kernel_the_presets_draw_with(tmp_path):
    res = _run(COVERS, env={"NUMBA_CACHE_DIR": str(tmp_path / "cache")})  # an empty cache: all compiled here
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["compiled"] > 0 and out["compiled_after"] == 0


def test_warm_command_refuses_arguments_in_one_line(capsys):
    assert warm.main(["--fast"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("usage: python -m percopt_cli.imaging.warm")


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
