"""The classical baseline beside the network: the same images, the same statistics.

``percopt evaluate`` calls :func:`evaluate_centroid` on exactly the images it evaluates
the network on (the model's test split when the dataset is its own, else every image)
and prints :func:`comparison_rows`: mean, p99 and max error, the conformal ``eps_hat``
and throughput of both, so an easy scene (where the centroid is as good) is never
mistaken for a solved problem. No torch here.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from percopt_cli.perception.centroid import CentroidEstimator
from percopt_cli.perception.metrics import conformal_bound, error_summary, position_errors

__all__ = [
    "BaselineEvaluation", "evaluation_indices", "centroid_for_dataset", "evaluate_centroid", "comparison_rows", "format_table",
]


@dataclass(frozen=True)
class BaselineEvaluation:
    """Errors of the centroid baseline on a set of dataset images."""

    name: str
    metrics: dict
    eps_hat: dict
    seconds: float
    positions: np.ndarray
    errors_m: np.ndarray
    not_found: int

    @property
    def images_per_second(self) -> float:
        n = int(self.errors_m.size)
        return n / self.seconds if self.seconds > 0 else float("inf")

    def to_dict(self) -> dict:
        return {"name": self.name, "metrics": self.metrics, "eps_hat": self.eps_hat,
                "images_per_second": self.images_per_second, "not_found": self.not_found}


def evaluation_indices(meta: dict, dataset) -> tuple[np.ndarray, np.ndarray]:
    """``(test, calibration)`` indices that ``perception.train.evaluate`` uses for this model and dataset."""
    same = meta.get("dataset", {}).get("manifest_hash") == dataset.manifest_hash and "split" in meta
    if same:
        return (np.asarray(meta["split"]["test"], dtype=np.int64),
                np.asarray(meta["split"]["calibration"], dtype=np.int64))
    idx = np.arange(dataset.n, dtype=np.int64)
    return idx, idx


def centroid_for_dataset(dataset, threshold: float = 0.1) -> CentroidEstimator:
    """The baseline with the dataset's camera and vehicle colour (from its manifest's config)."""
    colour = (dataset.manifest.config.get("render", {}) or {}).get("vehicle_color", (220, 30, 30))
    return CentroidEstimator(camera=dataset.camera, vehicle_color=tuple(int(c) for c in colour), threshold=threshold)


def evaluate_centroid(dataset, test_idx: np.ndarray, cal_idx: np.ndarray, delta: float, batch_size: int = 4096,
                      estimator: CentroidEstimator | None = None,
                      progress: Callable[[int], None] | None = None) -> BaselineEvaluation:
    """Errors ``|x_hat - x|`` of the centroid baseline on ``test_idx`` and its ``eps_hat`` on ``cal_idx``.

    ``eps_hat`` is the split-conformal bound of :func:`~percopt_cli.perception.metrics.conformal_bound`
    at confidence ``1 - delta``; the time counts reading the images and estimating.
    """
    est = estimator or centroid_for_dataset(dataset)

    def run(idx: np.ndarray, report: bool) -> tuple[np.ndarray, np.ndarray, int]:
        errs, pos, missing = [], [], 0
        for i in range(0, idx.size, batch_size):
            images, states, _ = dataset.read(idx[i:i + batch_size])
            px, found = est.estimate_pixels(images)
            errs.append(position_errors(dataset.camera.pixel_to_world(px), states))
            pos.append(np.asarray(states, dtype=np.float64)[:, :2])
            missing += int((~found).sum())
            if report and progress is not None:
                progress(images.shape[0])
        if not errs:
            return np.zeros(0), np.zeros((0, 2)), 0
        return np.concatenate(errs), np.concatenate(pos), missing

    t0 = time.perf_counter()
    err, pos, missing = run(test_idx, True)
    seconds = time.perf_counter() - t0
    err_cal = err if np.array_equal(cal_idx, test_idx) else run(cal_idx, False)[0]
    eps = conformal_bound(err_cal, delta)
    mpp = dataset.camera.metres_per_pixel
    eps["eps_hat_px"] = eps["eps_hat_m"] / mpp if eps["eps_hat_m"] is not None else None
    return BaselineEvaluation(name=f"centroid (threshold {est.threshold:g})", metrics=error_summary(err, mpp),
                              eps_hat=eps, seconds=seconds, positions=pos, errors_m=err, not_found=missing)


def comparison_rows(network_metrics: dict, network_eps: dict, network_ips: float | None,
                    baseline: BaselineEvaluation) -> list[dict]:
    """Rows ``{estimator, mean_px, p99_px, max_px, eps_hat_px, images_per_second}`` for the table."""

    def row(name, m, e, ips):
        return {"estimator": name, "mean_px": m.get("mean_px"), "p99_px": m.get("p99_px"), "max_px": m.get("max_px"),
                "eps_hat_px": e.get("eps_hat_px"), "images_per_second": ips}

    rows = [row("network", network_metrics, network_eps, network_ips),
            row(baseline.name, baseline.metrics, baseline.eps_hat, baseline.images_per_second)]
    p_net, p_cen = network_metrics.get("p99_px"), baseline.metrics.get("p99_px")
    if p_net and p_cen is not None:
        rows[0]["p99_ratio_centroid_over_network"] = p_cen / p_net
    return rows


def format_table(rows: list[dict]) -> list[str]:
    """The comparison as aligned text lines (the CLI prints them)."""

    def f(v, spec):
        return "-" if v is None else format(v, spec)

    lines = [f"{'estimator':<26} {'mean px':>9} {'p99 px':>9} {'max px':>9} {'eps_hat px':>11} {'images/s':>10}"]
    for r in rows:
        lines.append(f"{r['estimator']:<26} {f(r['mean_px'], '9.3f')} {f(r['p99_px'], '9.3f')} {f(r['max_px'], '9.3f')} "
                     f"{f(r['eps_hat_px'], '11.3f')} {f(r['images_per_second'], '10,.0f')}")
    ratio = rows[0].get("p99_ratio_centroid_over_network")
    if ratio is not None:
        lines.append(f"centroid p99 / network p99 = {ratio:.1f}x")
    return lines
