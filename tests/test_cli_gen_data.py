"""`percopt gen-data` through the CLI: success, --verify, and every bad input (one line, exit 2, nothing written)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from percopt_cli.cli.main import app

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "roundabout.yaml"
runner = CliRunner()


def _run(*args: str):
    return runner.invoke(app, ["gen-data", *[str(a) for a in args]])


def _one_error(res, text: str) -> None:
    assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith("error: ") and text in lines[0], lines[0]
    assert "Traceback" not in res.stderr + res.stdout


def test_gen_data_writes_verifies_and_previews(tmp_path):
    out = tmp_path / "data"
    res = _run(CONFIG, "--out", out, "--n", 120, "--seed", 3, "--workers", 2, "--preview",
               "--set", "dataset.shard_size=50", "--threads", 1)
    assert res.exit_code == 0, res.stderr
    assert f"wrote {out}" in res.stdout and "120 images 64x64 in 3 shard(s)" in res.stdout
    m = json.loads((out / "manifest.json").read_text())
    assert m["seed"] == 3 and m["n"] == 120 and len(m["shards"]) == 3
    import cv2

    prev = cv2.imread(str(out / "preview.png"))
    assert prev is not None and prev.shape[0] > 256
    res = _run("--verify", out)
    assert res.exit_code == 0 and "ok:" in res.stdout and "9 shard files" in res.stdout
    # --force replaces; the same seed gives the same bytes
    before = (out / "images-00001.npy").read_bytes()
    res = _run(CONFIG, "--out", out, "--n", 120, "--seed", 3, "--workers", 1, "--set", "dataset.shard_size=50", "--force")
    assert res.exit_code == 0 and (out / "images-00001.npy").read_bytes() == before
    assert not (out / "preview.png").exists()


def test_verify_detects_corruption_and_config_mismatch(tmp_path):
    out = tmp_path / "data"
    assert _run(CONFIG, "--out", out, "--n", 40).exit_code == 0
    _one_error(_run("--verify", out, CONFIG, "--set", "camera.size=96"), "camera.size is 64 but the config asks for 96")
    arr = np.load(out / "states-00000.npy")
    arr[0, 0] += 1
    np.save(out / "states-00000.npy", arr)
    _one_error(_run("--verify", out), "states-00000.npy: SHA-256 is")
    _one_error(_run("--verify", tmp_path / "none"), "dataset directory not found")


@pytest.mark.parametrize(
    "make, args, text",
    [
        (None, ["{tmp}/none.yaml", "--out", "{tmp}/d"], "none.yaml: config file not found"),
        ("camera:\n  size: [64\n", ["{cfg}", "--out", "{tmp}/d"], "x.yaml:3:1: YAML syntax error"),
        ("camera:\n  zoom: 2\n", ["{cfg}", "--out", "{tmp}/d"], "x.yaml:2: camera.zoom: unknown key"),
        ("camera:\n  size: large\n", ["{cfg}", "--out", "{tmp}/d"], "x.yaml:2: camera.size: Input should be a valid integer"),
        ("camera:\n  size: 0\n", ["{cfg}", "--out", "{tmp}/d"], "x.yaml:2: camera.size: must be >= 16 (got 0)"),
        ("scene:\n  start: [-1.5, -0.14, 0.0]\n", ["{cfg}", "--out", "{tmp}/d"], "start: [-1.5, -0.14] is outside the workspace"),
        ("scene:\n  waypoints: [[-0.33, 0.0]]\n", ["{cfg}", "--out", "{tmp}/d"], "waypoints[0]: [-0.33, 0.0] lies inside obstacles[1] (parked)"),
        ("camera:\n  center: [9.0, 9.0]\n  extent: 2.0\n", ["{cfg}", "--out", "{tmp}/d"], "sees none of the road"),
        (None, ["{config}", "--out", "{tmp}/d", "--n", "0"], "--n: must be a positive number of images (got 0)"),
        (None, ["{config}", "--out", "{tmp}/d", "--n", "-5"], "--n: must be a positive number of images (got -5)"),
        (None, ["{config}", "--out", "{tmp}/d", "--workers", "0"], "--workers: must be at least 1 (got 0)"),
        (None, ["{config}", "--out", "{tmp}/d", "--set", "camera.size=abc"], "--set: camera.size: Input should be a valid integer"),
        (None, ["{config}", "--out", "{tmp}/no/such/d"], "parent directory"),
        (None, ["{config}"], "--out: missing"),
    ],
)
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, make, args, text):
    cfg = tmp_path / "x.yaml"
    if make is not None:
        cfg.write_text(make)
    subs = {"{tmp}": str(tmp_path), "{cfg}": str(cfg), "{config}": str(CONFIG)}
    argv = []
    for a in args:
        for k, v in subs.items():
            a = a.replace(k, v)
        argv.append(a)
    before = sorted(p.name for p in tmp_path.iterdir())
    _one_error(_run(*argv), text)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written, no partial left


def test_existing_output_and_file_output(tmp_path):
    out = tmp_path / "d"
    out.mkdir()
    _one_error(_run(CONFIG, "--out", out, "--n", 5), "output directory already exists; pass --force to replace it")
    f = tmp_path / "f"
    f.write_text("x")
    _one_error(_run(CONFIG, "--out", f, "--n", 5, "--force"), "is a file, not a directory")
    assert f.read_text() == "x"


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_parent(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        _one_error(_run(CONFIG, "--out", ro / "d", "--n", 5), "is not writable")
    finally:
        ro.chmod(0o755)


def test_gen_data_and_config_show_speak_json(tmp_path):
    """--json: one JSON object on stdout that says what was written (and the resolved config)."""
    import json

    from typer.testing import CliRunner

    from percopt_cli.cli.main import app

    cfg = Path(__file__).resolve().parents[1] / "configs" / "roundabout.yaml"
    r = CliRunner().invoke(app, ["gen-data", str(cfg), "--out", str(tmp_path / "d"), "--n", "40", "--workers", "1",
                                 "--set", "render.difficulty=paper", "--json"])
    assert r.exit_code == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["out"] == str(tmp_path / "d") and got["n"] == 40 and got["image_shape"] == [64, 64, 3]
    r = CliRunner().invoke(app, ["gen-data", "--verify", str(tmp_path / "d"), "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["ok"] is True
    r = CliRunner().invoke(app, ["config", "show", str(cfg), "--json", "--set", "camera.size=32"])
    assert r.exit_code == 0 and json.loads(r.stdout)["camera"]["size"] == 32


def test_python_dash_m_names_the_program_percopt():
    """``python -m percopt_cli`` speaks as ``percopt``: its usage line and its usage errors' hint."""
    import subprocess
    import sys

    run = dict(capture_output=True, text=True, timeout=120)
    helped = subprocess.run([sys.executable, "-m", "percopt_cli", "--help"], **run)
    assert helped.returncode == 0 and helped.stdout.startswith("Usage: percopt [OPTIONS] COMMAND")
    bad = subprocess.run([sys.executable, "-m", "percopt_cli", "train"], **run)
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == ["error: Missing argument 'CONFIG'. (see: percopt train --help)"]
