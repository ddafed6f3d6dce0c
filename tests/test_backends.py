"""perception/backends.py: every inference backend against eager fp32, and auto's rule."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core.config import PerceptionConfig, config_to_dict, load_config
from percopt_cli.core.errors import ConfigError
from percopt_cli.perception import backends as B
from percopt_cli.perception.estimators import NetworkEstimator
from percopt_cli.perception.model import Architecture, build_model, save_model_dir

pytestmark = pytest.mark.usefixtures("one_torch_thread")

HAVE_ORT = B.unavailable("onnx") is None
ROOT = Path(__file__).resolve().parents[1]


def _net(head: str = "heatmap", window: int = 0, size: int = 32, seed: int = 3, width: int = 8,
         depth: tuple[int, ...] = (1, 1)):
    """A small network whose outputs depend on the image (random heatmap weights, trained-like BN stats)."""
    n_classes = 5 if head == "cells" else 0
    arch = Architecture(head=head, width=width, depth=depth, stem="patch", stem_stride=4, image_size=size,
                        n_classes=n_classes, window=window)
    model = build_model(arch, seed=seed)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):  # non-trivial batch norms, so freezing them is tested
                m.weight.uniform_(0.5, 1.5, generator=g)
                m.bias.uniform_(-0.2, 0.2, generator=g)
                m.running_mean.uniform_(-0.5, 0.5, generator=g)
                m.running_var.uniform_(0.5, 2.0, generator=g)
        for p in model.head.parameters():
            p.normal_(0.0, 0.5, generator=g)
        if head == "cells":
            model.set_cells(np.random.default_rng(seed).uniform(0, size, (n_classes, 2)))
    model.set_normalization([100.0, 90.0, 80.0], [50.0, 40.0, 30.0])
    return model.eval()


def _images(n: int, size: int = 32, seed: int = 0) -> np.ndarray:
    """Blobby images (smoothed noise), closer to a camera's than white noise."""
    x = np.random.default_rng(seed).uniform(0, 255, (n, size // 4, size // 4, 3))
    x = np.repeat(np.repeat(x, 4, axis=1), 4, axis=2)
    return np.clip(x + np.random.default_rng(seed + 1).normal(0, 12, x.shape), 0, 255).astype(np.uint8)


ONE_STAGE = {"width": 16, "depth": (2,)}
"""A one-stage network with a patch stem (the default preset's shape)."""


def _eager(model, images):
    with torch.inference_mode():
        return model(torch.from_numpy(images))


@pytest.mark.parametrize("head,window", [("heatmap", 0), ("heatmap", 1), ("cells", 0), ("regress", 0)])
@pytest.mark.parametrize("name", [n for n in B.LOSSLESS if n != "eager"])
def test_lossless_backends_agree_with_eager_on_every_output_and_batch_size(name, head, window):
    if B.unavailable(name):
        pytest.skip(B.unavailable(name))
    model = _net(head, window)
    backend = B.build(name, model)
    for n in (1, 37):  # traced and exported with 2 images: other batch sizes must run the same graph
        images = _images(n, seed=n)
        ref = _eager(model, images)
        with torch.inference_mode():
            got = backend(images)
        assert set(got) == set(B.output_keys(model.arch))
        # fp32 rounding only (summation order), far below AGREE_PX (1e-3 px) on [0, 32).
        np.testing.assert_allclose(got["pixel"].numpy(), ref["pixel"].numpy(), atol=1e-4, rtol=0)
        for key in set(got) - {"pixel", "near"}:
            np.testing.assert_allclose(got[key].numpy(), ref[key].numpy(), atol=1e-5, rtol=1e-5, err_msg=key)
        if "near" in got:
            np.testing.assert_array_equal(got["near"].numpy(), ref["near"].numpy())


def test_estimator_on_each_lossless_backend_gives_eagers_positions_and_confidence(tmp_path):
    cfg = load_config(None, ["camera.size=32"])
    model = _net("heatmap", 1, **ONE_STAGE)
    save_model_dir(tmp_path, model, {
        "camera": {"size": 32, "center": list(cfg.camera.center), "extent": cfg.camera.extent},
        "scene": config_to_dict(cfg.scene), "normalization": {"mean": [100.0, 90.0, 80.0], "std": [50.0, 40.0, 30.0]},
    })
    images = _images(40)
    ref = NetworkEstimator.load(tmp_path, backend="eager", batch_size=16)
    assert ref.backend == "eager"
    p0, c0 = ref.estimate_with_confidence(images)
    m_per_px = cfg.camera.extent / 32
    for name in B.LOSSLESS:
        if B.unavailable(name):
            continue
        est = NetworkEstimator.load(tmp_path, backend=name, batch_size=16)
        assert est.backend == name
        p, c = est.estimate_with_confidence(images)
        np.testing.assert_allclose(p, p0, atol=1e-4 * m_per_px, rtol=0)
        # confidence = mass * exp(-d / 1 px): a 1e-4 px change in d moves it by at most 1e-4
        np.testing.assert_allclose(c, c0, atol=2e-4, rtol=0)
        np.testing.assert_allclose(est.estimate(images[:3]), p0[:3], atol=1e-4 * m_per_px, rtol=0)


@pytest.mark.skipif(not HAVE_ORT, reason="onnxruntime not installed")
def test_onnx_gives_the_same_bits_for_any_thread_count_and_batch_split():
    model = _net("heatmap", 1)
    backend = B.build("onnx", model)
    images = _images(130)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(2)  # 130 images: sliced, 8 slices of 17 (and 11) over 2 threads
        two = backend(images)["pixel"].numpy()
        small = backend(images[:40])["pixel"].numpy()  # under 2 slices of 16 per thread: whole, 2 intra-op threads
    finally:
        torch.set_num_threads(old)
    one = np.concatenate([backend(images[i:i + 7])["pixel"].numpy() for i in range(0, 130, 7)])
    np.testing.assert_array_equal(one, two)
    np.testing.assert_array_equal(one[:40], small)
    assert set(backend._sessions) == {1, 2}


def test_int8_is_quantized_and_close_to_eager_on_images_like_its_calibration():
    if B.unavailable("int8"):
        pytest.skip(B.unavailable("int8"))
    model = _net("heatmap", 0)
    backend = B.build("int8", model, calibration=_images(128, seed=5))
    kinds = {type(m).__module__ for m in backend.module.modules()}
    assert any("quantized" in k for k in kinds), kinds  # the body runs int8 kernels, not fp32
    images = _images(64, seed=9)
    with torch.inference_mode():
        got, ref = backend(images)["pixel"].numpy(), _eager(model, images)["pixel"].numpy()
    d = np.abs(got - ref)
    # 8-bit activations: a small, nonzero shift (on the default trained network: max 0.19 px at 4,096
    # fresh images, benchmarks/bench_inference.py); here a loose bound of half a pixel on a 32 px image.
    assert 0 < d.max() < 0.5
    with pytest.raises(ConfigError, match="calibration"):
        B.build("int8", model)


def test_bf16_is_refused_without_the_cpu_flag_and_runs_with_it():
    model = _net("heatmap", 0)
    with pytest.raises(ConfigError) as exc:
        B.build("bf16", model, flags=frozenset({"avx2", "fma"}))
    assert "bf16 instructions" in str(exc.value)
    backend = B.build("bf16", model, flags=frozenset({"avx2", "avx512_bf16"}))
    images = _images(4)
    with torch.inference_mode():
        got, ref = backend(images)["pixel"].numpy(), _eager(model, images)["pixel"].numpy()
    assert got.dtype == np.float32 and np.abs(got - ref).max() < 1.0  # bfloat16: ~3 significant digits
    # bf16 and int8 are lossy: never auto's, whatever the CPU has
    assert B.auto_name(flags=frozenset({"avx512_bf16", "amx_bf16"})) in B.LOSSLESS


def test_auto_is_the_fixed_order_onnx_jit_eager_and_eager_off_the_cpu(monkeypatch):
    assert B.AUTO_ORDER == ("onnx", "jit", "eager") and set(B.AUTO_ORDER) <= set(B.LOSSLESS)
    assert B.auto_name("cuda") == "eager"
    assert B.auto_name() == ("onnx" if HAVE_ORT else "jit")
    monkeypatch.setattr(B, "unavailable", lambda name, device="cpu", flags=None: "no" if name != "eager" else None)
    assert B.auto_name() == "eager"  # nothing else runs: eager, never an error


def test_without_onnxruntime_auto_and_the_estimator_fall_back_and_onnx_is_one_line(monkeypatch, tmp_path):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnxruntime" else real(name, *a))
    assert "pip install onnxruntime onnx" in B.unavailable("onnx")
    assert B.auto_name() == "jit"
    with pytest.raises(ConfigError, match=r"perception.backend: onnx needs onnxruntime"):
        B.build("onnx", _net())


def test_config_names_exactly_the_backends():
    field = PerceptionConfig.model_fields["backend"]
    assert tuple(field.annotation.__args__) == B.CHOICES and field.default == "auto"


def _model_dir(tmp_path):
    """A model directory of :func:`_net` for the roundabout's scene at 32 px."""
    model = tmp_path / "model"
    model.mkdir()
    cfg = load_config(ROOT / "configs" / "roundabout.yaml", ["camera.size=32"])
    save_model_dir(model, _net(), {
        "camera": {"size": 32, "center": list(cfg.camera.center), "extent": cfg.camera.extent},
        "scene": config_to_dict(cfg.scene), "normalization": {"mean": [0, 0, 0], "std": [1, 1, 1]},
    })
    return model


@pytest.mark.parametrize("value,expect", [
    ("fast", "perception.backend: Input should be 'auto'"), ("bf16", None),
])
def test_bad_backend_is_one_config_line_exit_2_and_nothing_written(tmp_path, value, expect):
    if value == "bf16" and any(f in B.cpu_flags() for f in B.BF16_FLAGS):
        pytest.skip("this CPU has bf16 instructions")
    model = _model_dir(tmp_path)
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["simulate", str(ROOT / "configs" / "roundabout.yaml"), "--out", str(out),
                                 "--model", str(model), "--set", "perception.kind=network", "--set", "camera.size=32",
                                 "--set", f"perception.backend={value}", "--set", "simulation.horizon=2"],
                           catch_exceptions=False)
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert r.exit_code == 2 and len(errors) == 1, r.stderr
    assert (expect or "perception.backend: bf16 needs a CPU with bf16 instructions") in errors[0]
    assert not out.exists()


def test_simulate_reports_the_backend_and_the_inference_share_and_is_reproducible_given_it(tmp_path):
    import json

    model = tmp_path / "model"
    model.mkdir()
    cfg = load_config(ROOT / "configs" / "roundabout.yaml", ["camera.size=32"])
    save_model_dir(model, _net("heatmap", 1), {
        "camera": {"size": 32, "center": list(cfg.camera.center), "extent": cfg.camera.extent},
        "scene": config_to_dict(cfg.scene), "normalization": {"mean": [100.0, 90.0, 80.0], "std": [50.0, 40.0, 30.0]},
        "confidence": {"reject_below": 0.65},  # what perception.reject_below: auto (the default) reads
    })

    def run(out, backend):
        r = CliRunner().invoke(app, ["simulate", str(ROOT / "configs" / "roundabout.yaml"), "--out", str(out),
                                     "--model", str(model), "--threads", "1", "--episodes", "3",
                                     "--set", "perception.kind=network", "--set", "camera.size=32",
                                     "--set", f"perception.backend={backend}", "--set", "simulation.horizon=4"],
                               catch_exceptions=False)
        assert r.exit_code in (0, 1), r.stderr
        return r, json.loads((out / "summary.json").read_text())["loops"]

    r, loops = run(tmp_path / "auto", "auto")
    timings = loops["perception"]["timings"]
    chosen = timings["inference_backend"]
    assert chosen in B.LOSSLESS and f"inference backend: {chosen} (auto" in r.stderr
    assert 0 < timings["inference_share"] < 1
    assert timings["inference_share"] == pytest.approx(timings["inference"] / sum(
        v for k, v in timings.items() if k not in ("inference_share", "inference_backend")))
    assert "inference_backend" not in loops["oracle"]["timings"]  # the exact twin runs no network
    # auto's choice named explicitly reproduces the run (run.mcap differs only in the config it stores) ...
    from percopt_cli.io.runread import read_run

    run(tmp_path / "pinned", chosen)
    a, p = (read_run(tmp_path / d / "run.mcap").run.perception for d in ("auto", "pinned"))
    for name in ("x", "x_hat", "u", "confidence", "held", "fault"):
        np.testing.assert_array_equal(getattr(a, name), getattr(p, name), err_msg=name)
    # ... and the same config, seed and backend give the same bytes
    run(tmp_path / "again", chosen)
    assert (tmp_path / "again" / "run.mcap").read_bytes() == (tmp_path / "pinned" / "run.mcap").read_bytes()


def test_simulate_threads_reach_torch_loaded_after_the_option(tmp_path):
    """--threads is set before torch is imported; the network loop must still run on that many threads."""
    import subprocess
    import sys

    model = _model_dir(tmp_path)
    code = (
        "import sys; from percopt_cli.cli.main import app\n"
        "assert 'torch' not in sys.modules\n"
        "try:\n"
        f"    app([\"simulate\", {str(ROOT / 'configs' / 'roundabout.yaml')!r}, \"--out\", {str(tmp_path / 'run')!r},"
        f" \"--model\", {str(model)!r}, \"--threads\", \"1\", \"--episodes\", \"1\", \"--set\", \"perception.kind=network\","
        " \"--set\", \"camera.size=32\", \"--set\", \"perception.backend=eager\", \"--set\", \"simulation.horizon=1\"],"
        " standalone_mode=False)\n"
        "finally:\n"
        "    import torch; print('threads', torch.get_num_threads())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert "threads 1" in out.stdout, out.stdout + out.stderr
