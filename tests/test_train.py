"""perception/train.py and metrics.py: split, schedule, training, determinism, resume, conformal bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ArgumentError, ConfigError
from percopt_cli.perception.metrics import conformal_bound, error_summary, position_errors
from percopt_cli.perception.train import (
    CHECKPOINT_FILE,
    lr_at,
    make_split,
    parse_budget,
    predict_pixels,
    resolve_device,
    train,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


TINY = ["model.preset=tiny", "train.batch_size=32", "train.lr=0.02", "train.split=[0.1, 0.25, 0.15]",
        "train.delta=0.05", "render.difficulty=paper"]  # the paper's easy images (the default is realistic)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """A tiny generated dataset (gen-data's writer): 800 images of 64x64."""
    from percopt_cli.io.dataset import open_dataset, write_dataset

    cfg = load_config(None, ["dataset.n=800", "dataset.chunk_size=256", "dataset.workers=1", "render.difficulty=paper"])
    path = tmp_path_factory.mktemp("data") / "tiny"
    write_dataset(cfg, path, n=800, workers=1, force=False)
    return open_dataset(path)


def _weights(d):
    return torch.load(d / "model.pt", weights_only=True)


# --------------------------------------------------------------------------- pure pieces


@pytest.mark.parametrize("text,seconds", [("90s", 90), ("5m", 300), ("1.5h", 5400), ("300", 300), (" 2 min ", 120)])
def test_parse_budget_reads_durations(text, seconds):
    assert parse_budget(text) == pytest.approx(seconds)


@pytest.mark.parametrize("text", ["five minutes", "5x", "", "-3m", "0s", "m"])
def test_parse_budget_rejects_nonsense_in_one_line(text):
    with pytest.raises(ArgumentError) as exc:
        parse_budget(text)
    assert len(exc.value.problems) == 1 and "--budget" in exc.value.problems[0]


def test_split_is_disjoint_complete_sized_and_seeded():
    s = make_split(1000, (0.1, 0.05, 0.2), max_test=150, seed=4)
    parts = [s.train, s.val, s.calibration, s.test]
    assert [p.size for p in parts] == [1000 - 100 - 50 - 150, 100, 50, 150]
    np.testing.assert_array_equal(np.sort(np.concatenate(parts)), np.arange(1000))
    again = make_split(1000, (0.1, 0.05, 0.2), max_test=150, seed=4)
    np.testing.assert_array_equal(again.test, s.test)
    assert not np.array_equal(make_split(1000, (0.1, 0.05, 0.2), 150, seed=5).test, s.test)
    with pytest.raises(ConfigError, match="leaves no training images"):
        make_split(3, (0.3, 0.3, 0.3), 10, 0)
    with pytest.raises(ConfigError, match="sum below 1"):
        make_split(100, (0.5, 0.3, 0.3), 10, 0)


def test_lr_schedule_warms_up_then_anneals_by_cosine():
    peak = 2e-3
    assert lr_at(0.0, peak) == pytest.approx(peak / 10)
    assert lr_at(0.05, peak) == pytest.approx(peak)
    assert lr_at(1.0, peak) == pytest.approx(peak * 1e-3)
    mid = 0.05 + 0.95 / 2  # cosine half way: (1 + cos(pi/2)) / 2 = 1/2
    assert lr_at(mid, peak) == pytest.approx(peak * (1e-3 + (1 - 1e-3) * 0.5))
    after = [lr_at(f, peak) for f in np.linspace(0.05, 1, 50)]
    assert all(a >= b for a, b in zip(after, after[1:], strict=False))


def test_device_cuda_without_cuda_is_refused():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ArgumentError, match="--device cuda: this machine has no CUDA"):
        resolve_device("cuda")
    assert resolve_device("auto") == "cpu"


def test_error_summary_matches_numpy_and_converts_to_pixels():
    e = np.array([0.0, 0.01, 0.02, 0.03, 0.04, 0.1])
    s = error_summary(e, metres_per_pixel=0.02)
    assert s["n"] == 6
    assert s["mean_m"] == pytest.approx(e.mean()) and s["median_m"] == pytest.approx(0.025)
    assert s["max_px"] == pytest.approx(5.0) and s["p95_px"] == pytest.approx(np.quantile(e, 0.95) / 0.02)
    np.testing.assert_allclose(position_errors([[3.0, 4.0]], [[0.0, 0.0, 1.0]]), [5.0])


def test_conformal_rank_is_ceil_n_plus_1_times_confidence():
    r = np.arange(1, 100, dtype=float)[::-1]  # 99 residuals 1..99
    b = conformal_bound(r, 0.01)
    assert b["rank"] == 99 and b["eps_hat_m"] == 99.0  # ceil(100 * 0.99) = 99 exactly
    b = conformal_bound(r, 0.1)
    assert b["rank"] == math.ceil(100 * 0.9) and b["eps_hat_m"] == 90.0
    too_few = conformal_bound(r[:50], 0.01)  # ceil(51 * 0.99) = 51 > 50
    assert too_few["eps_hat_m"] is None and too_few["rank"] == 51


def test_conformal_bound_covers_fresh_samples_at_the_stated_rate():
    """Over repeated calibration draws the mean coverage is >= 1 - delta (binomial tolerance).

    For continuous residuals the coverage of ``e_(k)`` has mean ``k / (n + 1)``; here the
    average over 400 draws of the empirical coverage of 2,000 fresh samples each has a
    standard deviation below 0.0015, so a 4-sigma tolerance is 0.006.
    """
    rng = np.random.default_rng(0)
    n, delta = 199, 0.05
    cover = []
    for _ in range(400):
        cal = rng.gamma(2.0, 0.01, n)
        fresh = rng.gamma(2.0, 0.01, 2000)
        cover.append(np.mean(fresh <= conformal_bound(cal, delta)["eps_hat_m"]))
    assert np.mean(cover) >= 1 - delta - 0.006
    # And it is not trivially conservative: k / (n + 1) = 190 / 200.
    assert np.mean(cover) == pytest.approx(190 / 200, abs=0.006)


