"""Runs in and out of Python: write_run/read_run, summarize, to_pandas, short reprs, paths, uncertified reports."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

import percopt_cli as pc
from percopt_cli.control.uncertified import UncertifiedReport
from percopt_cli.core.shipped import shipped_path
from percopt_cli.runs.table import trajectory_columns

SMALL = ["simulation.horizon=15", "simulation.episodes=3", "simulation.log_episodes=2",
         "perception.kind=noisy", "perception.noise=0.01"]


@pytest.fixture(scope="module")
def run_cfg():
    cfg = pc.load_config("roundabout", SMALL)
    return pc.simulate(cfg), cfg


def test_to_pandas_is_the_long_table_of_both_loops(run_cfg):
    run, _ = run_cfg
    df = run.to_pandas()
    E, S = run.perception.episodes, run.perception.samples
    assert len(df) == 2 * E * S
    assert list(df.columns[:4]) == ["loop", "episode", "k", "t"]
    assert list(df.columns[1:]) == list(trajectory_columns(run.perception))
    row = df[(df["loop"] == "oracle") & (df["episode"] == 2) & (df["k"] == 7)].iloc[0]
    assert row["x1"] == run.oracle.x[2, 7, 1] and row["u_star0"] == run.oracle.u_star[2, 7, 0]
    assert row["t"] == pytest.approx(7 * 0.05) and row["clearance"] == run.oracle.clearance[2, 7].min()
    # the per-episode RMS tracking error from the table is summary.json's (every sample alive here)
    summary = pc.summarize(run)
    rms = df[df["loop"] == "perception"].groupby("episode")["r_err"].apply(lambda s: np.sqrt(np.mean(s ** 2)))
    for ep in summary["loops"]["perception"]["episodes"]:
        assert rms[ep["episode"]] == pytest.approx(ep["r_err"]["rms"], rel=1e-12)
    one = run.perception.to_pandas()
    assert len(one) == E * S and "loop" not in one.columns


def test_write_run_and_read_run_round_trip(run_cfg, tmp_path):
    run, cfg = run_cfg
    path = pc.write_run(run, cfg, tmp_path / "run.mcap")
    back = pc.read_run(path)
    np.testing.assert_array_equal(back.run.perception.x, run.perception.x)
    np.testing.assert_array_equal(back.run.oracle.u, run.oracle.u)
    assert back.complete and back.config() == cfg
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="force=True"):
        pc.write_run(run, cfg, path)
    assert path.read_bytes() == before
    pc.write_run(run, pc.experiment(cfg), path, force=True)
    assert path.read_bytes() == before  # same run, same bytes


def test_every_result_has_a_short_repr(run_cfg, tmp_path):
    run, cfg = run_cfg
    log = pc.read_run(pc.write_run(run, cfg, tmp_path / "run.mcap"))
    report = pc.bounds(cfg, derive=True, log=run)
    for obj in (run, run.perception, log, report, report.variants["corrected"]):
        text = repr(obj)
        assert len(text) <= 400, (type(obj).__name__, len(text))
    assert repr(run.perception).startswith("<Trajectory perception: 3 episodes x 16 samples")
    assert "array[3, 16, 3] float64" not in repr(run)  # no field dump for the run
    assert "RunResult" in repr(log) and "config_yaml='" in repr(log)


def test_simulate_and_bounds_take_a_path_or_a_name(tmp_path):
    path = tmp_path / "short.yaml"
    path.write_text("simulation: {horizon: 10, episodes: 2}\n")
    a = pc.simulate(path)
    b = pc.simulate(str(path))
    c = pc.simulate(pc.load_config(path))
    np.testing.assert_array_equal(a.perception.x, c.perception.x)
    np.testing.assert_array_equal(b.perception.x, c.perception.x)
    assert pc.bounds(path).to_dict() == pc.bounds(pc.load_config(path)).to_dict()
    assert pc.bounds("roundabout").to_dict() == pc.bounds(pc.load_config(shipped_path("roundabout"))).to_dict()


def test_a_plant_without_constants_gives_an_uncertified_report(tmp_path, monkeypatch):
    (tmp_path / "bare_plant.py").write_text(textwrap.dedent('''
        import numpy as np
        class Lag:
            n, m = 2, 2
            def f(self, x, u, t): return (u - x) / 0.2
            def h(self, u, t): return np.array(u, dtype=float)
            def H(self, t): return np.eye(2)
        def make(): return Lag()
        '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = pc.load_config("roundabout", ["plant.kind=python", "plant.factory=bare_plant:make", "simulation.tau=0.5",
                                        "controller.eta=0.3", "cost.barrier=false", "scene.obstacles=[]",
                                        "simulation.horizon=10", "bounds.constants.d1=1.0"])
    report = pc.bounds(cfg, derive=True)
    assert isinstance(report, UncertifiedReport) and not report.certified
    assert report.missing == ("d2", "d3", "l_hu", "sigma_w")  # d1 was given by hand
    assert not report.variants["corrected"].certified and "missing d2" in report.variants["corrected"].reason
    assert all("constants()" in line for line in report.verdict_lines())
    # a network without its model: eps is what is missing
    assert pc.bounds(pc.load_config("roundabout", ["perception.kind=network"]), derive=True).missing == ("eps",)


def test_the_package_is_typed():
    from pathlib import Path

    assert (Path(pc.__file__).parent / "py.typed").is_file()
    import inspect

    for name in ("write_dataset", "open_dataset", "train", "read_run", "sweep", "simulate", "bounds"):
        assert "Any" != str(inspect.signature(getattr(pc, name)).return_annotation), name
