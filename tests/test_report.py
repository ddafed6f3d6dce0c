"""summary.json against independent numpy, and the Fig. 2 / Fig. 3 analogues."""

from __future__ import annotations

import json

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from test_runlog import K1, synthetic_run

from percopt_cli.io.runlog import read_run, write_run
from percopt_cli.runs.experiment import Experiment
from percopt_cli.runs.report import error_figure, obstacle_labels, save_figure, summarize, trajectory_figure


@pytest.fixture(scope="module")
def synth():
    return synthetic_run()


def test_summary_matches_independent_numpy(synth):
    run, cfg = synth
    s = summarize(run)
    json.dumps(s, allow_nan=False)  # JSON-safe
    assert s["episodes"] == 3 and s["samples"] == K1
    assert s["obstacles"] == ["island", "parked", "workspace"]
    tr = run.perception
    for e in range(3):
        ep = s["loops"]["perception"]["episodes"][e]
        alive = tr.alive[e]
        last = np.nonzero(alive)[0].max()
        z = tr.z_norm[e][alive]
        err = tr.r_err[e][alive]
        assert ep["samples"] == alive.sum()
        assert ep["final_z"] == pytest.approx(z[-1], rel=1e-15)
        assert ep["final_z"] == pytest.approx(tr.z_norm[e, last], rel=1e-15)
        assert ep["max_z"] == pytest.approx(z.max(), rel=1e-15)
        assert ep["r_err"]["mean"] == pytest.approx(err.sum() / err.size, rel=1e-12)
        assert ep["r_err"]["rms"] == pytest.approx(np.sqrt((err ** 2).sum() / err.size), rel=1e-12)
        assert ep["r_err"]["max"] == pytest.approx(err.max(), rel=1e-15)
        perr = np.hypot(*(tr.x_hat[e] - tr.r[e])[alive].T)
        assert ep["perception_error"]["max"] == pytest.approx(perr.max(), rel=1e-12)
        for j, name in enumerate(s["obstacles"]):
            assert ep["min_clearance"][name] == pytest.approx(tr.clearance[e, alive, j].min(), rel=1e-15)
        assert ep["faults"] == int(np.count_nonzero(tr.fault[e] & alive))
        assert ep["status"] == tr.status[e]
        # Waypoint index = k // 7 in the synthetic run: switches at samples 7 and 14.
        assert ep["waypoint_switches"] == pytest.approx([tr.t[k] for k in (7, 14) if alive[k]])
    agg = s["loops"]["perception"]["aggregate"]
    finals = [s["loops"]["perception"]["episodes"][e]["final_z"] for e in range(3)]
    assert agg["final_z"]["mean"] == pytest.approx(np.mean(finals), rel=1e-12)
    assert agg["diverged"] == 1 and agg["ok"] == 2
    assert agg["faults"] == sum(ep["faults"] for ep in s["loops"]["perception"]["episodes"])
    assert s["loops"]["oracle"]["aggregate"]["diverged"] == 0
    assert s["verdict"] == {"diverged_episodes": 1, "ok": False}
    assert s["loops"]["perception"]["timings"] == {"control": 0.125, "dynamics": 0.5}


def test_summary_from_the_log_equals_summary_from_the_run(synth, tmp_path):
    run, cfg = synth
    write_run(tmp_path / "run.mcap", run, cfg)
    back = summarize(read_run(tmp_path / "run.mcap").run)
    direct = summarize(run)
    for loop in ("perception", "oracle"):  # timings are wall-clock figures: not in run.mcap
        assert back["loops"][loop].pop("timings") == {}
        direct["loops"][loop].pop("timings")
    assert json.dumps(back) == json.dumps(direct)


def test_obstacle_labels_fall_back_to_indices_for_missing_or_repeated_names():
    config = {"scene": {"obstacles": [{"name": "a"}, {"name": ""}, {"name": "b"}, {"name": "b"}]}}
    assert obstacle_labels(config, 4) == ["a", "obstacles[1]", "obstacles[2]", "obstacles[3]"]


def _pixels(path):
    import matplotlib.image as mpimg

    return mpimg.imread(path)


def _blank_like(img, tmp_path):
    h, w = img.shape[:2]
    fig = Figure(figsize=(w / 110, h / 110), dpi=110)
    FigureCanvasAgg(fig)
    fig.savefig(tmp_path / "blank.png", format="png")
    return _pixels(tmp_path / "blank.png")


def test_trajectory_figure_draws_map_paths_and_stars(synth, tmp_path):
    run, cfg = synth
    path = save_figure(trajectory_figure(run, Experiment.from_config(cfg)), tmp_path / "trajectory.png")
    img = _pixels(path)
    blank = _blank_like(img, tmp_path)
    assert img.shape == blank.shape
    assert np.mean(np.any(np.abs(img[..., :3] - blank[..., :3]) > 0.05, axis=-1)) > 0.3
    rgb = (img[..., :3] * 255).astype(int)
    red = (rgb[..., 0] > 200) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)
    blue = (np.abs(rgb[..., 0] - 0x1F) < 20) & (np.abs(rgb[..., 1] - 0x5F) < 20) & (rgb[..., 2] > 180)
    assert red.sum() > 100  # the waypoint stars
    assert blue.sum() > 50  # the path with perception
    # Deterministic: the same run gives the same bytes.
    again = save_figure(trajectory_figure(run, Experiment.from_config(cfg)), tmp_path / "again.png")
    assert again.read_bytes() == path.read_bytes()


def test_error_figure_differs_with_the_data(synth, tmp_path):
    run, cfg = synth
    a = save_figure(error_figure(run), tmp_path / "a.png")
    img = _pixels(a)
    blank = _blank_like(img, tmp_path)
    assert np.mean(np.any(np.abs(img[..., :3] - blank[..., :3]) > 0.05, axis=-1)) > 0.02
    other = synthetic_run(seed=11)[0]
    b = save_figure(error_figure(other), tmp_path / "b.png")
    assert a.read_bytes() != b.read_bytes()
    assert save_figure(error_figure(run), tmp_path / "c.png").read_bytes() == a.read_bytes()
