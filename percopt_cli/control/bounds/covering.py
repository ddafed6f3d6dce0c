"""An eps that holds in closed loop: per-state exceedance on a covering of the tube (``bounds.eps.kind: covering``).

The renderer draws fresh randomness at every sample, so a bound ``P(accepted and |x_hat - r|
> eps | state x) <= delta`` for every state the loop can reach gives, by the union bound, all
``K`` samples of an episode within eps with probability ``>= 1 - K delta`` -- no exchangeability
of closed-loop images with a calibration set is needed. :func:`verify_eps` estimates that
probability on a covering of the a priori tube (:class:`~.tube.TubeCheck`): positions on a square
grid of ``spacing`` over the tube, ``headings`` headings each, ``renderings`` images per state,
and reports the worst state's Clopper-Pearson upper confidence limit.

The remaining assumption, stated plainly: every state of the tube lies within
``rho = spacing / sqrt 2`` (and half a heading step) of a covering state, and its exceedance
probability at ``eps`` is at most the covering state's at ``eps - rho`` (the estimate moves no
more than the state does between neighbouring covering states). The check therefore counts
errors above ``eps - rho``; a covering with ``rho >= bounds.delta`` is refused as too coarse.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from percopt_cli.control.bounds.tube import TubeCheck
from percopt_cli.core.errors import ConfigError

__all__ = ["CoveringResult", "clopper_pearson_upper", "renderings_needed", "covering_states", "verify_eps",
           "check_covering"]


def clopper_pearson_upper(failures: np.ndarray | int, n: int, confidence: float) -> np.ndarray:
    """One-sided Clopper-Pearson upper limit of a binomial proportion at ``confidence`` (``failures`` of ``n``)."""
    from scipy.stats import beta

    x = np.asarray(failures, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        up = beta.ppf(confidence, x + 1, n - x)
    return np.where(x >= n, 1.0, up)


def renderings_needed(delta: float, confidence: float) -> int:
    """The fewest renderings per state whose upper limit with no failure is ``<= delta``: ``(1 - delta)^n <= 1 - conf``."""
    return int(math.ceil(math.log(1.0 - confidence) / math.log1p(-delta)))


def check_covering(spacing: float, headings: int, renderings: int, confidence: float, delta: float | None,
                   region_delta: float) -> None:
    """Bad input (ConfigError, one line each): a covering too coarse or too small for the requested level."""
    problems = []
    if delta is None:
        problems.append("bounds.eps.delta: needed with bounds.eps.kind covering (the per-sample level)")
    else:
        need = renderings_needed(delta, confidence)
        if renderings < need:
            problems.append(f"bounds.eps.covering.renderings: {renderings} renderings per state are too few for "
                            f"delta = {delta:g} at confidence {confidence:g} (it needs {need})")
    rho = spacing / math.sqrt(2)
    if rho >= region_delta:
        problems.append(f"bounds.eps.covering.spacing: {spacing:g} m is too coarse: its covering radius spacing / "
                        f"sqrt 2 = {rho:.4g} m must be below bounds.delta = {region_delta:g} m")
    if headings < 1:
        problems.append(f"bounds.eps.covering.headings: must be >= 1 (got {headings})")
    if problems:
        raise ConfigError(*problems)


def covering_states(tube: TubeCheck, spacing: float, headings: int) -> np.ndarray:
    """``(N, 3)`` poses: a square grid of ``spacing`` over the tube's true-position balls, ``headings`` each."""
    rho = spacing / math.sqrt(2)
    pts = np.concatenate([c[np.isfinite(r)] for c, r in tube.balls])
    rad = np.concatenate([r[np.isfinite(r)] for _, r in tube.balls])
    lo, hi = (pts - rad[:, None]).min(axis=0) - spacing, (pts + rad[:, None]).max(axis=0) + spacing
    ga = np.arange(lo[0], hi[0] + spacing, spacing)
    gb = np.arange(lo[1], hi[1] + spacing, spacing)
    grid = np.stack(np.meshgrid(ga, gb, indexing="ij"), axis=-1).reshape(-1, 2)
    d = np.linalg.norm(grid[:, None] - pts[None], axis=-1)
    keep = np.any(d <= rad[None] + rho, axis=1)  # every tube point within rho of a kept grid point
    grid = grid[keep]
    th = (np.arange(headings) + 0.5) * 2 * math.pi / headings - math.pi
    return np.concatenate([np.column_stack([grid, np.full(len(grid), t)]) for t in th])


