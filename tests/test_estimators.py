"""perception/estimators.py: the exact, noisy and network estimators behind one protocol."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from percopt_cli.core.config import config_to_dict, load_config
from percopt_cli.core.errors import ModelError
from percopt_cli.perception.estimators import ExactEstimator, NetworkEstimator, NoisyEstimator
from percopt_cli.perception.model import Architecture, build_model, save_model_dir

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_exact_estimator_returns_the_position():
    x = np.array([[0.1, -0.2, 3.0], [0.5, 0.4, -1.0]])
    np.testing.assert_array_equal(ExactEstimator().estimate(x), x[:, :2])


def test_bounded_noise_stays_within_its_radius_and_fills_the_disc():
    x = np.zeros((20_000, 3))
    e = NoisyEstimator(0.05, "bounded", np.random.default_rng(1)).estimate(x)
    r = np.linalg.norm(e, axis=1)
    assert r.max() <= 0.05 + 1e-12
    # Uniform on the disc: P(r <= 0.05 / sqrt(2)) = 1/2 (binomial sd 0.0035 at n = 20,000).
    assert abs(np.mean(r <= 0.05 / np.sqrt(2)) - 0.5) < 0.015


def test_gaussian_noise_has_the_stated_standard_deviation_and_bias_is_exact():
    e = NoisyEstimator(0.02, "gaussian", np.random.default_rng(2)).estimate(np.zeros((40_000, 2)))
    # The sample sd of 40,000 normals is within 1.5 % of sigma with overwhelming probability.
    np.testing.assert_allclose(e.std(axis=0), [0.02, 0.02], rtol=0.015)
    b = NoisyEstimator(0.03, "bias", direction=(0.0, 2.0)).estimate(np.ones((3, 2)))
    np.testing.assert_allclose(b, np.tile([1.0, 1.03], (3, 1)))


def _model_dir(tmp_path, cfg):
    arch = Architecture(head="heatmap", width=8, depth=(1,), stem="patch", stem_stride=4, image_size=cfg.camera.size)
    model = build_model(arch, seed=11)
    with torch.no_grad():  # a non-trivial heatmap so the estimate depends on the image
        model.head.conv.weight.normal_(generator=torch.Generator().manual_seed(0))
    model.set_normalization([100.0, 90.0, 80.0], [50.0, 40.0, 30.0])
    meta = {
        "camera": {"size": cfg.camera.size, "center": list(cfg.camera.center), "extent": cfg.camera.extent},
        "scene": config_to_dict(cfg.scene),
        "normalization": {"mean": [100.0, 90.0, 80.0], "std": [50.0, 40.0, 30.0]},
        "metrics": {"test": {"mean_m": 0.001}},
        "eps_hat": {"eps_hat_m": 0.004, "delta": 0.01},
    }
    save_model_dir(tmp_path, model, meta)
    return model.eval()


def test_network_estimator_maps_the_networks_pixels_to_metres_in_batches(tmp_path):
    cfg = load_config(None, ["camera.size=32", "camera.center=[0.1, -0.2]", "camera.extent=1.6"])
    model = _model_dir(tmp_path, cfg)
    images = np.random.default_rng(0).integers(0, 256, (9, 32, 32, 3), dtype=np.uint8)
    with torch.inference_mode():
        px = model(torch.from_numpy(images))["pixel"].double().numpy()
    # Pixel centres: a = a_min + (u + 1/2) s, b = b_max - (v + 1/2) s, s = extent / size.
    s = 1.6 / 32
    want = np.stack([0.1 - 0.8 + (px[:, 0] + 0.5) * s, -0.2 + 0.8 - (px[:, 1] + 0.5) * s], -1)
    est = NetworkEstimator.load(tmp_path, cfg, batch_size=4)
    assert est.needs_images and est.camera["size"] == 32
    assert est.eps_hat["eps_hat_m"] == 0.004 and est.metrics["test"]["mean_m"] == 0.001
    got = est.estimate(images)
    assert got.shape == (9, 2) and got.dtype == np.float64
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    # One image at a time gives the same numbers as batches of four.
    np.testing.assert_allclose(np.concatenate([est.estimate(images[i:i + 1]) for i in range(9)]), got, atol=1e-6)
    with pytest.raises(ValueError, match=r"expected uint8 images of shape \(N, 32, 32, 3\)"):
        est.estimate(images[:, :16])


def test_network_estimator_names_the_camera_or_scene_field_that_differs(tmp_path):
    cfg = load_config(None, ["camera.size=32"])
    _model_dir(tmp_path, cfg)
    with pytest.raises(ModelError, match=r"camera.extent is 2.0 but the config asks for 3.0; retrain or pass --set camera.extent=2.0"):
        NetworkEstimator.load(tmp_path, load_config(None, ["camera.size=32", "camera.extent=3.0"]))
    with pytest.raises(ModelError, match=r"camera.size is 32 but the config asks for 64"):
        NetworkEstimator.load(tmp_path, load_config(None, []))
    with pytest.raises(ModelError, match=r"scene.obstacles\[1\].radius is 0.05 in the model's training data but 0.06"):
        NetworkEstimator.load(tmp_path, load_config(None, ["camera.size=32", "scene.obstacles[1].radius=0.06"]))
    NetworkEstimator.load(tmp_path)  # without a config nothing is compared


def test_network_estimator_load_refuses_a_newer_model_format(tmp_path):
    cfg = load_config(None, ["camera.size=32"])
    _model_dir(tmp_path, cfg)
    meta = json.loads((tmp_path / "model.json").read_text())
    meta["format_version"] = 99
    (tmp_path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="format_version 99 is newer"):
        NetworkEstimator.load(tmp_path, cfg)


def test_estimate_with_confidence_keeps_the_estimate_and_adds_mass_times_consistency(tmp_path):
    cfg = load_config(None, ["camera.size=32", "perception.reject_below=0.3"])
    model = _model_dir(tmp_path, cfg)
    est = NetworkEstimator.load(tmp_path, cfg, batch_size=7)
    assert est.reject_below == 0.3 and est.device == "cpu" and est.batch_size == 7
    images = np.random.default_rng(3).integers(0, 256, (20, 32, 32, 3), dtype=np.uint8)
    pos, conf = est.estimate_with_confidence(images)
    np.testing.assert_array_equal(pos, est.estimate(images))
    assert conf.shape == (20,) and ((conf >= 0) & (conf <= 1)).all()
    # independently: the weight within RADIUS_PX of the estimate, times exp(-d / 1 px), d the
    # disagreement with the network on the image moved 2 px right and down (edges repeated)
    from percopt_cli.perception.confidence import CONSISTENCY_PX, RADIUS_PX

    moved = np.pad(images, ((0, 0), (2, 0), (2, 0), (0, 0)), mode="edge")[:, :32, :32]
    with torch.no_grad():
        out = model(torch.from_numpy(images))
        out2 = model(torch.from_numpy(np.ascontiguousarray(moved)))
    d = torch.linalg.norm(out["loc"] - out["pixel"][:, None], dim=-1)
    mass = (out["prob"] * (d <= RADIUS_PX)).sum(-1).double().numpy()
    dis = np.linalg.norm(out["pixel"].double().numpy() - (out2["pixel"].double().numpy() - 2), axis=1)
    np.testing.assert_allclose(conf, mass * np.exp(-dis / CONSISTENCY_PX), rtol=2e-5, atol=1e-8)  # batches of 7 vs 20
    assert conf.std() > 0  # it depends on the image


def test_the_second_view_moves_the_content_by_the_shift():
    from percopt_cli.perception.confidence import shifted

    x = np.random.default_rng(0).integers(0, 256, (3, 10, 12, 3), dtype=np.uint8)
    y = shifted(x, 2)
    np.testing.assert_array_equal(y[:, 2:, 2:], x[:, :-2, :-2])
    np.testing.assert_array_equal(y[:, :2, 2:], np.repeat(x[:, :1, :-2], 2, axis=1))
    np.testing.assert_array_equal(y[:, 2:, :2], np.repeat(x[:, :-2, :1], 2, axis=2))


def test_a_windowed_model_reports_the_mass_in_its_window(tmp_path):
    arch = Architecture(head="heatmap", width=8, depth=(1,), stem="patch", stem_stride=4, image_size=32, window=1)
    model = build_model(arch, seed=2)
    with torch.no_grad():
        model.head.conv.weight.normal_(generator=torch.Generator().manual_seed(1))
    save_model_dir(tmp_path, model, {"camera": {"size": 32, "center": [0.0, 0.0], "extent": 2.0},
                                     "normalization": {"mean": [0, 0, 0], "std": [1, 1, 1]}})
    est = NetworkEstimator.load(tmp_path)
    images = np.random.default_rng(4).integers(0, 256, (9, 32, 32, 3), dtype=np.uint8)
    _, conf = est.estimate_with_confidence(images)
    from percopt_cli.perception.confidence import shifted

    with torch.no_grad():
        out = model.eval()(torch.from_numpy(images))
        out2 = model(torch.from_numpy(shifted(images, 2)))
    p = out["prob"].numpy()
    peak = p.argmax(1)
    r, c = peak // 8, peak % 8
    mass = np.array([p[i].reshape(8, 8)[max(0, r[i] - 1):r[i] + 2, max(0, c[i] - 1):c[i] + 2].sum() for i in range(9)])
    dis = np.linalg.norm(out["pixel"].double().numpy() - out2["pixel"].double().numpy() + 2, axis=1)
    np.testing.assert_allclose(conf, mass * np.exp(-dis), rtol=1e-5)


def test_the_estimator_device_comes_from_the_config_and_cuda_without_cuda_is_refused(tmp_path):
    from percopt_cli.core.errors import ArgumentError

    cfg = load_config(None, ["camera.size=32"])
    _model_dir(tmp_path, cfg)
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert NetworkEstimator.load(tmp_path, load_config(None, ["camera.size=32", "perception.device=auto"])).device \
        == "cpu"
    with pytest.raises(ArgumentError) as exc:
        NetworkEstimator.load(tmp_path, load_config(None, ["camera.size=32", "perception.device=cuda"]))
    assert list(exc.value.problems) == ["perception.device: cuda: no CUDA device: use perception.device: cpu or auto"]
