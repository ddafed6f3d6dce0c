"""perception/train.py and metrics.py: split, schedule, training, determinism, resume, conformal bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ArgumentError, ConfigError, ModelError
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
    with pytest.raises(ArgumentError) as exc:
        resolve_device("cuda", "train.device")
    assert list(exc.value.problems) == ["train.device: cuda: no CUDA device: use train.device: cpu or auto"]
    with pytest.raises(ArgumentError, match="--device cuda: no CUDA device: use --device cpu or auto"):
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
    dirs, results = [], []
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        d = tmp_path / name
        d.mkdir()
        results.append(train(cfg.model_copy(update={"seed": seed}), tiny_data, d, epochs=1))
        dirs.append(d)
    wa, wb, wc = (_weights(d) for d in dirs)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert (dirs[0] / "model.pt").read_bytes() == (dirs[1] / "model.pt").read_bytes()
    assert results[0].history == results[1].history  # what train.mcap is written from (io/trainlog)
    assert (dirs[0] / "model.json").read_bytes() == (dirs[1] / "model.json").read_bytes()
    assert any(not torch.equal(wa[k], wc[k]) for k in wa if wa[k].is_floating_point())


def test_resume_after_an_interruption_reaches_the_uninterrupted_weights(tiny_data, tmp_path):
    cfg = load_config(None, TINY)
    full = tmp_path / "full"
    full.mkdir()
    rf = train(cfg, tiny_data, full, epochs=2)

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
    assert rf.history == r.history  # the curves of train.mcap, across the interruption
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


# --------------------------------------------------------------------------- fresh images, mining, heads

FRESH = [*TINY, "dataset.n=640", "train.calibration=100", "train.max_test=100"]  # 20 steps of 32 per epoch


def test_fresh_training_is_deterministic_and_a_resumed_run_reaches_the_same_bytes(tmp_path):
    cfg = load_config(None, FRESH)
    full, again, part = (tmp_path / n for n in ("full", "again", "part"))
    for d in (full, again, part):
        d.mkdir()
    r = train(cfg, None, full, epochs=2)
    train(cfg, None, again, epochs=2)
    assert (full / "model.pt").read_bytes() == (again / "model.pt").read_bytes()
    assert r.steps == 40

    def ctrl_c(**info):
        if info["step"] == 27:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(cfg, None, part, epochs=2, progress=ctrl_c)
    rp = train(cfg, None, part, epochs=2)
    assert rp.resumed and rp.history == r.history
    for f in ("model.pt", "model.json"):
        assert (full / f).read_bytes() == (part / f).read_bytes(), f
    import json

    meta = json.loads((full / "model.json").read_text())
    assert meta["training"]["mode"] == "fresh" and meta["dataset"]["fresh"] is True
    assert meta["calibration"] == {"source": "fresh", "n": 100, "seed": 0, "spawn_key": [6, 1]}
    assert meta["split"]["sizes"] == {"train": 640, "val": 100, "calibration": 100, "test": 100}
    assert set(meta["data_config"]) == {"scene", "camera", "render", "dataset"}
    lv = meta["eps_hat_levels"]
    assert list(lv) == ["0.05", "0.01", "0.001", "0.0001"]
    assert lv["0.05"]["eps_hat_m"] == pytest.approx(meta["eps_hat"]["eps_hat_m"])
    assert lv["0.001"]["eps_hat_m"] is None and lv["0.0001"]["needed"] == 9999


def test_training_keeps_the_confidence_at_half_a_percent_of_its_calibration_images_for_auto(tmp_path):
    """model.json's confidence.reject_below: the 4th lowest (floor(0.0075 * 400) = rank 3) of the
    loaded estimator's confidences on the calibration images, drawn again here from the stream
    that model.json names; perception.reject_below: auto reads it, and a model without it is refused."""
    import json

    from percopt_cli.perception.estimators import NetworkEstimator, resolve_reject_below
    from percopt_cli.perception.sources import Sampler, config_from_meta, stream

    train(load_config(None, [*FRESH, "train.calibration=400"]), None, tmp_path, epochs=1)
    meta = json.loads((tmp_path / "model.json").read_text())
    rec = meta["confidence"]
    est = NetworkEstimator.load(tmp_path, load_config(None, [*FRESH, "perception.reject_below=auto"]), backend="eager")
    key = meta["calibration"]
    batches = list(stream(Sampler(config_from_meta(meta)), key["n"], key["seed"], *key["spawn_key"]))
    conf = np.concatenate([est.estimate_with_confidence(b.images)[1] for b in batches])
    assert rec["images"] == conf.size == 400 and rec["reject_share"] == 0.0075
    # the views' cut: the median (rank floor(0.5 * 400) = 200) of the calibration images' masses,
    # here the softmax of the logits summed over the 3 x 3 cells around the peak (model.window 1)
    with torch.no_grad():
        logits = torch.cat([est.forward(b.images)["logits"] for b in batches]).double().numpy()
    n = int(round(logits.shape[1] ** 0.5))
    p = np.exp(logits - logits.max(1, keepdims=True))
    p = (p / p.sum(1, keepdims=True)).reshape(-1, n, n)
    r, c = np.divmod(logits.argmax(1), n)
    masses = np.array([p[i, max(0, a - 1):a + 2, max(0, b - 1):b + 2].sum() for i, (a, b) in enumerate(zip(r, c))])
    assert rec["view_share"] == 0.5 and est.view_below == rec["view_below"]
    assert rec["view_below"] == pytest.approx(np.sort(masses)[200], rel=1e-6)
    assert 0.45 <= np.mean(masses < rec["view_below"] * (1 - 1e-6)) <= 0.5  # the views run on about half of them
    assert rec["reject_below_by_share"] == pytest.approx(np.sort(conf)[3], abs=1e-6)
    # raised above every calibration image whose error exceeds the guard (errors computed here, from the estimates)
    pos = np.concatenate([est.estimate_with_confidence(b.images)[0] for b in batches])
    states = np.concatenate([b.states for b in batches])
    err_px = np.linalg.norm(pos - states[:, :2], axis=1) / est._camera.metres_per_pixel
    bad = conf[err_px > rec["guard_px"]]
    guard = np.nextafter(bad.max(), np.inf) if bad.size else -np.inf
    assert rec["reject_below"] == pytest.approx(max(np.sort(conf)[3], guard), abs=1e-6)
    assert est.reject_below == rec["reject_below"] == est.calibrated_reject_below
    assert rec["on_calibration"]["accepted"] == int((conf >= rec["reject_below"]).sum())
    assert resolve_reject_below(0.3, est) == 0.3
    for bad in ("high", 1.5, float("nan")):
        est.meta["confidence"] = {"reject_below": bad}
        with pytest.raises(ModelError, match="confidence.reject_below is .*, not a number in"):
            resolve_reject_below("auto", est)
    est.meta.pop("confidence")
    with pytest.raises(ConfigError, match="reject_below: auto needs a network model"):
        resolve_reject_below("auto", est)
    assert resolve_reject_below("auto", object()) == 0.0  # no confidence: never held


def test_fresh_training_learns_the_paper_images(tmp_path):
    r = train(load_config(None, FRESH), None, tmp_path, epochs=5)
    # 100 steps of 32 fresh images: the constant guess is off by ~15 px; measured about 0.6 px
    assert r.metrics["test"]["mean_px"] < 1.5, r.metrics["test"]


def test_a_calibration_set_too_small_for_train_delta_is_refused_before_training(tmp_path):
    cfg = load_config(None, [*FRESH, "train.delta=0.001"])
    with pytest.raises(ConfigError) as exc:
        train(cfg, None, tmp_path, epochs=1)
    assert list(exc.value.problems) == [
        "train.delta 0.001: eps_hat at this level needs at least 999 calibration images, the calibration set has "
        "100; raise train.calibration (fresh images), or generate more images or raise train.split's calibration "
        "fraction (--data)"]
    assert not any(tmp_path.iterdir())


def test_hard_example_mining_keeps_the_highest_losses_and_feeds_them_back():
    from percopt_cli.perception.sources import Batch
    from percopt_cli.perception.train import HardPool

    def batch(start):
        ids = np.arange(start, start + 8)
        return Batch(np.repeat(ids.astype(np.uint8)[:, None, None, None], 2, 1), np.c_[ids, ids, ids] * 1.0, ids)

    pool = HardPool(k=2, capacity=4)
    b0 = batch(0)
    assert pool.mix(b0) is b0  # an empty pool changes nothing
    pool.add(b0, np.array([0.1, 5, 0.2, 3, 0.3, 4, 0.4, 0.5]))
    assert sorted(pool.labels.tolist()) == [1, 3, 5, 7]  # the four largest losses
    mixed = pool.mix(batch(10))
    assert mixed.labels.tolist() == [10, 11, 12, 13, 14, 15, 1, 5]  # the last two: the two hardest
    assert sorted(pool.labels.tolist()) == [3, 7]  # taken out; they come back with their new loss
    restored = HardPool(2, 4)
    restored.load_state_dict(pool.state_dict())
    assert restored.labels.tolist() == pool.labels.tolist()


def test_mining_trains_deterministically(tmp_path):
    cfg = load_config(None, [*FRESH, "train.fresh.mine_share=0.25"])
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    train(cfg, None, tmp_path / "a", epochs=1)
    train(cfg, None, tmp_path / "b", epochs=1)
    assert (tmp_path / "a" / "model.pt").read_bytes() == (tmp_path / "b" / "model.pt").read_bytes()


def test_heatmap_target_is_a_distribution_whose_mean_is_the_position():
    from percopt_cli.perception.model import Architecture, _feature_centres
    from percopt_cli.perception.train import heatmap_target

    arch = Architecture(head="heatmap", width=8, depth=(1,), stem="patch", stem_stride=4)
    c = _feature_centres(arch)
    px = torch.tensor([[10.3, 20.7], [33.0, 2.2], [40.9, 55.5]])
    t = heatmap_target(px, c, 4.0)
    torch.testing.assert_close(t.sum(1), torch.ones(3))
    torch.testing.assert_close(t @ c, px)
    assert ((t > 0).sum(1) <= 4).all()


def test_a_windowed_head_ignores_a_far_second_mode():
    from percopt_cli.perception.model import Architecture, HeatmapHead

    arch = Architecture(head="heatmap", width=8, depth=(1,), stem="patch", stem_stride=4, window=1)
    head = HeatmapHead(arch, 8)
    with torch.no_grad():
        head.conv.weight.zero_()
        head.conv.bias.zero_()
    f = torch.zeros(1, 8, 16, 16)
    logits = torch.full((1, 256), -20.0)
    logits[0, 5 * 16 + 5] = 4.0  # the peak, location (row 5, column 5): centre (21.5, 21.5) px
    logits[0, 12 * 16 + 12] = 3.5  # a second mode far away
    head.conv.forward = lambda x: torch.stack([logits.view(1, 16, 16), torch.zeros(1, 16, 16),
                                               torch.zeros(1, 16, 16)], 1)
    out = head(f)
    torch.testing.assert_close(out["pixel"], torch.tensor([[21.5, 21.5]]))
    w = torch.softmax(logits, -1)
    assert float(out["prob"][0] @ out["near"][0].float()) == pytest.approx(float(w[0, 5 * 16 + 5]), rel=1e-5)
    head.window = 0  # the global soft-argmax is pulled two fifths of the way to the far mode
    assert float(head(f)["pixel"][0, 0]) > 30


def test_tail_summary_matches_numpy_quantiles_and_shares():
    from percopt_cli.perception.metrics import tail_summary

    rng = np.random.default_rng(5)
    px = rng.gamma(1.5, 0.3, 5000)
    px[:7] = [2.5, 3.0, 10.0, 1.5, 1.2, 2.01, 0.999]
    t = tail_summary(px * 0.03125, 0.03125)
    assert t["n"] == 5000 and t["max_px"] == pytest.approx(10.0)
    assert t["p99.9_px"] == pytest.approx(np.quantile(px, 0.999)) and t["p50_px"] == pytest.approx(np.median(px))
    assert t["share_over_2px"] == pytest.approx(np.mean(px > 2)) and t["share_over_1px"] == pytest.approx(np.mean(px > 1))
    assert t["p99_m"] == pytest.approx(np.quantile(px, 0.99) * 0.03125)
    assert tail_summary(np.zeros(0), 1.0) == {"n": 0}


def test_calibration_needed_is_the_smallest_set_with_a_conformal_rank():
    from percopt_cli.perception.metrics import calibration_needed, conformal_levels

    assert [calibration_needed(d) for d in (0.1, 0.05, 0.01, 1e-3, 1e-4)] == [9, 19, 99, 999, 9999]
    for d in (0.3, 0.07, 0.013, 0.0023, 1e-4):
        n = calibration_needed(d)
        assert conformal_bound(np.arange(n, dtype=float), d)["eps_hat_m"] is not None
        assert conformal_bound(np.arange(n - 1, dtype=float), d)["eps_hat_m"] is None
    lv = conformal_levels(np.arange(1, 1001, dtype=float) * 0.01, [1e-2, 1e-3, 1e-4], 0.01)
    assert lv["0.01"]["eps_hat_px"] == pytest.approx(991) and lv["0.001"]["eps_hat_px"] == pytest.approx(1000)
    assert lv["0.0001"]["eps_hat_m"] is None and lv["0.0001"]["needed"] == 9999
