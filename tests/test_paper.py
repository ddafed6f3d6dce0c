"""`make paper` (scripts/paper.sh): configs/paper.yaml holds Sec. 5 as printed, and the pipeline
writes Fig. 2, Fig. 3 and the Theorem 1 table (run here at a tiny size)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from percopt_cli.core.config import load_config

ROOT = Path(__file__).resolve().parents[1]


def test_the_paper_config_is_section_5_as_printed():
    cfg = load_config(ROOT / "configs" / "paper.yaml")
    assert cfg.cost.phi.kind == "zero"
    assert (cfg.cost.lambda0, cfg.cost.gamma) == (1.0, 0.1)  # lambda_k = 1 / exp(0.1 k)
    assert cfg.cost.units == cfg.camera.size / cfg.camera.extent == 32.0  # stated in image pixels
    assert cfg.dataset.n == 94_500 and cfg.camera.size == 64
    assert cfg.model.preset == "paper" and cfg.perception.kind == "network"
    assert len(cfg.scene.waypoints) == 5 and [o.name for o in cfg.scene.obstacles][:2] == ["island", "parked"]


def test_the_printed_lambda_works_in_pixels(tmp_path):
    """With the perfect state, the printed lambda_k in pixels: no fault, the first input is the
    tracking step; in metres (units 1) the same lambda_k throws the first input far."""
    from percopt_cli.perception.estimators import ExactEstimator
    from percopt_cli.runs.simulate import simulate

    start = np.array([-0.87, -0.14])
    jumps = {}
    for units in (1.0, 32.0):
        cfg = load_config(ROOT / "configs" / "paper.yaml", [f"cost.units={units}", "simulation.episodes=3"])
        tr = simulate(cfg, ExactEstimator())
        jumps[units] = float(np.linalg.norm(tr.u[:, 0] - start, axis=1).max())
        if units == 32.0:
            assert not tr.fault.any() and np.nanmin(tr.clearance) > 0
            ends = [120 * (j + 1) - 1 for j in range(5)]  # each waypoint reached by the end of its period
            wp = np.asarray(cfg.scene.waypoints)
            assert max(np.linalg.norm(tr.r[:, k] - wp[j], axis=1).max() for j, k in enumerate(ends)) < 0.03
    eta_step = 0.05 * np.linalg.norm(np.asarray(load_config(None).scene.waypoints[0]) - start)
    assert jumps[32.0] < 1.2 * eta_step  # the tracking step eta |r - r_d| and a little barrier
    assert jumps[1.0] > 0.5  # metres: the barrier's first push is half a metre or more


@pytest.mark.slow
def test_the_pipeline_writes_the_figures_and_the_theorem_table(tmp_path):
    out = tmp_path / "paper-out"
    env = dict(os.environ, PERCOPT=f"{sys.executable} -m percopt_cli", PAPER_THREADS="1")
    res = subprocess.run(
        ["bash", str(ROOT / "scripts" / "paper.sh"), str(out), "300", "2s", "--set", "simulation.horizon=20",
         "--set", "train.split=[0.1, 0.1, 0.1]", "--set", "train.delta=0.2"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    for name in ("fig2-trajectories.png", "fig3-tracking-error.png", "theorem1-bound.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 200, name
    table = json.loads((out / "theorem1.json").read_text())
    assert {"printed", "corrected", "tight", "constants", "log"} <= set(table)
    assert table["constants"]["eps"]["value"] > 0  # the trained model's eps_hat
    assert "Theorem 1" in (out / "theorem1.txt").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["loops"]) == {"perception", "oracle"} and summary["samples"] == 21
    assert (out / "work" / "run" / "run.mcap").is_file() and (out / "work" / "model" / "train.mcap").is_file()
