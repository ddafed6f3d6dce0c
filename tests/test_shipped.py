"""Configs that travel with the package (pc.load_config("paper"), percopt config init) and the Foxglove layouts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

import percopt_cli as pc
from percopt_cli.cli.main import app
from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ConfigError
from percopt_cli.core.shipped import shipped_names
from percopt_cli.io.layouts import layout_json, run_layout, train_layout

ROOT = Path(__file__).resolve().parents[1]


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


def test_every_shipped_name_loads_and_is_the_repository_file():
    assert shipped_names() == ["certified", "paper", "roundabout", "sweeps/noise", "sweeps/tau_eta"]
    for name in ("certified", "paper", "roundabout"):
        assert pc.load_config(name) == load_config(ROOT / "configs" / f"{name}.yaml")
    with pytest.raises(ConfigError, match="papre: no such file, and no shipped config of that name "
                                          r"\(the names: certified, paper, roundabout, sweeps/noise"):
        pc.load_config("papre")  # a bare name that is neither a file nor shipped


def test_config_init_writes_the_file_its_schema_and_a_sweeps_base(tmp_path):
    r = invoke("config", "init", "sweeps/tau_eta", tmp_path / "study")
    assert r.exit_code == 0, r.stderr
    out = tmp_path / "study"
    assert sorted(p.name for p in out.iterdir()) == ["roundabout.yaml", "schema.json", "sweep-schema.json",
                                                     "tau_eta.yaml"]
    text = (out / "tau_eta.yaml").read_text()
    assert text.splitlines()[0] == "# yaml-language-server: $schema=sweep-schema.json"
    assert "base: roundabout.yaml" in text.splitlines()
    assert (out / "schema.json").read_text() == (ROOT / "configs" / "schema.json").read_text()
    from percopt_cli.runs.sweep import load_sweep

    plan = load_sweep(out / "tau_eta.yaml")  # the copy's base resolves beside it
    assert plan.sweep_hash == load_sweep(ROOT / "configs" / "sweeps" / "tau_eta.yaml").sweep_hash
    r = invoke("config", "init", "paper", out)
    assert r.exit_code == 0 and (out / "paper.yaml").read_text().startswith("# yaml-language-server: $schema=schema.json")


def test_config_init_refuses_an_unknown_name_and_a_changed_file(tmp_path):
    r = invoke("config", "init", "nope", tmp_path)
    assert r.exit_code == 2 and r.stderr.strip() == ("error: no shipped config named 'nope'; the names are: certified, "
                                                     "paper, roundabout, sweeps/noise, sweeps/tau_eta")
    (tmp_path / "paper.yaml").write_text("mine: true\n")
    r = invoke("config", "init", "paper", tmp_path)
    assert r.exit_code == 2 and "paper.yaml: exists (with other content); pass --force" in r.stderr
    assert (tmp_path / "paper.yaml").read_text() == "mine: true\n" and not (tmp_path / "schema.json").exists()
    assert invoke("config", "init", "paper", tmp_path, "--force").exit_code == 0
    assert (tmp_path / "paper.yaml").read_text() == (ROOT / "configs" / "paper.yaml").read_text()


def test_the_documented_layout_is_the_generated_one():
    r = invoke("foxglove-layout")
    assert r.exit_code == 0 and r.stdout == (ROOT / "docs" / "foxglove-layout.json").read_text()
    assert r.stdout == layout_json(run_layout(4))


def test_the_layout_fits_the_runs_episodes(tmp_path):
    from test_runlog import synthetic_run

    from percopt_cli.io.runlog import write_run

    run, cfg = synthetic_run()
    path = write_run(tmp_path / "run.mcap", run, cfg)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    logged = {c.topic.split("/")[1] for c in summary.channels.values() if c.topic.startswith("/episode_")}
    r = invoke("foxglove-layout", path)
    assert r.exit_code == 0, r.stderr
    plotted = [p["value"] for p in json.loads(r.stdout)["configById"]["Plot!percopt-all"]["paths"]]
    assert [v for v in plotted if v.startswith("/episodes")] == [f"/episodes.z_norm[{e}]" for e in range(len(logged))]
    r = invoke("foxglove-layout", "--episodes", 3)
    plotted = [p["value"] for p in json.loads(r.stdout)["configById"]["Plot!percopt-all"]["paths"]]
    assert "/episodes.z_norm[2]" in plotted and "/episodes.z_norm[3]" not in plotted
    bad = invoke("foxglove-layout", tmp_path / "none.mcap")
    assert bad.exit_code == 2 and bad.stderr.count("\n") == 1


def test_the_train_layout_plots_fields_train_mcap_has(tmp_path):
    from percopt_cli.io.trainlog import write_train_log

    history = {"loss": [{"epoch": 0, "step": s, "loss": 1.0 / (s + 1), "lr": 0.01} for s in range(3)],
               "val": [{"epoch": 0, "step": 2, "n": 10, "mean_m": 0.01, "p99_m": 0.03, "max_m": 0.05}]}
    path = write_train_log(tmp_path / "train.mcap", history)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    r = invoke("foxglove-layout", "--train")
    assert r.exit_code == 0 and json.loads(r.stdout) == train_layout()
    for panel in train_layout()["configById"].values():
        for p in panel["paths"]:
            topic, field = p["value"].split(".", 1)
            assert topic in topics and field in history["loss" if topic == "/train/loss" else "val"][0], p["value"]