@dataclass(frozen=True)
class CoveringResult:
    """The covering's verdict on ``eps``: ``verified`` when the worst state's upper limit is ``<= delta``."""

    eps: float
    threshold: float  # eps - rho, the error counted as an exceedance
    states: int
    renderings: int
    worst_state: tuple[float, float, float]
    worst_failures: int
    worst_upper: float
    delta: float
    confidence: float
    accepted_share: float
    max_accepted_error: float

    @property
    def verified(self) -> bool:
        return self.worst_upper <= self.delta

    def line(self) -> str:
        a, b, th = self.worst_state
        return (f"eps = {self.eps:.4g} m over accepted estimates on a covering of the tube ({self.states} states x "
                f"{self.renderings} renderings): the worst state ({a:.3f}, {b:.3f}, {th:.2f} rad) had "
                f"{self.worst_failures} accepted errors above eps - rho = {self.threshold:.4g} m, upper limit "
                f"{self.worst_upper:.3g} at confidence {self.confidence:g} "
                + ("<= " if self.verified else "> ") + f"delta = {self.delta:g}")

    def to_dict(self) -> dict:
        return {**{k: getattr(self, k) for k in ("eps", "threshold", "states", "renderings", "worst_failures",
                                                 "worst_upper", "delta", "confidence", "accepted_share",
                                                 "max_accepted_error")},
                "worst_state": list(self.worst_state), "verified": self.verified, "line": self.line()}


def verify_eps(estimate: Callable[[np.ndarray, np.random.Generator], tuple[np.ndarray, np.ndarray | None]],
               states: np.ndarray, *, eps: float, spacing: float, renderings: int, delta: float, confidence: float,
               reject_below: float, rng: np.random.Generator, batch: int = 1024, progress=None) -> CoveringResult:
    """Count, per state, the accepted estimates (confidence ``>= reject_below``) with an error above ``eps - rho``.

    ``estimate(poses (N, 3), rng) -> (x_hat (N, 2), confidence (N,) or None)`` renders one fresh
    image per pose and reads it (the loop's renderer and estimator).
    """
    thr = eps - spacing / math.sqrt(2)
    S = states.shape[0]
    fails = np.zeros(S, dtype=np.int64)
    accepted = 0
    worst_err = 0.0
    reps = np.repeat(np.arange(S), renderings)
    for i in range(0, reps.size, batch):
        idx = reps[i:i + batch]
        x_hat, conf = estimate(states[idx], rng)
        err = np.linalg.norm(x_hat - states[idx, :2], axis=-1)
        acc = np.ones(idx.size, dtype=bool) if conf is None else conf >= reject_below
        np.add.at(fails, idx, (acc & (err > thr)).astype(np.int64))
        accepted += int(acc.sum())
        if acc.any():
            worst_err = max(worst_err, float(err[acc].max()))
        if progress is not None:
            progress(idx.size)
    j = int(np.argmax(fails))
    upper = float(clopper_pearson_upper(fails[j], renderings, confidence))
    return CoveringResult(eps=eps, threshold=thr, states=S, renderings=renderings,
                          worst_state=tuple(float(v) for v in states[j]), worst_failures=int(fails[j]),
                          worst_upper=upper, delta=delta, confidence=confidence,
                          accepted_share=accepted / max(reps.size, 1), max_accepted_error=worst_err)
