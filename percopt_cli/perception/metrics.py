"""Error statistics of a perception map and its split-conformal error bound.

No torch here: these are plain numpy functions of the residuals
``e_i = |p_hat(zeta_i) - x_i|`` (metres).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["error_summary", "conformal_bound", "position_errors"]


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
