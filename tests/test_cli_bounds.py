"""``percopt bounds``: exit codes, JSON fields, bad input, --derive, --model and --log."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from percopt_cli.cli import bounds as cli_bounds
from percopt_cli.cli.main import app
from percopt_cli.core.errors import DataError

runner = CliRunner()
CONSTANTS = {"d1": 1.0, "d2": 1.0, "d3": 2.0, "mu": 1.0, "l_u": 0.0, "l_x": 1.0, "l_hu": 1.0,
             "sigma_w": 0.0, "drift": 0.05, "eps": 0.02, "z0": 1.0}


def write_cfg(tmp_path, tau=3.0, **constants):
    cfg = {"simulation": {"tau": tau}, "controller": {"eta": 0.2},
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


def test_log_arrays_rejects_a_log_without_u_star(tmp_path):
    with pytest.raises(DataError, match="optimal trajectory"):
        cli_bounds.log_arrays(tmp_path / "run.mcap", np.ones((2, 5)), None)
    with pytest.raises(DataError, match="optimal trajectory"):
        cli_bounds.log_arrays(tmp_path / "run.mcap", np.ones((2, 5)), np.full((2, 5, 2), np.nan))


def test_log_overlay_reports_violations_and_writes_figure(tmp_path, monkeypatch):
    cfg = write_cfg(tmp_path)
    log = tmp_path / "run" / "run.mcap"
    log.parent.mkdir()
    log.write_bytes(b"")
    z = np.full((2, 11), 0.01)
    z[1, 4] = 1e3                                # one sample far above any bound
    u_star = np.zeros((2, 11, 2))
    monkeypatch.setattr(cli_bounds, "read_log", lambda p: cli_bounds.log_arrays(p, z, u_star))
    res = run(cfg, "--log", log, "--json", "--variant", "tight")
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    cmp = d["log"]["comparisons"][0]
    assert cmp["variant"] == "tight" and [(v["episode"], v["k"]) for v in cmp["violations"]] == [(1, 4)]
    assert cmp["max_ratio"] == pytest.approx(1e3 / d["tight"]["bound"][4])
    assert (log.parent / "bounds.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The log's u* gives the drift (0 here) and its |z_0| the initial error, with their sources.
    res = run(cfg, "--log", log, "--json", "--set", "bounds.constants.drift=null", "--set", "bounds.constants.z0=null")
    d = json.loads(res.stdout)
    assert d["constants"]["drift"] == {"value": 0.0, "source": "log: sup |u*_{k+1} - u*_k|"}
    assert d["constants"]["z0"]["value"] == pytest.approx(0.01)


def test_end_to_end_with_a_simulated_lti_run(tmp_path):
    """simulate an exact-constant LTI loop, then check it with --derive --log: no violation."""
    pytest.importorskip("percopt_cli.io.runlog")
    cfg = {"plant": {"kind": "lti", "A": [[-1.5, 0.2], [-0.1, -2.0]], "B": [[1.0, 0.2], [0.0, 1.2]]},
           "cost": {"barrier": False}, "controller": {"eta": 0.3, "u0": [0.1, 0.1]},
           "simulation": {"tau": 1.5, "horizon": 20, "episodes": 2, "log_images": False},
           "perception": {"kind": "noisy", "noise": 0.02, "noise_kind": "bounded"}}
    path = tmp_path / "lti.yaml"
    path.write_text(yaml.safe_dump(cfg))
    sim = runner.invoke(app, ["simulate", str(path), "--out", str(tmp_path / "run")])
    assert sim.exit_code == 0, sim.output
    res = run(path, "--derive", "--log", tmp_path / "run" / "run.mcap", "--variant", "all", "--json")
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    for cmp in d["log"]["comparisons"]:
        if cmp["variant"] in ("corrected", "tight"):
            assert cmp["violations"] == [] and cmp["max_ratio"] < 1
    assert d["constants"]["drift"]["source"].startswith("log")
    assert (tmp_path / "run" / "bounds.png").exists()
