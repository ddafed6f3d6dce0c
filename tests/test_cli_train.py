"""``percopt train`` and ``percopt evaluate`` through the CLI: outputs, bad input, Ctrl-C and --resume."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core.atomic import PARTIAL_TAG
from percopt_cli.core.config import load_config

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "roundabout.yaml"
DATA_SET = ["dataset.shard_size=256", "dataset.chunk_size=128", "dataset.workers=1"]
TRAIN = ["--quiet", "--threads", "1", "--set", "model.preset=tiny", "--set", "train.batch_size=32",
         "--set", "train.lr=0.02", "--set", "train.delta=0.05", "--set", "train.split=[0.1, 0.25, 0.15]"]
for s in DATA_SET:
    TRAIN += ["--set", s]


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


def error_lines(result) -> list[str]:
    return [line for line in result.stderr.splitlines() if line.startswith("error:")]


def leftovers(parent: Path, name: str) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name == name or p.name.startswith(f".{name}{PARTIAL_TAG}"))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two small datasets of the default experiment: 600 images (seed 0) and 300 (seed 1)."""
    from percopt_cli.io.dataset import write_dataset

    root = tmp_path_factory.mktemp("cli_train")
    write_dataset(load_config(CONFIG, DATA_SET), root / "d0", n=600, workers=1)
    write_dataset(load_config(CONFIG, DATA_SET, seed=1), root / "d1", n=300, workers=1)
    return root


@pytest.fixture(scope="module")
def model(data):
    out = data / "model"
    result = invoke("train", CONFIG, "--data", data / "d0", "--out", out, "--epochs", 3, *TRAIN)
    assert result.exit_code == 0, result.stderr
    return out, result


def test_train_writes_a_complete_model_directory(model, data):
    out, result = model
    assert sorted(p.name for p in out.iterdir()) == ["model.json", "model.pt", "train.mcap"]
    assert leftovers(data, "model") == ["model"]
    meta = json.loads((out / "model.json").read_text())
    for key in ("format_version", "architecture", "head", "camera", "normalization", "dataset", "training",
                "split", "metrics", "eps_hat"):
        assert key in meta, key
    assert meta["camera"] == {"size": 64, "center": [0.0, 0.0], "extent": 2.0}
    assert meta["dataset"]["manifest_hash"] == __import__("hashlib").sha256(
        (data / "d0" / "manifest.json").read_bytes()).hexdigest()
    sizes = meta["split"]["sizes"]
    assert sizes == {"train": 300, "val": 60, "calibration": 150, "test": 90}
    assert meta["metrics"]["test"]["n"] == 90 and meta["eps_hat"]["confidence"] == pytest.approx(0.95)
    assert "eps_hat =" in result.stdout and "test split" in result.stdout


def test_train_mcap_holds_the_training_curves(model):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    out, _ = model
    meta = json.loads((out / "model.json").read_text())
    with open(out / "train.mcap", "rb") as fh:
        reader = make_reader(fh)
        seen: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages():
            # protobuf doubles that Foxglove plots, decoded here from the schema bytes alone
            assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
            pool = descriptor_pool.DescriptorPool()
            for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                pool.Add(fd)
            desc = pool.FindMessageTypeByName(schema.name)
            assert all(f.type == descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE for f in desc.fields)
            rec = message_factory.GetMessageClass(desc).FromString(message.data)
            assert message.log_time == int(rec.step) * 10**9
            seen.setdefault(channel.topic, []).append(rec)
    assert set(seen) == {"/train/loss", "/val/error"}
    assert [r.epoch for r in seen["/val/error"]] == [0, 1, 2]
    assert seen["/val/error"][-1].step == meta["training"]["steps"] == 27  # 300 // 32 = 9 steps x 3 epochs
    assert all(r.loss > 0 for r in seen["/train/loss"])


def test_evaluate_on_the_training_dataset_reproduces_the_stored_test_metrics(model, data):
    out, _ = model
    result = invoke("evaluate", out, "--data", data / "d0", "--fresh", 0, "--json")
    assert result.exit_code == 0, result.stderr
    ev = json.loads(result.stdout)
    meta = json.loads((out / "model.json").read_text())
    assert ev["subset"].startswith("test split")
    for k, v in meta["metrics"]["test"].items():
        assert ev["metrics"][k] == pytest.approx(v, rel=1e-6), k
    assert ev["eps_hat"]["eps_hat_m"] == pytest.approx(meta["eps_hat"]["eps_hat_m"], rel=1e-6)