# --------------------------------------------------------------------------- training


def test_tiny_model_learns_positions_below_one_pixel(tiny_data, tmp_path):
    cfg = load_config(None, TINY)
    r = train(cfg, tiny_data, tmp_path, epochs=8)
    # A constant guess (the mean position) is off by tens of pixels (17 px after one epoch);
    # the tiny net must be below 1 px mean on the held-out test split after 8 short epochs
    # (it measures about 0.5 px).
    t = r.metrics["test"]
    assert t["n"] == 120 and t["mean_px"] < 1.0, t
    assert r.history["val"][-1]["mean_px"] < r.history["val"][0]["mean_px"]
    # The stored metrics are those of the written weights on the stored split.
    from percopt_cli.perception.model import load_model_dir

    model, meta = load_model_dir(tmp_path)
    test = np.asarray(meta["split"]["test"])
    px, st = predict_pixels(model, tiny_data, test)
    err = position_errors(tiny_data.camera.pixel_to_world(px), st)
    assert err.mean() == pytest.approx(t["mean_m"], rel=1e-5)
    assert meta["eps_hat"]["eps_hat_m"] == pytest.approx(conformal_bound(
        position_errors(tiny_data.camera.pixel_to_world(predict_pixels(model, tiny_data, np.asarray(
            meta["split"]["calibration"]))[0]), tiny_data.read(np.asarray(meta["split"]["calibration"]))[1]),
        0.05)["eps_hat_m"], rel=1e-5)


def test_same_seed_gives_identical_weights_and_another_seed_does_not(tiny_data, tmp_path):
    cfg = load_config(None, TINY)
    dirs = []
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        d = tmp_path / name
        d.mkdir()
        train(cfg.model_copy(update={"seed": seed}), tiny_data, d, epochs=1)
        dirs.append(d)
    wa, wb, wc = (_weights(d) for d in dirs)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert (dirs[0] / "model.pt").read_bytes() == (dirs[1] / "model.pt").read_bytes()
    assert (dirs[0] / "train.mcap").read_bytes() == (dirs[1] / "train.mcap").read_bytes()
    assert (dirs[0] / "model.json").read_bytes() == (dirs[1] / "model.json").read_bytes()
    assert any(not torch.equal(wa[k], wc[k]) for k in wa if wa[k].is_floating_point())


def test_resume_after_an_interruption_reaches_the_uninterrupted_weights(tiny_data, tmp_path):
    cfg = load_config(None, TINY)
    full = tmp_path / "full"
    full.mkdir()
    train(cfg, tiny_data, full, epochs=2)

    part = tmp_path / "part"
    part.mkdir()

    def ctrl_c_mid_epoch(**info):
        if info["step"] == 15:  # 400 training images / 32 = 12 steps per epoch: epoch 2, batch 3
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(cfg, tiny_data, part, epochs=2, progress=ctrl_c_mid_epoch)
    assert (part / CHECKPOINT_FILE).is_file() and not (part / "model.pt").exists()
    ck = torch.load(part / CHECKPOINT_FILE, weights_only=True)
    assert (ck["epoch"], ck["batch"], ck["step"]) == (1, 3, 15)
    # A checkpoint from another config is refused, not silently mixed in.
    with pytest.raises(ArgumentError, match="checkpoint was made with another config"):
        train(cfg.model_copy(update={"seed": 9}), tiny_data, part, epochs=2)
    r = train(cfg, tiny_data, part, epochs=2)
    assert r.resumed and r.steps == 24
    wf, wp = _weights(full), _weights(part)
    assert all(torch.equal(wf[k], wp[k]) for k in wf)
    assert (full / "train.mcap").read_bytes() == (part / "train.mcap").read_bytes()
    assert (full / "model.json").read_bytes() == (part / "model.json").read_bytes()

def test_conformal_bound_of_a_trained_model_covers_fresh_images(tiny_data, tmp_path):
    """Random calibration/test re-splits of held-out residuals: mean coverage >= 1 - delta.

    With n = 199 calibration residuals and delta = 0.1 the expected coverage is
    ceil(200 * 0.9) / 200 = 0.9; 300 re-splits of the remaining images give a mean whose
    standard deviation is below 0.005 (each coverage is a mean of > 100 indicators of a
    rate near 0.9, correlated across re-splits through the shared pool), so 0.02 is a
    generous binomial tolerance.
    """
    cfg = load_config(None, TINY)
    r = train(cfg, tiny_data, tmp_path, epochs=4)
    from percopt_cli.perception.model import load_model_dir

    model, meta = load_model_dir(tmp_path)
    held = np.concatenate([meta["split"]["val"], meta["split"]["calibration"], meta["split"]["test"]])
    px, st = predict_pixels(model, tiny_data, np.sort(held))
    err = position_errors(tiny_data.camera.pixel_to_world(px), st)
    rng = np.random.default_rng(1)
    cover = []
    for _ in range(300):
        perm = rng.permutation(err.size)
        eps = conformal_bound(err[perm[:199]], 0.1)["eps_hat_m"]
        cover.append(np.mean(err[perm[199:]] <= eps))
    assert np.mean(cover) >= 0.9 - 0.02
    assert r.eps_hat["confidence"] == pytest.approx(0.95)
