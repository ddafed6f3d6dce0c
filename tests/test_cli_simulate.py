"""``percopt simulate`` and ``percopt report`` through the CLI (tiny horizon, exact perception)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_runlog import synthetic_run
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.io.runlog import read_run
from percopt_cli.runs.report import summarize

CONFIG = Path(__file__).parents[1] / "configs" / "roundabout.yaml"
TINY = ["--set", "simulation.horizon=12", "--set", "simulation.log_episodes=1", "--episodes", "2"]
FILES = {"run.mcap", "summary.json", "trajectory.png", "error.png"}


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


def error_lines(result) -> list[str]:
    return [line for line in result.stderr.splitlines() if line.startswith("error:")]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "run"
    result = invoke("simulate", CONFIG, "--out", out, *TINY)
    assert result.exit_code == 0, result.stderr
    return out, result


def test_simulate_writes_the_run_directory(run_dir):
    out, result = run_dir
    assert {p.name for p in out.iterdir()} == FILES
    assert "wrote" in result.stdout and "perception" in result.stdout
    log = read_run(out / "run.mcap")
    assert log.complete and log.samples_read == 13
    assert log.run.perception.episodes == 2
    summary = json.loads((out / "summary.json").read_text())
    again = json.loads(json.dumps(summarize(log.run)))
    for loop in ("perception", "oracle"):  # the time per phase is only in summary.json
        assert set(summary["loops"][loop].pop("timings")) >= {"control", "dynamics"}
        assert again["loops"][loop].pop("timings") == {}
    assert summary == again
    # Exact perception: the estimate is the true position, so the loops coincide.
    np.testing.assert_array_equal(log.run.perception.x, log.run.oracle.x)
    assert summary["loops"]["perception"]["aggregate"]["perception_error_max"]["max"] == 0.0
    # No siblings left behind by the atomic directory.
    assert [p.name for p in out.parent.iterdir()] == ["run"]


def test_same_seed_same_bytes_of_run_mcap(run_dir, tmp_path):
    out, _ = run_dir
    again = tmp_path / "again"
    assert invoke("simulate", CONFIG, "--out", again, *TINY).exit_code == 0
    assert (again / "run.mcap").read_bytes() == (out / "run.mcap").read_bytes()
    for name in ("trajectory.png", "error.png"):
        assert (again / name).read_bytes() == (out / name).read_bytes()


def test_report_rebuilds_the_same_summary_and_figures(run_dir, tmp_path):
    out, _ = run_dir
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "run.mcap").write_bytes((out / "run.mcap").read_bytes())
    result = invoke("report", copy)
    assert result.exit_code == 0, result.stderr
    for name in ("trajectory.png", "error.png"):
        assert (copy / name).read_bytes() == (out / name).read_bytes(), name
    rebuilt, original = (json.loads((d / "summary.json").read_text()) for d in (copy, out))
    for loop in ("perception", "oracle"):  # run.mcap alone has no wall-clock timings
        assert rebuilt["loops"][loop].pop("timings") == {}
        original["loops"][loop].pop("timings")
    assert rebuilt == original
    # The report exists now: rewriting it needs --force (one line, nothing changed).
    before = (copy / "summary.json").read_bytes()
    r = invoke("report", copy)
    assert r.exit_code == 2 and error_lines(r) == [
        f"error: {copy / 'summary.json'}: exists (report outputs: summary.json, trajectory.png, error.png); "
        "pass --force to rewrite the report, or --out DIR to write it elsewhere"]
    assert (copy / "summary.json").read_bytes() == before
    # With simulate's summary.json beside it, report keeps its timings: the same bytes.
    (copy / "summary.json").write_bytes((out / "summary.json").read_bytes())
    assert invoke("report", copy, "--force").exit_code == 0
    assert (copy / "summary.json").read_bytes() == (out / "summary.json").read_bytes()
    # --out writes elsewhere; --json prints the summary
    r = invoke("report", copy, "--out", tmp_path / "elsewhere", "--json")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["out"] == str(tmp_path / "elsewhere")
    assert {p.name for p in (tmp_path / "elsewhere").iterdir()} == {"summary.json", "trajectory.png", "error.png"}


def test_existing_out_is_refused_without_force(run_dir):
    out, _ = run_dir
    before = (out / "run.mcap").stat().st_mtime_ns
    result = invoke("simulate", CONFIG, "--out", out, *TINY)
    assert result.exit_code == 2
    assert error_lines(result) == [f"error: {out}: output directory already exists; pass --force to replace it"]
    assert (out / "run.mcap").stat().st_mtime_ns == before


@pytest.mark.parametrize(
    "extra, expect",
    [
        (["--set", "perception.kind=network"], "pass --model MODEL_DIR"),
        (["--set", "simulation.tau=0"], "simulation.tau"),
        (["--set", "controller.eta=-1"], "controller.eta"),
        (["--model", "no/such/model"], "--model no/such/model: no such directory"),
        (["--episodes", "0"], "--episodes 0: must be at least 1"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, extra, expect):
    out = tmp_path / "run"
    result = invoke("simulate", CONFIG, "--out", out, *TINY, *extra)
    assert result.exit_code == 2, result.stdout + result.stderr
    lines = error_lines(result)
    assert len(lines) == 1 and expect in lines[0], lines
    assert "Traceback" not in result.stderr
    assert list(tmp_path.iterdir()) == []


def test_missing_config_is_exit_2(tmp_path):
    result = invoke("simulate", tmp_path / "nope.yaml", "--out", tmp_path / "run")
    assert result.exit_code == 2 and len(error_lines(result)) == 1
    assert not (tmp_path / "run").exists()


def test_a_diverged_episode_is_exit_1_with_outputs_written(tmp_path, monkeypatch):
    import percopt_cli.runs.simulate as sim

    run, cfg = synthetic_run()
    monkeypatch.setattr(sim, "run_experiment", lambda *a, **k: run)
    out = tmp_path / "run"
    result = invoke("simulate", CONFIG, "--out", out, *TINY)
    assert result.exit_code == 1
    assert "perception episode 2: diverged: state is not finite" in result.stderr
    assert "verdict: 1 episode(s) did not end ok" in result.stderr
    assert {p.name for p in out.iterdir()} == FILES
    assert invoke("report", out, "--force").exit_code == 1


def test_report_refuses_missing_non_mcap_and_truncated_files(run_dir, tmp_path):
    out, _ = run_dir
    r = invoke("report", tmp_path / "absent")
    assert r.exit_code == 2 and error_lines(r) == [f"error: {tmp_path / 'absent'}: no such run directory"]
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "run.mcap").write_text("not an mcap file\n")
    r = invoke("report", junk)
    assert r.exit_code == 2 and "not an MCAP file" in error_lines(r)[0]
    empty = tmp_path / "empty"
    empty.mkdir()
    r = invoke("report", empty)
    assert r.exit_code == 2 and "no such file" in error_lines(r)[0]
    cut = tmp_path / "cut"
    cut.mkdir()
    data = (out / "run.mcap").read_bytes()
    (cut / "run.mcap").write_bytes(data[: int(len(data) * 0.9)])
    r = invoke("report", cut)
    assert r.exit_code == 2
    (line,) = error_lines(r)
    assert "truncated" in line and "of 13 samples (both loops) could be salvaged" in line
    assert not (cut / "summary.json").exists()


def test_report_salvage_redraws_from_the_readable_part(tmp_path):
    from percopt_cli.io.runlog import write_run

    run, cfg = synthetic_run()
    d = tmp_path / "run"
    d.mkdir()
    write_run(d / "run.mcap", run, cfg, chunk_size=4096)
    data = (d / "run.mcap").read_bytes()
    (d / "run.mcap").write_bytes(data[: len(data) // 2])
    r = invoke("report", d, "--salvage")
    assert r.exit_code == 0, r.stderr
    assert "warning: truncated: redrawing from" in r.stderr
    summary = json.loads((d / "summary.json").read_text())
    n = summary["salvaged"]["samples_read"]
    assert 0 < n < summary["salvaged"]["samples_total"] == 21
    assert summary["samples"] == n
    assert (d / "trajectory.png").stat().st_size > 0 and (d / "error.png").stat().st_size > 0


def test_simulate_json_is_the_summary(tmp_path):
    out = tmp_path / "run"
    r = invoke("simulate", CONFIG, "--out", out, *TINY, "--json")
    assert r.exit_code == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["out"] == str(out)
    written = json.loads((out / "summary.json").read_text())
    assert {k: v for k, v in got.items() if k != "out"} == written
