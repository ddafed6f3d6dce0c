"""CentroidEstimator: exact on the paper's images, fooled by a red object beside the vehicle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from percopt_cli.core.config import load_config
from percopt_cli.imaging.render import Renderer
from percopt_cli.perception.centroid import CentroidEstimator


@pytest.fixture(scope="module")
def cfg():
    from conftest import CONFIG

    return load_config(CONFIG)


def _states(r: Renderer, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    m = r.vehicle_margin() + 0.01
    a0, a1, b0, b1 = r.camera.bounds
    return np.column_stack([rng.uniform(a0 + m, a1 - m, n), rng.uniform(b0 + m, b1 - m, n), rng.uniform(-math.pi, math.pi, n)])


def _errors_px(est: CentroidEstimator, r: Renderer, images: np.ndarray, states: np.ndarray) -> np.ndarray:
    return np.linalg.norm(est.estimate(images) - states[:, :2], axis=1) / r.camera.metres_per_pixel


def test_exact_to_a_tenth_of_a_pixel_on_paper_images(cfg):
    r = Renderer.from_config(cfg)
    est = CentroidEstimator.from_config(cfg)
    st = _states(r, 400)
    clean = _errors_px(est, r, r.render(st), st)
    assert clean.max() < 0.1, clean.max()
    noisy = _errors_px(est, r, r.render(st, np.random.default_rng(3)), st)
    assert np.quantile(noisy, 0.99) < 0.1, np.quantile(noisy, 0.99)


def test_a_red_car_beside_the_vehicle_fools_it(cfg):
    hard = cfg.model_copy(deep=True)
    hard.render.difficulty = "hard"
    # only the red car, always parked next to the vehicle: nothing else moves the colour centroid
    hard.render.effects = {name: False for name in ("marking", "motion_blur", "occlusion", "shadows",
                                                    "white_balance", "sensor_noise", "jpeg")}
    hard.render.effects["red_objects"] = {"cars": 1, "roofs": 0, "brake_lights": 0, "near": 1.0}
    r = Renderer.from_config(hard)
    est = CentroidEstimator.from_config(hard)
    st = _states(r, 200, seed=1)
    err = _errors_px(est, r, r.render(st, np.random.default_rng(4)), st)
    # a car of half the vehicle's area whose centre is >= 3.5 px away pulls the centroid >= ~1 px
    assert np.median(err) > 1.0, np.median(err)
    paper = _errors_px(est, r, Renderer.from_config(cfg).render(st, np.random.default_rng(4)), st)
    assert np.median(err) > 20 * np.median(paper)


def test_full_hard_preset_is_far_worse_than_paper(cfg):
    hard = cfg.model_copy(deep=True)
    hard.render.difficulty = "hard"
    r = Renderer.from_config(hard)
    est = CentroidEstimator.from_config(hard)
    st = _states(r, 200, seed=2)
    err = _errors_px(est, r, r.render(st, np.random.default_rng(5)), st)
    assert np.quantile(err, 0.99) > 5.0


def test_batched_like_one_by_one_and_missing_vehicle_gives_the_centre(cfg):
    r = Renderer.from_config(cfg)
    est = CentroidEstimator(camera=r.camera, batch_size=7)
    st = _states(r, 20)
    images = r.render(st, np.random.default_rng(0))
    whole = est.estimate(images)
    one = np.concatenate([est.estimate(images[i:i + 1]) for i in range(20)])
    assert np.allclose(whole, one, atol=1e-12, rtol=0)
    grass = np.broadcast_to(r.background, (2,) + r.background.shape).copy()
    px, found = est.estimate_pixels(grass)
    assert not found.any() and np.allclose(px, 31.5)
    assert est.needs_images
    with pytest.raises(ValueError, match="uint8 images"):
        est.estimate(np.zeros((2, 64, 64), np.uint8))


def test_the_simulator_builds_it_for_perception_kind_centroid(cfg):
    from percopt_cli.runs.experiment import make_estimator

    c = cfg.model_copy(deep=True)
    c.perception.kind = "centroid"
    est = make_estimator(c)
    assert isinstance(est, CentroidEstimator) and est.vehicle_color == tuple(cfg.render.vehicle_color)


def test_compare_evaluates_the_baseline_on_the_dataset_images(tiny_dataset):
    from percopt_cli.io.dataset import open_dataset
    from percopt_cli.perception.compare import comparison_rows, evaluate_centroid, evaluation_indices, format_table

    ds = open_dataset(tiny_dataset)
    test, cal = evaluation_indices({}, ds)  # a model of another dataset: every image counts
    assert np.array_equal(test, np.arange(ds.n))
    base = evaluate_centroid(ds, test, cal, delta=0.05, batch_size=64)
    images, states, _ = ds.read(test)
    direct = np.linalg.norm(CentroidEstimator(camera=ds.camera).estimate(images) - states[:, :2], axis=1)
    assert np.allclose(base.errors_m, direct, rtol=0, atol=1e-12)
    assert base.metrics["p99_px"] < 0.1 and base.not_found == 0  # paper images
    k = math.ceil((ds.n + 1) * 0.95)
    assert base.eps_hat["eps_hat_m"] == np.sort(direct)[k - 1]
    rows = comparison_rows({"mean_px": 1.0, "p99_px": 2.0, "max_px": 3.0}, {"eps_hat_px": 2.5}, 100.0, base)
    assert rows[0]["p99_ratio_centroid_over_network"] == pytest.approx(base.metrics["p99_px"] / 2.0)
    assert len(format_table(rows)) == 4
