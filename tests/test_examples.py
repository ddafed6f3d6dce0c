"""examples/ run as a user runs them (small sizes: PERCOPT_EXAMPLE_SMALL=1), and the API they use."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(script, tmp_path):
    env = dict(os.environ, PERCOPT_EXAMPLE_SMALL="1", PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, str(script), str(tmp_path / "out")], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Traceback" not in r.stderr


def test_the_api_matches_the_modules_it_wraps():
    """pc.simulate is run_experiment on the built experiment; figures are Figures; nothing heavy loads."""
    code = ("import sys, percopt_cli as pc\n"
            "cfg = pc.load_config(None, ['simulation.horizon=10', 'simulation.episodes=2'])\n"
            "run = pc.simulate(cfg)\n"
            "rep = pc.bounds(cfg, derive=True, log=run, variant='corrected')\n"
            "print(rep.variants['corrected'].rho is not None, 'torch' in sys.modules, 'numba' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["True", "False", "False"]
    import percopt_cli as pc
    from percopt_cli.runs.simulate import run_experiment

    cfg = pc.load_config(None, ["simulation.horizon=10", "simulation.episodes=2"])
    a, b = pc.simulate(cfg), run_experiment(cfg)
    np.testing.assert_array_equal(a.perception.x, b.perception.x)
    from matplotlib.figure import Figure

    assert isinstance(pc.error_figure(a), Figure) and isinstance(pc.trajectory_figure(a, cfg), Figure)
    imgs = pc.render(cfg, np.array([[0.0, -0.14, 0.3]]), seed=1)
    assert imgs.shape == (1, 64, 64, 3) and imgs.dtype == np.uint8
