"""One evaluated set of images: a trained model's error tail, its calibration and its confidence.

:func:`percopt_cli.perception.evaluate.evaluate` (``percopt evaluate``, ``pc.evaluate``) runs
these on each set it evaluates.

A *set* is a stream of labelled images: the model's held-out test split (of its dataset,
or re-rendered from its seed for a model trained on fresh images), every image of another
dataset, or ``n`` fresh images rendered from the model's own data config with a seed no
training stream uses (``SeedSequence(seed, spawn_key=(7, chunk))``). For each set
:func:`evaluate_set` runs :meth:`NetworkEstimator.estimate_with_confidence` once and
reports:

- the tail (:func:`~percopt_cli.perception.metrics.tail_summary`: mean, p50, p99, p99.9,
  max, shares above 1 and 2 px);
- ``eps_hat`` at the requested ``delta`` and at every level of
  :data:`~percopt_cli.perception.metrics.EPS_LEVELS` the set is large enough for, and the
  share of the set that the model's stored bounds cover (its calibration check);
- the confidence's trade-off: for each rejected share, the worst and the p99.9 accepted
  error (:func:`tradeoff`), and what ``reject_below`` gives;
- the 25 worst images, kept while streaming (for ``worst.png``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from percopt_cli.perception.metrics import (
    EPS_LEVELS,
    conformal_levels,
    error_summary,
    position_errors,
    tail_summary,
)
from percopt_cli.perception.sources import Batch

__all__ = ["SetResult", "evaluate_set", "tradeoff", "reject_summary", "summarize", "REJECT_SHARES", "WORST"]

WORST = 25
REJECT_SHARES = (0.0, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1)


@dataclass
class SetResult:
    """One evaluated set: per-image errors, estimates and confidences, and the summaries."""

    name: str
    errors_m: np.ndarray
    positions: np.ndarray  # true (a, b), metres
    true_px: np.ndarray
    est_px: np.ndarray
    confidence: np.ndarray
    worst_images: np.ndarray  # (<= 25, H, W, 3), worst first
    worst_index: np.ndarray
    seconds: float = 0.0
    summary: dict = field(default_factory=dict)

    @property
    def errors_px(self) -> np.ndarray:
        return np.linalg.norm(self.est_px - self.true_px, axis=1)

    def to_dict(self) -> dict:
        return {"name": self.name, **self.summary}


def _keep_worst(best: tuple[np.ndarray, np.ndarray, np.ndarray], images: np.ndarray, err: np.ndarray,
                offset: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge a chunk into the ``k`` largest errors seen so far: ``(errors, global indices, images)``."""
    e0, i0, im0 = best
    e = np.concatenate([e0, err])
    idx = np.concatenate([i0, offset + np.arange(err.size)])
    ims = np.concatenate([im0, images]) if im0.size else images
    order = np.lexsort((idx, -e))[:k]  # largest first; ties: the earlier image
    return e[order], idx[order], ims[order]


def evaluate_set(estimator, batches: Iterable[Batch], name: str,
                 progress: Callable[[int], None] | None = None) -> SetResult:
    """Run the estimator (positions and confidence) over a stream of labelled images."""
    import time

    cam = estimator._camera
    est_m, conf, states = [], [], []
    h = cam.size
    best = (np.zeros(0), np.zeros(0, np.int64), np.zeros((0, h, h, 3), np.uint8))
    n = 0
    seconds = 0.0
    for b in batches:
        t0 = time.perf_counter()
        pos, c = estimator.estimate_with_confidence(b.images)
        seconds += time.perf_counter() - t0
        err = position_errors(pos, b.states)
        best = _keep_worst(best, b.images, err, n, WORST)
        est_m.append(pos)
        conf.append(c)
        states.append(np.asarray(b.states, dtype=np.float64))
        n += len(b.images)
        if progress is not None:
            progress(len(b.images))
    pos = np.concatenate(est_m) if est_m else np.zeros((0, 2))
    st = np.concatenate(states) if states else np.zeros((0, 3))
    return SetResult(
        name=name, errors_m=position_errors(pos, st), positions=st[:, :2], true_px=cam.world_to_pixel(st[:, :2]),
        est_px=cam.world_to_pixel(pos), confidence=np.concatenate(conf) if conf else np.zeros(0),
        worst_images=best[2], worst_index=best[1], seconds=seconds,
    )


def tradeoff(errors_px: np.ndarray, confidence: np.ndarray, shares=REJECT_SHARES) -> list[dict]:
    """Reject the least confident share ``q`` of the images: the accepted ones' tail, per ``q``.

    The threshold is the confidence at rank ``floor(q n)`` (ties rejected together, so
    the rejected share can exceed ``q`` a little; it is reported as measured).
    """
    e = np.asarray(errors_px, dtype=np.float64)
    c = np.asarray(confidence, dtype=np.float64)
    n = e.size
    order = np.sort(c)
    rows = []
    for q in shares:
        thr = -np.inf if q <= 0 or n == 0 else float(order[min(n - 1, int(np.floor(q * n)))])
        rows.append(reject_summary(e, c, thr, q))
    return rows


def reject_summary(errors_px: np.ndarray, confidence: np.ndarray, threshold: float, share: float | None = None) -> dict:
    """What holding every estimate with confidence below ``threshold`` leaves: rejected share, accepted tail."""
    e = np.asarray(errors_px, dtype=np.float64)
    acc = np.asarray(confidence, dtype=np.float64) >= threshold
    a = e[acc]
    row = {"threshold": None if not np.isfinite(threshold) else float(threshold),
           "rejected_share": float(1 - acc.mean()) if e.size else 0.0,
           "accepted": int(acc.sum()),
           "max_px": float(a.max()) if a.size else None,
           "p99.9_px": float(np.quantile(a, 0.999)) if a.size else None,
           "p99_px": float(np.quantile(a, 0.99)) if a.size else None,
           "accepted_over_2px": int((a > 2.0).sum()),
           "rejected_over_2px": int((e[~acc] > 2.0).sum())}
    if share is not None:
        row["target_share"] = float(share)
    return row


def summarize(res: SetResult, mpp: float, delta: float, stored_levels: dict | None, reject_below: float) -> dict:
    """The set's summary record (tail, eps_hat at ``delta`` and the levels, coverage, confidence)."""
    e = res.errors_m
    levels = conformal_levels(e, sorted({*EPS_LEVELS, float(delta)}, reverse=True), mpp)
    cover = {}
    for key, rec in (stored_levels or {}).items():
        v = rec.get("eps_hat_m") if isinstance(rec, dict) else None
        cover[key] = None if v is None or not e.size else float(np.mean(e <= v))
    px = res.errors_px
    res.summary = {
        "tail": tail_summary(e, mpp),
        "metrics": error_summary(e, mpp),
        "eps_hat": levels[f"{float(delta):g}"],
        "eps_hat_levels": levels,
        "model_eps_hat_coverage": cover,
        "confidence": {
            "reject_below": float(reject_below),
            "at_reject_below": reject_summary(px, res.confidence, float(reject_below)),
            "tradeoff": tradeoff(px, res.confidence),
        },
        "images_per_second": float(e.size / res.seconds) if res.seconds > 0 else None,
        "worst": [{"index": int(i), "error_px": float(px[i]), "confidence": float(res.confidence[i]),
                   "true_px": [float(v) for v in res.true_px[i]], "est_px": [float(v) for v in res.est_px[i]]}
                  for i in res.worst_index],
    }
    return res.summary
