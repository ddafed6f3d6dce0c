"""perception/evaluate.py and figures.py: the worst images kept while streaming, the confidence trade-off, the PNGs."""

from __future__ import annotations

import numpy as np
import pytest

from percopt_cli.perception.evaluate import SetResult, _keep_worst, reject_summary, tradeoff


def test_the_worst_images_kept_while_streaming_are_the_global_worst():
    rng = np.random.default_rng(0)
    err = rng.gamma(1.0, 1.0, 1000)
    err[[5, 500, 999]] = 50.0  # ties: the earlier image first
    images = np.arange(1000, dtype=np.uint8)[:, None, None, None].repeat(2, 1)
    best = (np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 2, 1, 1), np.uint8))
    for i in range(0, 1000, 128):
        best = _keep_worst(best, images[i:i + 128], err[i:i + 128], i, 25)
    want = np.lexsort((np.arange(1000), -err))[:25]
    np.testing.assert_array_equal(best[1], want)
    np.testing.assert_array_equal(best[2][:, 0, 0, 0], want.astype(np.uint8))
    assert best[1][:3].tolist() == [5, 500, 999]


def test_tradeoff_rejects_the_least_confident_first():
    err = np.array([0.1, 0.2, 5.0, 0.3, 9.0, 0.4, 0.2, 0.1, 0.3, 0.2])
    conf = np.array([0.9, 0.8, 0.1, 0.7, 0.05, 0.9, 0.95, 0.8, 0.6, 0.99])
    rows = tradeoff(err, conf, shares=(0.0, 0.1, 0.2))
    assert rows[0]["rejected_share"] == 0 and rows[0]["max_px"] == 9.0
    assert rows[1]["threshold"] == 0.1 and rows[1]["rejected_share"] == pytest.approx(0.1) and rows[1]["max_px"] == 5.0
    assert rows[2]["rejected_share"] == pytest.approx(0.2) and rows[2]["max_px"] == 0.4
    r = reject_summary(err, conf, 0.5)
    assert r["accepted"] == 8 and r["accepted_over_2px"] == 0 and r["rejected_over_2px"] == 2
    assert r["p99.9_px"] == pytest.approx(np.quantile(err[conf >= 0.5], 0.999))


@pytest.mark.slow  # matplotlib draws three figures twice (about 4 s on 2 cores)
def test_the_figures_are_pngs(tmp_path):
    from percopt_cli.perception.evaluate import summarize
    from percopt_cli.perception.figures import errors_histogram, tradeoff_figure, worst_montage

    rng = np.random.default_rng(1)
    n = 300
    true = rng.uniform(5, 59, (n, 2))
    est = true + rng.normal(0, 0.3, (n, 2))
    est[:3] += 20
    conf = rng.uniform(0, 1, n)
    err_m = np.linalg.norm(est - true, axis=1) * 0.03125
    worst = np.argsort(-err_m)[:25]
    res = SetResult(name="synthetic", errors_m=err_m, positions=true * 0.03125, true_px=true, est_px=est,
                    confidence=conf, worst_images=rng.integers(0, 255, (25, 64, 64, 3), dtype=np.uint8),
                    worst_index=worst)
    summarize(res, 0.03125, 0.01, None, 0.2)
    assert res.summary["tail"]["max_px"] == pytest.approx(float(np.linalg.norm(est - true, axis=1).max()))
    for f, args in ((errors_histogram, ()), (worst_montage, ()), (tradeoff_figure, (0.2,))):
        path = tmp_path / f"{f.__name__}.png"
        f(path, [res], *args)
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        again = tmp_path / "again.png"
        f(again, [res], *args)
        assert again.read_bytes() == path.read_bytes()  # no timestamp: the same bytes


@pytest.mark.slow  # trains a tiny network (seconds)
def test_pc_evaluate_reproduces_the_test_metrics_that_training_stored(tmp_path, tiny_dataset, one_torch_thread):
    """``pc.evaluate`` (the pipeline ``percopt evaluate`` calls) on the model's own dataset: the
    test split's metrics and eps_hat equal those training computed and stored in model.json."""
    import json

    from conftest import CONFIG

    import percopt_cli as pc

    cfg = pc.load_config(CONFIG, ["model.preset=tiny", "train.batch_size=32", "train.delta=0.05",
                                  "train.split=[0.1, 0.25, 0.15]", "dataset.shard_size=128", "dataset.chunk_size=64"])
    pc.train(cfg, out=tmp_path / "model", data=tiny_dataset, epochs=1)
    ev = pc.evaluate(tmp_path / "model", data=tiny_dataset, fresh=0, out=tmp_path / "ev")
    meta = json.loads((tmp_path / "model" / "model.json").read_text())
    assert ev.record["subset"].startswith("test split") and ev.sets[0].errors_m.size == len(meta["split"]["test"])
    for k, v in meta["metrics"]["test"].items():
        assert ev.record["metrics"][k] == pytest.approx(v, rel=1e-6), k
    assert ev.record["eps_hat"]["eps_hat_m"] == pytest.approx(meta["eps_hat"]["eps_hat_m"], rel=1e-6)
    assert json.loads((tmp_path / "ev" / "evaluation.json").read_text()) == ev.record
    assert "evaluation.json" in ev.written and ev.baseline is not None