def test_evaluate_on_a_fresh_dataset_writes_the_error_map(model, data):
    out, _ = model
    dest = data / "eval1"
    result = invoke("evaluate", out, "--data", data / "d1", "--fresh", 400, "--out", dest)
    assert result.exit_code == 0, result.stderr
    assert sorted(p.name for p in dest.iterdir()) == ["confidence.png", "error_map.png", "error_map_centroid.png",
                                                       "errors.png", "evaluation.json", "worst.png"]
    for png in ("error_map.png", "errors.png", "worst.png", "confidence.png"):
        assert (dest / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ev = json.loads((dest / "evaluation.json").read_text())
    assert ev["subset"] == "all images" and ev["metrics"]["n"] == 300
    assert 0.0 <= ev["model_eps_hat_coverage"] <= 1.0
    assert [s["name"] for s in ev["sets"]] == ["all images", "400 fresh images"]
    fresh = ev["sets"][1]
    assert fresh["tail"]["n"] == 400 and len(fresh["worst"]) == 25
    assert fresh["worst"][0]["error_px"] == pytest.approx(fresh["tail"]["max_px"])
    assert fresh["eps_hat_levels"]["0.01"]["needed"] == 99 and fresh["eps_hat_levels"]["0.001"]["eps_hat_m"] is None
    assert fresh["confidence"]["tradeoff"][0]["rejected_share"] == 0.0
    again = invoke("evaluate", out, "--data", data / "d1", "--out", dest)
    assert again.exit_code == 2 and "already exists" in error_lines(again)[0]


# --------------------------------------------------------------------------- bad input


def _copy(data: Path, name: str, tmp_path: Path) -> Path:
    dst = tmp_path / name
    shutil.copytree(data / "d0", dst)
    return dst


def _corrupt(kind: str, data: Path, tmp_path: Path) -> Path:
    if kind == "missing":
        return tmp_path / "nothing-here"
    d = _copy(data, "bad", tmp_path)
    if kind == "no manifest":
        (d / "manifest.json").unlink()
    elif kind == "checksum":
        f = d / "images-00001.npy"
        b = bytearray(f.read_bytes())
        b[-100] ^= 0xFF
        f.write_bytes(bytes(b))
    elif kind == "truncated":
        f = d / "images-00001.npy"
        f.write_bytes(f.read_bytes()[:-5000])
    return d


@pytest.mark.parametrize(
    "kind,needle",
    [("missing", "dataset directory not found"), ("no manifest", "manifest.json: missing"),
     ("checksum", "SHA-256"), ("truncated", "images-00001.npy")],
)
def test_train_refuses_a_missing_or_corrupt_dataset(kind, needle, data, tmp_path):
    d = _corrupt(kind, data, tmp_path)
    result = invoke("train", CONFIG, "--data", d, "--out", tmp_path / "m", "--epochs", 1, *TRAIN)
    assert result.exit_code == 2
    lines = error_lines(result)
    assert len(lines) == 1 and needle in lines[0], result.stderr
    assert "Traceback" not in result.stderr
    assert leftovers(tmp_path, "m") == []


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--set", "camera.extent=2.5"], "camera.extent is 2.0 but the config asks for 2.5"),
        (["--budget", "soon"], "--budget 'soon': not a duration"),
        (["--steps", "5", "--epochs", "1"], "give one of them, not both"),
        (["--set", "model.head=segment"], "model.head"),
        (["--set", "model.preset=huge"], "model.preset"),
        (["--set", "train.split=[0.5, 0.3, 0.3]"], "train.split"),
    ],
)
def test_train_refuses_bad_input_in_one_line_and_writes_nothing(extra, needle, data, tmp_path):
    args = ["train", CONFIG, "--data", data / "d0", "--out", tmp_path / "m", *TRAIN, *extra]
    if "--budget" not in extra and "--epochs" not in extra:
        args += ["--epochs", "1"]
    result = invoke(*args)
    assert result.exit_code == 2, result.stdout
    lines = error_lines(result)
    assert len(lines) == 1 and needle in lines[0], result.stderr
    assert leftovers(tmp_path, "m") == []


def test_train_refuses_an_existing_output_without_force(model, data):
    out, _ = model
    before = (out / "model.pt").read_bytes()
    result = invoke("train", CONFIG, "--data", data / "d0", "--out", out, "--epochs", 1, *TRAIN)
    assert result.exit_code == 2 and "already exists; pass --force" in error_lines(result)[0]
    assert (out / "model.pt").read_bytes() == before


