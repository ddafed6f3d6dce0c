"""``percopt bounds``: exit codes, JSON fields, bad input, --derive, --model and --log."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from percopt_cli.cli.main import app

runner = CliRunner()
CONSTANTS = {"d1": 1.0, "d2": 1.0, "d3": 2.0, "mu": 1.0, "l_u": 0.0, "l_x": 1.0, "l_hu": 1.0,
             "sigma_w": 0.0, "drift": 0.05, "eps": 0.02, "z0": 1.0}


def write_cfg(tmp_path, tau=3.0, **constants):
    # No barrier: the given constants hold everywhere (with one, they keep bounds.delta and the tube check).
    cfg = {"simulation": {"tau": tau}, "controller": {"eta": 0.2}, "cost": {"barrier": False},
           "bounds": {"variant": "corrected", "constants": {**CONSTANTS, **constants}}}
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def run(*args):
    return runner.invoke(app, ["bounds", *map(str, args)])


def test_certified_json_exit_0(tmp_path):
    res = run(write_cfg(tmp_path), "--json", "--variant", "all", "--k", "7")
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["certified"] is True
    for key in ("c_w", "c_P", "l", "m1", "m2", "constants", "conditions", "printed", "corrected", "tight"):
        assert key in d
    assert len(d["corrected"]["bound"]) == 8
    assert d["constants"]["d3"]["source"].startswith("config")
    assert d["c_w"] == pytest.approx(np.exp(-3.0))


def test_not_schur_exit_1_says_which_and_by_how_much(tmp_path):
    res = run(write_cfg(tmp_path, tau=0.05))
    assert res.exit_code == 1
    assert "M1 is not Schur" in res.output and "rho(M1) = 1.58" in res.output and "tau > 1.099" in res.output


def test_eta_outside_range_is_a_verdict(tmp_path):
    res = run(write_cfg(tmp_path), "--set", "controller.eta=2.5", "--json")
    assert res.exit_code == 1
    assert "c_P = " in res.output and "does not contract" in res.output
    assert json.loads(res.stdout)["corrected"]["bound"] is None


def test_missing_constant_exit_2_names_it_and_derive(tmp_path):
    res = run(write_cfg(tmp_path), "--set", "bounds.constants.mu=null")
    assert res.exit_code == 2
    assert "bounds.constants.mu: missing" in res.output and "--derive" in res.output
    assert "Traceback" not in res.output


def test_non_positive_constants_exit_2(tmp_path):
    res = run(write_cfg(tmp_path, d1=0.0, d3=-2.0))
    assert res.exit_code == 2
    assert "bounds.constants.d1: must be > 0" in res.output and "bounds.constants.d3: must be > 0" in res.output


def test_bad_variant_exit_2(tmp_path):
    res = run(write_cfg(tmp_path), "--variant", "nonsense")
    assert res.exit_code == 2 and "--variant nonsense" in res.output


def test_derive_for_the_default_unicycle_is_honest(tmp_path):
    res = run(write_cfg(tmp_path), "--set", "bounds.constants={}", "--derive", "--set", "simulation.tau=0.05",
              "--json")
    assert res.exit_code == 1, res.output  # the default scene's small kappa tau certifies nothing
    d = json.loads(res.stdout)
    assert d["constants"]["d3"]["source"].startswith("derived: equivalent 2 J(kappa tau)")
    assert d["conditions"]["tau_min_schur"]["corrected"] > 0.05


def test_log_on_a_non_percopt_file_exit_2(tmp_path):
    bogus = tmp_path / "run.mcap"
    bogus.write_bytes(b"not an mcap file at all")
    res = run(write_cfg(tmp_path), "--log", bogus)
    assert res.exit_code == 2 and str(bogus) in res.output
    assert not (tmp_path / "bounds.png").exists()


def _lti_run(tmp_path, **extra):
    cfg = {"plant": {"kind": "lti", "A": [[-1.5, 0.2], [-0.1, -2.0]], "B": [[1.0, 0.2], [0.0, 1.2]]},
           "cost": {"barrier": False}, "controller": {"eta": 0.3, "u0": [0.1, 0.1]},
           "simulation": {"tau": 1.5, "horizon": 20, "episodes": 2, "log_images": False},
           "perception": {"kind": "noisy", "noise": 0.02, "noise_kind": "bounded"}, **extra}
    path = tmp_path / "lti.yaml"
    path.write_text(yaml.safe_dump(cfg))
    sim = runner.invoke(app, ["simulate", str(path), "--out", str(tmp_path / "run")])
    assert sim.exit_code == 0, sim.output
    return path, tmp_path / "run" / "run.mcap"


def test_log_without_the_optimal_trajectory_exit_2_nothing_written(tmp_path):
    from percopt_cli.io.runlog import read_run, write_run

    path, log = _lti_run(tmp_path)
    got = read_run(log)
    tr = got.run.perception
    tr.u_star[...] = np.nan
    bare = tmp_path / "bare" / "run.mcap"
    bare.parent.mkdir()
    write_run(bare, got.run, got.config())
    res = run(path, "--derive", "--log", bare)
    assert res.exit_code == 2 and "lacks the optimal trajectory u*_k" in res.output
    assert sorted(p.name for p in bare.parent.iterdir()) == ["run.mcap"]


@pytest.mark.parametrize("args, message", [
    (["--design"], "--design needs --derive"),
    (["--derive", "--design", "--tau", "0.5:0.5"], "--tau 0.5:0.5: an empty range"),
    (["--derive", "--design", "--eta", "0.9:0.1"], "--eta 0.9:0.1: an inverted range"),
    (["--derive", "--design", "--kappa", "fast"], "--kappa 'fast': expected LO:HI"),
    (["--tau", "0.1:1"], "--tau: a search range needs --design"),
    (["--eps-from-log"], "--eps-from-log needs --log"),
    (["--set", "bounds.eps.kind=median"], "bounds.eps.kind"),
])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, args, message):
    out = tmp_path / "out"
    res = run(write_cfg(tmp_path), *args, "--out", out)
    assert res.exit_code == 2, res.output
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and message in errors[0], res.output
    assert "Traceback" not in res.output and not out.exists()


def test_out_writes_bounds_mcap_without_a_log(tmp_path):
    from percopt_cli.io.boundslog import read_bounds

    res = run(write_cfg(tmp_path), "--out", tmp_path / "b", "--variant", "all", "--k", "5")
    assert res.exit_code == 0, res.output
    b = read_bounds(tmp_path / "b" / "bounds.mcap")
    assert set(b["sequences"]) == {"printed", "corrected", "tight"}
    assert np.allclose(b["t"], np.arange(6) * 3.0)
    assert b["meta"]["report"]["constants"]["eps"]["value"] == 0.02 and "guarantee" in b["meta"]


def test_end_to_end_with_a_simulated_lti_run(tmp_path):
    """simulate an exact-constant LTI loop, then check it with --derive --log: no violation."""
    path, log = _lti_run(tmp_path)
    res = run(path, "--derive", "--log", log, "--variant", "all", "--json")
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["verdicts"]["certified_a_priori"] and d["violations"] == []
    for cmp in d["log"]["comparisons"]:
        if cmp["variant"] in ("corrected", "tight", "a_posteriori"):
            assert cmp["violations"] == [] and cmp["max_ratio"] < 1
    assert d["constants"]["drift"]["source"].startswith("derived")
    assert d["run"]["constants"]["drift"]["source"].startswith("log")
    assert (tmp_path / "run" / "bounds.png").exists() and (tmp_path / "run" / "bounds.mcap").exists()


def test_a_given_l_x_that_contradicts_the_derived_region_is_bad_input(tmp_path):
    from pathlib import Path

    cfg = Path(__file__).resolve().parents[1] / "configs" / "certified.yaml"
    out = tmp_path / "o"
    res = run(cfg, "--derive", "--out", out, "--set", "perception.kind=noisy", "--set", "perception.noise=0.02",
              "--set", "bounds.constants.l_x=1.005")
    assert res.exit_code == 2, res.output
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "bounds.constants.l_x = 1.005" in errors[0], res.output
    assert "l_F" in errors[0] and "bounds.delta = 0.03" in errors[0] and "1.01667" in errors[0]
    assert not out.exists() and "Traceback" not in res.output
    # A given l_x at or above the region's value is consistent (and keeps the region's checks).
    res = run(cfg, "--derive", "--set", "perception.kind=noisy", "--set", "perception.noise=0.02",
              "--set", "bounds.constants.l_x=1.02")
    assert res.exit_code == 0, res.output
