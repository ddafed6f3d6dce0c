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
        "confidence": {"reject_below": 0.65},  # what perception.reject_below: auto (the default) reads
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


def _manual_views(images):
    """The four views of confidence.views for stride 4, built independently: 2 px right, 2 px down, both, mirrored."""
    def pad(x, dx, dy):
        return np.ascontiguousarray(np.pad(x, ((0, 0), (dy, 0), (dx, 0), (0, 0)), mode="edge")[:, :x.shape[1], :x.shape[2]])
    return [(pad(images, 2, 0), (2, 0), False), (pad(images, 0, 2), (0, 2), False), (pad(images, 2, 2), (2, 2), False),
            (np.ascontiguousarray(images[:, :, ::-1]), (0, 0), True)]


def _manual_agreement(model, images, first_pixel):
    """mean over the views of exp(-d / 2 px), each view run alone and its estimate mapped back by hand."""
    w = images.shape[2]
    terms = []
    for view, (dx, dy), mirrored in _manual_views(images):
        with torch.no_grad():
            p = model(torch.from_numpy(view))["pixel"].double().numpy()
        if mirrored:
            p[:, 0] = w - 1 - p[:, 0]
        back = p - np.array([dx, dy], dtype=np.float64)
        terms.append(np.exp(-np.linalg.norm(first_pixel - back, axis=1) / 2.0))
    return np.mean(terms, axis=0)


def test_estimate_with_confidence_keeps_the_estimate_and_adds_mass_times_consistency(tmp_path):
    cfg = load_config(None, ["camera.size=32", "perception.reject_below=0.3"])
    model = _model_dir(tmp_path, cfg)
    est = NetworkEstimator.load(tmp_path, cfg, batch_size=7, backend="eager")
    assert est.reject_below == 0.3 and est.device == "cpu" and est.batch_size == 7
    images = np.random.default_rng(3).integers(0, 256, (20, 32, 32, 3), dtype=np.uint8)
    pos, conf = est.estimate_with_confidence(images)
    np.testing.assert_array_equal(pos, est.estimate(images))
    assert conf.shape == (20,) and ((conf >= 0) & (conf <= 1)).all()
    # independently: the weight within RADIUS_PX of the estimate, times the mean over the four
    # views (2 px right, down, both; mirrored) of exp(-d / 2 px), d the view's disagreement
    from percopt_cli.perception.confidence import CONSISTENCY_PX, RADIUS_PX

    assert CONSISTENCY_PX == 2.0
    with torch.no_grad():
        out = model(torch.from_numpy(images))
    d = torch.linalg.norm(out["loc"] - out["pixel"][:, None], dim=-1)
    mass = (out["prob"] * (d <= RADIUS_PX)).sum(-1).double().numpy()
    agree = _manual_agreement(model, images, out["pixel"].double().numpy())
    assert (mass < 0.996).all()  # an untrained network: every image's mass is doubtful, every image gets its views
    np.testing.assert_allclose(conf, mass * agree, rtol=2e-5, atol=1e-8)  # batches of 7 (x4 views) vs 20
    assert conf.std() > 0  # it depends on the image


