"""Error statistics of a perception map and its split-conformal error bound.

No torch here: these are plain numpy functions of the residuals
``e_i = |p_hat(zeta_i) - x_i|`` (metres).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "error_summary",
    "tail_summary",
    "conformal_bound",
    "conformal_levels",
    "calibration_needed",
    "position_errors",
    "EPS_LEVELS",
]

EPS_LEVELS = (1e-2, 1e-3, 1e-4)
"""Miscoverage levels ``delta`` at which ``eps_hat`` is always computed: the certificate's union bound over
``K`` samples of an episode needs ``K delta`` small (600 samples at 1e-4: 6 %)."""


def position_errors(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Euclidean errors ``(N,)`` between predicted and true positions ``(N, 2)``."""
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)[:, :2]
    return np.linalg.norm(p - t, axis=1)


def error_summary(errors_m: np.ndarray, metres_per_pixel: float) -> dict:
    """Mean, median, p95, p99 and max of position errors, in metres and pixels.

    Parameters
    ----------
    errors_m : (N,) errors ``|p_hat(zeta_i) - x_i|``, metres.
    metres_per_pixel : the camera's scale (isotropic), so ``px = m / metres_per_pixel``.

    Returns
    -------
    dict
        ``n`` and ``{mean, median, p95, p99, max}_{m, px}`` (floats; NaN-free; an empty
        input gives ``n = 0`` and no statistics).
    """
    e = np.asarray(errors_m, dtype=np.float64).ravel()
    out: dict = {"n": int(e.size)}
    if e.size == 0:
        return out
    stats = {
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "p95": float(np.quantile(e, 0.95)),
        "p99": float(np.quantile(e, 0.99)),
        "max": float(e.max()),
    }
    for k, v in stats.items():
        out[f"{k}_m"] = v
    for k, v in stats.items():
        out[f"{k}_px"] = v / metres_per_pixel
    return out


def tail_summary(errors_m: np.ndarray, metres_per_pixel: float) -> dict:
    """The error distribution's tail: ``n``, mean, p50, p99, p99.9, max (px and m), shares above 1 and 2 px.

    Quantiles are numpy's (linear interpolation between order statistics); with fewer
    than 1,000 errors p99.9 is interpolated between the last two and says little.
    """
    e = np.asarray(errors_m, dtype=np.float64).ravel()
    out: dict = {"n": int(e.size)}
    if e.size == 0:
        return out
    px = e / metres_per_pixel
    stats = {"mean": float(px.mean()), "p50": float(np.quantile(px, 0.5)), "p99": float(np.quantile(px, 0.99)),
             "p99.9": float(np.quantile(px, 0.999)), "max": float(px.max())}
    for k, v in stats.items():
        out[f"{k}_px"] = v
    for k, v in stats.items():
        out[f"{k}_m"] = v * metres_per_pixel
    out["share_over_1px"] = float(np.mean(px > 1.0))
    out["share_over_2px"] = float(np.mean(px > 2.0))
    return out


def calibration_needed(delta: float) -> int:
    """The fewest calibration residuals for which :func:`conformal_bound` at ``delta`` has a value.

    ``k = ceil((n + 1)(1 - delta)) <= n`` holds from ``n = ceil((1 - delta) / delta)``: 99 at
    0.01, 999 at 1e-3, 9,999 at 1e-4 (where ``eps_hat`` is then the largest residual).
    """
    if not 0 < delta < 1:
        raise ValueError(f"delta must be in (0, 1) (got {delta})")
    n = max(1, math.ceil((1 - delta) / delta - 1e-6))
    while math.ceil((n + 1) * (1 - delta) - 1e-9) > n:  # the exact rule of conformal_bound (float rounding)
        n += 1
    while n > 1 and math.ceil(n * (1 - delta) - 1e-9) <= n - 1:
        n -= 1
    return n