def test_train_without_data_renders_fresh_images_and_evaluate_reads_them_back(tmp_path):
    out = tmp_path / "fresh"
    sets = ["--set", "dataset.n=320", "--set", "train.calibration=150", "--set", "train.max_test=120"]
    result = invoke("train", CONFIG, "--out", out, "--epochs", 1, *TRAIN, *sets)
    assert result.exit_code == 0, result.stderr
    assert "on fresh images" in result.stdout
    meta = json.loads((out / "model.json").read_text())
    assert meta["training"]["mode"] == "fresh" and meta["calibration"]["n"] == 150
    ev = invoke("evaluate", out, "--fresh", 200, "--json")
    assert ev.exit_code == 0, ev.stderr
    rec = json.loads(ev.stdout)
    assert [s["name"] for s in rec["sets"]] == ["held-out test set (re-rendered)", "200 fresh images"]
    assert rec["sets"][0]["tail"]["n"] == 120
    # the re-rendered test set is the one training measured
    assert rec["sets"][0]["metrics"]["mean_m"] == pytest.approx(meta["metrics"]["test"]["mean_m"], rel=1e-6)
    # --reject-below auto: the model's own threshold, from its calibration images
    auto = json.loads(invoke("evaluate", out, "--fresh", 200, "--json", "--reject-below", "auto").stdout)
    assert auto["sets"][1]["confidence"]["reject_below"] == pytest.approx(meta["confidence"]["reject_below"])
    for bad in ("1.5", "fast"):
        r = invoke("evaluate", out, "--fresh", 200, "--reject-below", bad, "--out", tmp_path / "ev")
        assert r.exit_code == 2 and error_lines(r) == [f"error: --reject-below {bad}: must be a number in [0, 1] "
                                                       "or auto"], r.stderr
    assert not (tmp_path / "ev").exists()


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--set", "perception.reject_below=1.5"], "perception.reject_below"),
        (["--set", "perception.reject_below=-0.1"], "perception.reject_below"),
        (["--set", "train.delta=0.0001"], "needs at least 9,999 calibration images, the calibration set has 150"),
        (["--set", "train.fresh.hard_effects={jpeg: {quality: 0}}"], "train.fresh.hard_effects.jpeg.quality"),
    ],
)
def test_fresh_training_refuses_bad_input_in_one_line_and_writes_nothing(extra, needle, tmp_path):
    result = invoke("train", CONFIG, "--out", tmp_path / "m", "--epochs", 1, *TRAIN, "--set", "dataset.n=320",
                    "--set", "train.calibration=150", *extra)
    assert result.exit_code == 2, result.stdout
    lines = error_lines(result)
    assert len(lines) == 1 and needle in lines[0], result.stderr
    assert leftovers(tmp_path, "m") == []


def test_evaluate_refuses_a_calibration_set_too_small_for_delta_naming_the_count(model, data, tmp_path):
    out, _ = model
    result = invoke("evaluate", out, "--data", data / "d1", "--fresh", 0, "--delta", 0.0001, "--out", tmp_path / "ev")
    assert result.exit_code == 2
    lines = error_lines(result)
    assert len(lines) == 1 and "--delta 0.0001: eps_hat at this level needs at least 9,999 calibration images, " \
        "the evaluated set (all images) has 300" in lines[0], result.stderr
    assert leftovers(tmp_path, "ev") == []


def test_evaluate_refuses_a_dataset_of_another_scene_naming_the_field(model, tmp_path):
    from percopt_cli.io.dataset import write_dataset

    out, _ = model
    other = tmp_path / "other"
    write_dataset(load_config(CONFIG, [*DATA_SET, "scene.obstacles[1].radius=0.06"]), other, n=64, workers=1)
    result = invoke("evaluate", out, "--data", other, "--fresh", 0, "--out", tmp_path / "ev")
    assert result.exit_code == 2
    lines = error_lines(result)
    assert len(lines) == 1 and "scene.obstacles[1].radius is 0.05 in the model's training data but 0.06" in lines[0]
    assert leftovers(tmp_path, "ev") == []


