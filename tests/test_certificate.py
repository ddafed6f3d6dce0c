"""The unicycle end to end: configs/certified.yaml, simulate, ``bounds --derive --log`` (docs/theory.md).

The network is replaced by bounded noise of the same order (the tests train no network); the
bound must hold at every sample and between samples, the run must stay in the derivation's
region, and ``bounds.mcap`` must carry every bound on the run's time axis. Raising
``cost.safety`` inflates the obstacles until the route's slack falls below ``bounds.delta``:
exit 1, naming the assumption and the sample.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from percopt_cli.cli.main import app

runner = CliRunner()
CFG = Path(__file__).resolve().parents[1] / "configs" / "certified.yaml"
NOISY = ["--set", "perception.kind=noisy", "--set", "perception.noise=0.02", "--set", "bounds.eps.kind=sup"]


def cli(*args):
    return runner.invoke(app, [str(a) for a in args])


def simulate(out: Path, *extra: str) -> Path:
    res = cli("simulate", CFG, "--out", out, "--episodes", 4, "--threads", 1, *NOISY, *extra,
              "--set", "simulation.log_images=false")
    assert res.exit_code == 0, res.output
    return out / "run.mcap"


@pytest.fixture(scope="module")
def certified_run(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("cert") / "run")


def test_certified_config_certifies_and_the_bound_holds(certified_run):
    res = cli("bounds", CFG, "--derive", "--log", certified_run, "--json", *NOISY)
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["verdicts"] == {"variant": "corrected", "certified_a_priori": True, "certified_for_this_run": True,
                             "verdict": "certified a priori"}
    assert d["a_priori"]["tube"]["ok"] and d["a_priori"]["tube"]["body_clearance"] > 0
    assert d["violations"] == []
    cmp = {c["variant"]: c for c in d["comparisons"]}
    for name in ("corrected", "tight", "scheduled", "run_corrected", "run_tight", "a_posteriori"):
        assert cmp[name]["violations"] == [] and cmp[name]["max_ratio"] < 1, name
        assert d["dense"][name]["above"] == 0 and d["dense"][name]["points"] > 1000, name
    assert cmp["printed"]["violations"]  # the paper's bound, as printed, fails on this loop
    # The tight a priori radius is within 10x of the largest |z_k| over the last half.
    assert 1 <= d["tightness"]["tight"]["bound_over_z_last_half"] < 10
    assert d["eps"]["kind"] == "sup" and d["eps"]["value"] == 0.02 and "guarantee" in d
    assert d["constants"]["l_F"]["source"].startswith("derived") and d["constants"]["jump"]["value"] > 0


def test_bounds_mcap_carries_every_bound_on_the_run_time_axis(certified_run):
    from percopt_cli.io.boundslog import read_bounds
    from percopt_cli.io.runlog import EPOCH_NS, read_run

    res = cli("bounds", CFG, "--derive", "--log", certified_run, *NOISY)
    assert res.exit_code == 0, res.output
    assert "certified a priori" in res.output and "certified for this run" in res.output
    b = read_bounds(certified_run.parent / "bounds.mcap")
    run = read_run(certified_run).run.perception
    assert np.array_equal(b["t"], run.t) and b["meta"]["epoch_ns"] == EPOCH_NS
    for name in ("corrected", "tight", "scheduled", "run_tight", "a_posteriori", "episode_0/a_posteriori", "simulated"):
        assert b["sequences"][name].shape == run.t.shape, name
    assert np.allclose(b["sequences"]["simulated"], np.nanmax(run.z_norm, axis=0))
    assert b["meta"]["verdicts"]["certified_a_priori"] is True
    assert b["meta"]["report"]["constants"]["l_x"]["source"].startswith("derived")
    assert (certified_run.parent / "bounds.png").read_bytes()[:4] == b"\x89PNG"
    first = (certified_run.parent / "bounds.mcap").read_bytes()
    assert cli("bounds", CFG, "--derive", "--log", certified_run, *NOISY).exit_code == 0
    assert (certified_run.parent / "bounds.mcap").read_bytes() == first  # the same run gives the same bytes
    # percopt report reads it back (and redraws bounds.png with the other figures).
    out = certified_run.parent.parent / "report"
    res = cli("report", certified_run.parent, "--out", out)
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["bounds"]["certified_a_priori"] is True and summary["bounds"]["violations"] == []
    assert (out / "bounds.png").read_bytes()[:4] == b"\x89PNG"


def test_leaving_the_region_is_exit_1_naming_the_assumption_and_sample(tmp_path):
    # A larger inflation brings every constraint closer to the route: the optimum's slack drops below delta.
    raised = ["--set", "cost.safety=0.1"]
    log = simulate(tmp_path / "run", *raised)
    res = cli("bounds", CFG, "--derive", "--log", log, *NOISY, *raised)
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("verdict:")] if res.stderr else []
    text = res.output
    assert "in F(r_k) >= delta = 0.03 m" in text and "at episode" in text  # the run's violation, named
    assert "tube check: at sample" in text  # and the a priori tube, refused before any run
    del lines


def test_a_cli_config_that_contradicts_the_log_is_refused(certified_run):
    res = cli("bounds", CFG, "--derive", "--log", certified_run, *NOISY, "--set", "controller.eta=0.5",
              "--set", "simulation.horizon=10")
    assert res.exit_code == 2
    assert "controller.eta" in res.output and "simulation.horizon" not in res.output
    assert "Traceback" not in res.output
    # A field the bound does not use may differ.
    res = cli("bounds", CFG, "--derive", "--log", certified_run, *NOISY, "--set", "render.difficulty=paper",
              "--set", "simulation.horizon=10")
    assert res.exit_code == 0, res.output


def test_eps_from_log_is_a_posteriori(certified_run):
    res = cli("bounds", CFG, "--derive", "--log", certified_run, "--eps-from-log", "--json", *NOISY)
    assert res.exit_code == 1, res.output  # an a posteriori eps: certified for this run, never a priori
    d = json.loads(res.stdout)
    assert d["verdicts"]["verdict"] == "certified for this run" and not d["verdicts"]["certified_a_priori"]
    assert any("eps is a posteriori" in r for r in d["a_priori"]["reasons"])
    assert d["eps"]["kind"] == "a_posteriori" and 0 < d["eps"]["value"] <= 0.02
    assert "a posteriori" in d["guarantee"]


def test_foxglove_layout_plots_bounds_that_bounds_mcap_has(certified_run):
    from mcap.reader import make_reader

    res = cli("bounds", CFG, "--derive", "--log", certified_run, *NOISY)
    assert res.exit_code == 0, res.output
    layout = json.loads((CFG.parents[1] / "docs" / "foxglove-layout.json").read_text())
    plotted = [p["value"] for p in layout["configById"]["Plot!percopt-bounds"]["paths"]]
    with open(certified_run.parent / "bounds.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()
    channels = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert any(p.startswith("/bounds/") for p in plotted) and "/episode_0/metrics.z_norm" in plotted
    for value in plotted:
        if not value.startswith("/bounds/"):
            continue
        name, field = value.split(".", 1)
        assert "number" in json.loads(channels[name].data)["properties"][field]["type"], value


def test_design_finds_a_certified_point_and_writes_its_overlay(tmp_path):
    out = tmp_path / "design"
    res = cli("bounds", CFG, "--derive", "--design", "--variant", "tight", "--tau", "0.5:1.5", "--eta", "0.3:1.2",
              "--out", out, "--json", *NOISY)
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    best = d["best"]
    assert d["evaluated"] > 50 and d["certified_points"] >= 1 and d["checks"][-1]["violations"] == []
    assert 0.5 <= best["params"]["tau"] <= 1.5 and 0.3 <= best["params"]["eta"] <= 1.2
    # The overlay keeps the run's duration and the RK4 step.
    over = best["overlay"]
    tau = best["params"]["tau"]
    assert over["simulation"]["horizon"] == int(np.ceil(70 * 1.0 / tau - 1e-9))
    assert over["simulation"]["substeps"] == int(np.ceil(20 * tau - 1e-9))
    # The radius it reports is what `bounds --derive` computes at that point (an independent path).
    res = cli("bounds", out / "design-config.yaml", "--derive", "--variant", "tight", "--json", *NOISY)
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["tight"]["asymptotic"] == pytest.approx(best["radius"], rel=1e-9)
    assert (out / "design.yaml").read_text().startswith("# percopt bounds --design")