def conformal_levels(residuals: np.ndarray, deltas, metres_per_pixel: float) -> dict:
    """:func:`conformal_bound` at each ``delta``: ``{"0.0001": {eps_hat_m, eps_hat_px, rank, n_calibration,
    needed, confidence}, ...}`` (``eps_hat_m`` None where the set is smaller than ``needed``)."""
    out = {}
    for d in deltas:
        b = conformal_bound(residuals, float(d))
        out[f"{float(d):g}"] = {
            "delta": float(d), "confidence": b["confidence"], "eps_hat_m": b["eps_hat_m"],
            "eps_hat_px": b["eps_hat_m"] / metres_per_pixel if b["eps_hat_m"] is not None else None,
            "rank": b["rank"], "n_calibration": b["n_calibration"], "needed": calibration_needed(float(d)),
        }
    return out


def conformal_bound(residuals: np.ndarray, delta: float) -> dict:
    """Split-conformal upper bound on the error at confidence ``1 - delta``.

    For ``n`` calibration residuals ``e_(1) <= ... <= e_(n)`` exchangeable with a fresh
    residual ``e``, ``eps_hat = e_(k)`` with ``k = ceil((n + 1)(1 - delta))`` satisfies
    ``P(e <= eps_hat) >= 1 - delta`` (Vovk et al. 2005; Angelopoulos & Bates 2021, Thm. 1).
    This is the number Theorem 1 needs for ``sup |p_hat(zeta) - p(zeta)|``, with the
    stated confidence.

    Returns
    -------
    dict
        ``eps_hat_m`` (None when ``k > n``: too few calibration samples for that
        confidence; at least ``ceil(1/delta) - 1`` are needed), ``value`` (the same, the
        key ``percopt bounds --model`` reads), ``delta``,
        ``confidence``, ``n_calibration``, ``rank`` (k).
    """
    if not 0 < delta < 1:
        raise ValueError(f"delta must be in (0, 1) (got {delta})")
    e = np.sort(np.asarray(residuals, dtype=np.float64).ravel())
    n = int(e.size)
    # The tolerance keeps float rounding ((99 + 1) * 0.99 = 99.00000000000001) off the rank.
    k = math.ceil((n + 1) * (1 - delta) - 1e-9)
    value = float(e[k - 1]) if 1 <= k <= n else None
    return {"eps_hat_m": value, "value": value, "delta": float(delta), "confidence": 1.0 - float(delta),
            "n_calibration": n, "rank": k}


def error_map_figure(path, positions: np.ndarray, errors_m: np.ndarray, camera, title: str = "") -> None:
    """Write ``error_map.png``: each image's error (pixels, log colour) at its true position.

    Parameters
    ----------
    path : output PNG file.
    positions : (N, 2) true positions, metres.
    errors_m : (N,) errors, metres.
    camera : :class:`percopt_cli.world.scene.Camera` (sets the axes and the pixel scale).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    px = np.asarray(errors_m, dtype=np.float64) / camera.metres_per_pixel
    p = np.asarray(positions, dtype=np.float64)
    fig, ax = plt.subplots(figsize=(6.4, 5.6), dpi=120)
    lo = max(float(np.min(px)) if px.size else 1e-3, 1e-3)
    hi = max(float(np.max(px)) if px.size else 1.0, lo * 10)
    order = np.argsort(px)  # the largest errors drawn last, on top
    sc = ax.scatter(p[order, 0], p[order, 1], c=np.maximum(px[order], lo), s=4, cmap="viridis",
                    norm=LogNorm(vmin=lo, vmax=hi), linewidths=0)
    a0, a1, b0, b1 = camera.bounds
    ax.set_xlim(a0, a1)
    ax.set_ylim(b0, b1)
    ax.set_aspect("equal")
    ax.set_xlabel("a (m)")
    ax.set_ylabel("b (m)")
    ax.set_title(title or "position error |p_hat - x| over the road")
    fig.colorbar(sc, ax=ax, label="error (px)")
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