def test_train_refuses_cuda_on_a_machine_without_it(data, tmp_path):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    result = invoke("train", CONFIG, "--data", data / "d0", "--out", tmp_path / "m", "--epochs", 1, "--device", "cuda",
                    *TRAIN)
    assert result.exit_code == 2 and "no CUDA device" in error_lines(result)[0]
    assert leftovers(tmp_path, "m") == []
    result = invoke("train", CONFIG, "--out", tmp_path / "m", "--epochs", 1, "--set", "train.device=cuda", *TRAIN)
    assert result.exit_code == 2
    assert error_lines(result) == ["error: train.device: cuda: no CUDA device: use train.device: cpu or auto"]
    assert leftovers(tmp_path, "m") == []


def _broken_model(kind: str, src: Path, tmp_path: Path) -> Path:
    d = tmp_path / "broken"
    shutil.copytree(src, d)
    meta = json.loads((d / "model.json").read_text())
    if kind == "incomplete":
        (d / "model.pt").unlink()
    elif kind == "newer":
        meta["format_version"] = 1000
    elif kind == "mismatch":
        meta["architecture"]["width"] = 12
    elif kind == "pickle":
        state = torch.load(d / "model.pt", weights_only=True)
        state["code"] = os.system  # a pickled callable: loading it could run code
        torch.save(state, d / "model.pt")
    (d / "model.json").write_text(json.dumps(meta))
    return d


@pytest.mark.parametrize(
    "kind,needle",
    [("incomplete", "incomplete model directory, model.pt missing"), ("newer", "format_version 1000 is newer"),
     ("mismatch", "weights do not match the architecture"), ("pickle", "refused, the file holds more than tensors")],
)
def test_evaluate_refuses_a_bad_model_directory(kind, needle, model, data, tmp_path):
    out, _ = model
    d = _broken_model(kind, out, tmp_path)
    result = invoke("evaluate", d, "--data", data / "d1", "--out", tmp_path / "ev")
    assert result.exit_code == 2
    lines = error_lines(result)
    assert len(lines) == 1 and needle in lines[0], result.stderr
    assert leftovers(tmp_path, "ev") == []


# --------------------------------------------------------------------------- Ctrl-C and --resume


def test_ctrl_c_saves_a_checkpoint_exits_130_and_resume_matches_an_uninterrupted_run(data, tmp_path):
    args = ["train", str(CONFIG), "--data", str(data / "d0"), "--epochs", "12", *TRAIN]
    out = tmp_path / "m"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "percopt_cli", *args, "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    deadline = time.monotonic() + 600  # a loaded machine starts slowly (imports, the time estimate)
    while time.monotonic() < deadline and proc.poll() is None:
        if any((p / "checkpoint.pt").exists() for p in tmp_path.glob(f".m{PARTIAL_TAG}*")):
            break
        time.sleep(0.02)
    assert proc.poll() is None, "training finished before it could be interrupted"
    assert any((p / "checkpoint.pt").exists() for p in tmp_path.glob(f".m{PARTIAL_TAG}*")), "no checkpoint yet"
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "checkpoint saved" in stderr and "--resume" in stderr
    partial = [p for p in tmp_path.iterdir() if p.name.startswith(f".m{PARTIAL_TAG}")]
    assert not out.exists() and len(partial) == 1 and (partial[0] / "checkpoint.pt").is_file()
    ck = torch.load(partial[0] / "checkpoint.pt", weights_only=True)
    assert 0 < ck["step"] < 12 * 9

    resumed = invoke(*args, "--out", out, "--resume")
    assert resumed.exit_code == 0, resumed.stderr
    assert "resumed" in resumed.stdout
    assert leftovers(tmp_path, "m") == ["m"]
    straight = invoke(*args, "--out", tmp_path / "m2")
    assert straight.exit_code == 0, straight.stderr
    a = torch.load(out / "model.pt", weights_only=True)
    b = torch.load(tmp_path / "m2" / "model.pt", weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (out / "model.json").read_bytes() == (tmp_path / "m2" / "model.json").read_bytes()


def test_train_json_is_the_model_directory_s_record(data, tmp_path):
    out = tmp_path / "m"
    res = invoke("train", CONFIG, "--data", data / "d0", "--out", out, "--epochs", 1, "--json", *TRAIN)
    assert res.exit_code == 0, res.stderr
    got = json.loads(res.stdout)
    meta = json.loads((out / "model.json").read_text())
    assert got["out"] == str(out) and got["training_data"] == str(data / "d0") and got["stopped_by"] == "epochs"
    assert got["metrics"] == meta["metrics"] and got["eps_hat"] == meta["eps_hat"]
    assert got["architecture"] == meta["architecture"] and got["steps"] > 0
