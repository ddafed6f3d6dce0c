"""Training that stops by work: the same bytes beside a busy process, the stopping rule's bad input,
the budget cap (refused when too short for calibration, reported when it stops training), and a
gate that holds more on an under-trained model instead of accepting confident gross errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core.atomic import PARTIAL_TAG
from percopt_cli.core.config import load_config

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "roundabout.yaml"
TINY = ["model.preset=tiny", "train.batch_size=32", "train.lr=0.02", "train.delta=0.05", "render.difficulty=paper",
        "dataset.n=640", "train.calibration=100", "train.max_test=100"]
CLI_TINY = ["--quiet", "--threads", "1", *sum((["--set", s] for s in TINY), [])]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


def errors(result) -> list[str]:
    return [line for line in result.stderr.splitlines() if line.startswith("error:")]


def leftovers(parent: Path, name: str) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name == name or p.name.startswith(f".{name}{PARTIAL_TAG}"))


@pytest.mark.slow
def test_the_same_config_seed_and_threads_give_the_same_bytes_beside_a_cpu_bound_process(tmp_path):
    """Two 24-step trainings, the second while a busy loop holds a core: model.pt, model.json and
    train.mcap are byte-identical (the stop is by steps; nothing timed goes into them)."""
    from percopt_cli.io.train_job import train_model

    cfg = load_config(None, [*TINY, "train.steps=24"])
    train_model(cfg, tmp_path / "quiet")
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        r = train_model(cfg, tmp_path / "busy")
    finally:
        busy.kill()
        busy.wait()
    assert r.steps == 24 and r.stopped_by == "steps"
    for f in ("model.pt", "model.json", "train.mcap"):
        assert (tmp_path / "quiet" / f).read_bytes() == (tmp_path / "busy" / f).read_bytes(), f
    meta = json.loads((tmp_path / "busy" / "model.json").read_text())
    t = meta["training"]
    assert (t["stopped_by"], t["steps"], t["steps_requested"], t["threads"]) == ("steps", 24, 24, 1)
    assert t["train"]["steps"] == 24 and t["train"]["budget"] is None
    # however the stopping rule is given (config or --steps), the same bytes
    train_model(load_config(None, TINY), tmp_path / "arg", steps=24)
    assert (tmp_path / "arg" / "model.json").read_bytes() == (tmp_path / "quiet" / "model.json").read_bytes()


@pytest.mark.parametrize("value,needle", [
    ("0", "train.steps: must be >= 1 (got 0)"),
    ("-5", "train.steps: must be >= 1 (got -5)"),
    ("2.5", "train.steps: Input should be a valid integer (got 2.5)"),
    ("many", "train.steps: Input should be a valid integer (got many)"),
    ("true", "train.steps: Input should be a valid integer (got true)"),
])
def test_train_steps_that_are_not_a_positive_integer_are_refused_in_one_line(value, needle, tmp_path):
    result = invoke("train", CONFIG, "--out", tmp_path / "m", *CLI_TINY, "--set", f"train.steps={value}")
    assert result.exit_code == 2, result.stderr
    lines = errors(result)
    assert len(lines) == 1 and needle in lines[0], result.stderr
    assert leftovers(tmp_path, "m") == []


@pytest.mark.parametrize("args,needle", [
    (["--steps", "0"], "--steps 0: must be a whole number of at least 1"),
    (["--steps", "3", "--epochs", "1"], "--steps and --epochs: give one of them, not both"),
    (["--set", "train.steps=null"], "train.steps and train.epochs are both null"),
    (["--budget", "soon"], "--budget 'soon': not a duration"),
])
def test_a_bad_stopping_rule_on_the_command_line_is_refused_in_one_line(args, needle, tmp_path):
    result = invoke("train", CONFIG, "--out", tmp_path / "m", *CLI_TINY, *args)
    assert result.exit_code == 2, result.stderr
    lines = errors(result)
    assert len(lines) == 1 and needle in lines[0], result.stderr
    assert leftovers(tmp_path, "m") == []


def test_a_cap_too_short_for_calibration_is_refused_before_training_saying_how_long_it_needs(tmp_path):
    result = invoke("train", CONFIG, "--out", tmp_path / "m", *CLI_TINY, "--set", "train.calibration=3000",
                    "--budget", "0.01s")
    assert result.exit_code == 2, result.stderr
    lines = errors(result)
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: --budget 0.01s: too short: calibration and evaluation (")
    assert "3,000 of them calibration) need about" in lines[0] and "raise it to at least" in lines[0]
    assert leftovers(tmp_path, "m") == []


def test_a_cap_that_stops_training_early_is_written_in_model_json_and_the_last_line(tmp_path):
    """A million steps cannot run in 25 s: the cap stops them, keeps time for the measurement, and says so."""
    out = tmp_path / "m"
    result = invoke("train", CONFIG, "--out", out, *CLI_TINY, "--steps", 1_000_000, "--budget", "25s")
    assert result.exit_code == 0, result.stderr
    t = json.loads((out / "model.json").read_text())["training"]
    assert t["stopped_by"] == "budget" and 0 < t["steps"] < t["steps_requested"] == 1_000_000
    assert t["budget_s"] == 25.0 and t["train"]["budget"] == "25s"
    last = result.stdout.strip().splitlines()[-1]
    assert f"stopped by the budget cap after {t['steps']:,} of 1,000,000 steps" in " ".join(
        result.stdout.split()), result.stdout
    assert str(out) in last


def test_snapshots_are_the_weights_of_a_run_stopped_at_that_step(tmp_path):
    """snapshots/step-8.pt of a 16-step run: the weights that run had after 8 of its steps, which a
    16-step run resumed from a checkpoint at step 8 starts from (the same state dict)."""
    import torch

    from percopt_cli.io.train_job import train_model

    train_model(load_config(None, [*TINY, "train.steps=16", "train.snapshots=[8, 16, 99]"]), tmp_path / "a")
    snaps = sorted(p.name for p in (tmp_path / "a" / "snapshots").iterdir())
    assert snaps == ["step-16.pt", "step-8.pt"]  # 99 is past the end: ignored
    final = torch.load(tmp_path / "a" / "model.pt", weights_only=True)
    last = torch.load(tmp_path / "a" / "snapshots" / "step-16.pt", weights_only=True)
    assert final.keys() == last.keys() and all(torch.equal(final[k], last[k]) for k in final)
    mid = torch.load(tmp_path / "a" / "snapshots" / "step-8.pt", weights_only=True)
    assert any(not torch.equal(final[k], mid[k]) for k in final)
    # snapshots do not change the model: the same bytes as a run without them
    train_model(load_config(None, [*TINY, "train.steps=16"]), tmp_path / "b")
    for f in ("model.pt", "model.json"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_the_threshold_rule_is_the_share_quantile_raised_above_every_calibration_error_over_the_guard():
    """threshold_record against a direct computation: 1,000 images, the 0.75 % quantile of the
    confidence (rank 7), and a confident 30 px error that the quantile alone would accept."""
    from percopt_cli.perception.train import GUARD_PX, threshold_record

    rng = np.random.default_rng(4)
    conf = rng.uniform(0.2, 1.0, 1000)
    err = rng.uniform(0.0, 1.0, 1000)
    rec = threshold_record(err, conf)
    assert rec["reject_below_by_guard"] is None
    assert rec["reject_below"] == rec["reject_below_by_share"] == np.sort(conf)[7]
    err[int(np.argsort(conf)[900])] = 30.0  # a gross error at the 90 % quantile of the confidence
    err[int(np.argsort(conf)[100])] = 1.4  # below the guard: does not move it
    rec = threshold_record(err, conf)
    worst = np.sort(conf)[900]
    assert rec["reject_below_by_guard"] == np.nextafter(worst, np.inf) == rec["reject_below"]
    assert rec["on_calibration"]["accepted"] == int((conf > worst).sum()) == 99
    assert rec["on_calibration"]["max_px"] <= GUARD_PX < 30.0


@pytest.mark.slow
def test_an_under_trained_model_holds_more_instead_of_accepting_confident_gross_errors(tmp_path):
    """A tiny network after 300 steps of the realistic images, calibrated on 2,000 of them, on
    2,000 fresh ones: at the share-only threshold (0.75 % of the calibration images held) its
    confident gross errors pass (tens of px); its own threshold (model.json
    confidence.reject_below, what ``auto``, the default, reads) holds most images instead and
    accepts none far off. (Measured: 48 px accepted at 0.35 % held, against 2.2 px at 96 % held:
    for a network this weak the guard bounds the accepted error near GUARD_PX, not below 2 px.)"""
    from percopt_cli.io.train_job import train_model
    from percopt_cli.perception.estimators import NetworkEstimator
    from percopt_cli.perception.evaluate import evaluate_set, reject_summary
    from percopt_cli.perception.sources import KEY_EVAL, Sampler, stream

    sets = ["model.preset=tiny", "train.batch_size=32", "train.calibration=2000", "train.max_test=200",
            "train.steps=300", "perception.reject_below=auto"]
    cfg = load_config(CONFIG, sets)
    train_model(cfg, tmp_path / "m")
    rec = json.loads((tmp_path / "m" / "model.json").read_text())["confidence"]
    est = NetworkEstimator.load(tmp_path / "m", cfg, backend="eager")
    assert est.reject_below == rec["reject_below"] > rec["reject_below_by_share"]
    res = evaluate_set(est, stream(Sampler(cfg), 2000, 3, KEY_EVAL), "fresh")
    share_only = reject_summary(res.errors_px, res.confidence, rec["reject_below_by_share"])
    own = reject_summary(res.errors_px, res.confidence, rec["reject_below"])
    assert share_only["max_px"] > 10.0, share_only  # the gate by share alone passes gross errors here
    assert own["rejected_share"] > 10 * share_only["rejected_share"]
    assert own["accepted"] > 0 and own["max_px"] <= 2.5, own
    assert own["accepted_over_2px"] <= 5 < share_only["accepted_over_2px"]