def test_the_views_run_only_where_the_mass_is_below_the_models_view_below(tmp_path, monkeypatch):
    from percopt_cli.perception import confidence as confidence_module

    cfg = load_config(None, ["camera.size=32"])
    model = _model_dir(tmp_path, cfg)
    est = NetworkEstimator.load(tmp_path, cfg, backend="eager")
    # a model directory without confidence.view_below keeps the rule it was calibrated under
    assert est.view_below == confidence_module.VIEW_BELOW_MASS == 0.996
    images = np.random.default_rng(5).integers(0, 256, (24, 32, 32, 3), dtype=np.uint8)
    with torch.no_grad():
        out = model(torch.from_numpy(images))
    d = torch.linalg.norm(out["loc"] - out["pixel"][:, None], dim=-1)
    mass = (out["prob"] * (d <= confidence_module.RADIUS_PX)).sum(-1).double().numpy()
    # the model's cut between the images' masses (as percopt train writes it): the upper half is
    # trusted on its mass alone
    thr = float(np.median(mass))
    est.meta["confidence"] = {"view_below": thr}
    est = NetworkEstimator(est.model, est.meta, backend=est._backend)
    assert est.view_below == thr
    seen = []
    forward = est.forward
    monkeypatch.setattr(est, "forward", lambda x: seen.append(x.shape[0]) or forward(x))
    _, conf = est.estimate_with_confidence(images)
    doubt = mass < thr
    assert 0 < doubt.sum() < 24
    # the image pass, then the views of the doubtful ones only, in passes of at most the batch
    assert seen[0] == 24 and sum(seen[1:]) == 4 * int(doubt.sum()) and max(seen[1:]) <= 24
    assert len(seen) == 1 + -(-4 * int(doubt.sum()) // 24)
    agree = _manual_agreement(model, images, out["pixel"].double().numpy())
    np.testing.assert_allclose(conf, np.where(doubt, mass * agree, mass), rtol=2e-5, atol=1e-8)
    est.view_below = 0.0  # no image doubtful: no second pass
    seen.clear()
    _, conf = est.estimate_with_confidence(images)
    assert seen == [24]
    np.testing.assert_allclose(conf, mass, rtol=2e-5, atol=1e-8)


def test_a_model_with_a_bad_view_below_is_refused_at_load(tmp_path):
    cfg = load_config(None, ["camera.size=32"])
    _model_dir(tmp_path, cfg)
    path = tmp_path / "model.json"
    meta = json.loads(path.read_text())
    for bad in (1.5, -0.1, "half", True):
        meta["confidence"] = {"view_below": bad}
        path.write_text(json.dumps(meta))
        with pytest.raises(ModelError, match=r"confidence\.view_below is .*, not a number in \[0, 1\]"):
            NetworkEstimator.load(tmp_path, cfg, backend="eager")


def test_the_views_move_and_mirror_the_content_and_map_estimates_back():
    from percopt_cli.perception.confidence import translate, unview, view_images

    x = np.random.default_rng(0).integers(0, 256, (3, 10, 12, 3), dtype=np.uint8)
    y = translate(x, 2, 1)
    np.testing.assert_array_equal(y[:, 1:, 2:], x[:, :-1, :-2])
    np.testing.assert_array_equal(y[:, :1, 2:], x[:, :1, :-2])  # the new row repeats the first one
    np.testing.assert_array_equal(y[:, 1:, :2], np.repeat(x[:, :-1, :1], 2, axis=2))
    spec = ((2, 1, False), (0, 0, True))
    v = view_images(x, spec)
    assert v.shape == (6, 10, 12, 3)
    np.testing.assert_array_equal(v[:3], y)
    np.testing.assert_array_equal(v[3:, :, 11 - 4], x[:, :, 4])  # column u of the image is column W-1-u
    # a point at (u, v) = (5.25, 3.5) of the image is at (7.25, 4.5) in the translated view and
    # at (11 - 5.25, 3.5) in the mirrored one; unview maps both back
    seen = torch.tensor([[7.25, 4.5]] * 3 + [[11 - 5.25, 3.5]] * 3)
    np.testing.assert_allclose(unview(seen, spec, 12).numpy(), np.full((2, 3, 2), [5.25, 3.5]), atol=1e-12)
    # against a gather of the replicated-edge indices, with a view both translated and mirrored
    spec = ((3, 0, False), (0, 4, False), (1, 2, True), (0, 0, True), (0, 0, False))
    want = []
    for dx, dy, mirrored in spec:
        g = x[:, np.maximum(np.arange(10) - dy, 0)][:, :, np.maximum(np.arange(12) - dx, 0)]
        want.append(g[:, :, ::-1] if mirrored else g)
    np.testing.assert_array_equal(view_images(x, spec), np.concatenate(want))


def test_combine_is_the_mass_times_the_mean_agreement_on_a_hand_built_heatmap():
    from percopt_cli.perception.confidence import combine

    # two images, a 4-location heatmap; the window (near) holds locations 0 and 1
    out = {"prob": torch.tensor([[0.5, 0.3, 0.2, 0.0], [0.1, 0.1, 0.4, 0.4]], dtype=torch.float64),
           "near": torch.tensor([[True, True, False, False], [True, False, False, True]]),
           "pixel": torch.tensor([[10.0, 10.0], [20.0, 5.0]], dtype=torch.float64)}
    back = torch.tensor([[[10.0, 10.0], [23.0, 1.0]],   # view 1: agrees on image 0, 5 px off on image 1
                         [[13.0, 14.0], [20.0, 5.0]]], dtype=torch.float64)  # view 2: 5 px off on image 0, agrees on image 1
    want = np.array([0.8 * (1 + np.exp(-2.5)) / 2, 0.5 * (np.exp(-2.5) + 1) / 2])
    np.testing.assert_allclose(combine(out, back).numpy(), want, rtol=1e-12)


def test_a_windowed_model_reports_the_mass_in_its_window(tmp_path):
    arch = Architecture(head="heatmap", width=8, depth=(1,), stem="patch", stem_stride=4, image_size=32, window=1)
    model = build_model(arch, seed=2)
    with torch.no_grad():
        model.head.conv.weight.normal_(generator=torch.Generator().manual_seed(1))
    save_model_dir(tmp_path, model, {"camera": {"size": 32, "center": [0.0, 0.0], "extent": 2.0},
                                     "normalization": {"mean": [0, 0, 0], "std": [1, 1, 1]}})
    est = NetworkEstimator.load(tmp_path, backend="eager")
    images = np.random.default_rng(4).integers(0, 256, (9, 32, 32, 3), dtype=np.uint8)
    _, conf = est.estimate_with_confidence(images)
    with torch.no_grad():
        out = model.eval()(torch.from_numpy(images))
    p = out["prob"].numpy()
    peak = p.argmax(1)
    r, c = peak // 8, peak % 8
    mass = np.array([p[i].reshape(8, 8)[max(0, r[i] - 1):r[i] + 2, max(0, c[i] - 1):c[i] + 2].sum() for i in range(9)])
    agree = _manual_agreement(model, images, out["pixel"].double().numpy())
    np.testing.assert_allclose(conf, mass * agree, rtol=1e-5)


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


def test_view_cut_is_the_calibration_masses_median_order_statistic():
    from percopt_cli.perception.confidence import VIEW_SHARE, view_cut

    assert VIEW_SHARE == 0.5
    assert view_cut(np.array([0.4, 0.1, 0.3, 0.2])) == 0.3  # rank floor(0.5 * 4) = 2 of the sorted masses
    assert view_cut(np.array([0.9, 0.5, 0.7, 0.6, 0.8])) == 0.7  # rank 2 of 5
    assert view_cut(np.array([0.25])) == 0.25
    m = np.random.default_rng(0).random(1001)
    cut = view_cut(m)
    assert cut == np.sort(m)[500] and (m < cut).sum() == 500  # the views run on at most half of them
    assert view_cut(m, 0.2) == np.sort(m)[200] and view_cut(m, 1.0) == np.inf  # another share; every image
    with pytest.raises(ValueError, match="at least one mass"):
        view_cut(np.zeros(0))
