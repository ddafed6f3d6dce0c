"""Runs as tables: ``RunResult.to_pandas()`` and ``Trajectory.to_pandas()`` (pandas is optional: ``percopt[pandas]``).

A long table, one row per episode and sample (and loop, for a run), in this column order:

=================  ==========================================================================
``loop``           ``perception`` or ``oracle`` (run tables only)
``episode``        episode index ``e``
``k``, ``t``       sample index and time ``t_k = k tau`` (seconds)
``x0`` .. ``x{n-1}`` the plant state ``x_k`` (unicycle: a, b, theta)
``r_a``, ``r_b``   the position the cost and the camera see
``x_hat_a``, ``x_hat_b`` the estimate the controller used
``u0`` .. ``u{m-1}`` the input ``u_k`` (held on ``[t_k, t_{k+1})``)
``u_star0`` ..     the optimum ``u*_k``; ``r_star_a``, ``r_star_b`` its position
``z_norm``         ``|z_k| = |(x_k - x*_k, u_k - u*_k)|``
``r_err``          ``|r_k - r*_k|``
``lambda``         the barrier weight ``lambda_k``
``waypoint``       the active waypoint's index
``fault``          the step was skipped (the estimate outside ``F_k``)
``held``, ``gated`` the step was held (low confidence or the motion gate), and by the gate
``confidence``     the estimator's confidence (NaN without one)
``clearance``      the smallest signed clearance to an obstacle (negative: inside)
``optimum_ok``     the optimum was found
``alive``          the episode was still running
=================  ==========================================================================
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["trajectory_columns", "trajectory_frame", "run_frame"]


def _pandas() -> Any:
    try:
        import pandas as pd
    except ImportError:  # pragma: no cover - pandas is installed with the test extra
        raise ImportError("to_pandas needs pandas: pip install 'percopt[pandas]'") from None
    return pd


def trajectory_columns(tr: Any) -> dict[str, np.ndarray]:
    """The table's columns (module docstring) as flat ``(E * S,)`` arrays, episode-major."""
    E, S = tr.episodes, tr.samples
    n, m = tr.x.shape[-1], tr.u.shape[-1]

    def flat(a: np.ndarray | None, fill: float | bool = np.nan, dtype: Any = None) -> np.ndarray:
        if a is None:
            return np.full(E * S, fill, dtype=dtype)
        return np.asarray(a).reshape(E * S)

    cols: dict[str, np.ndarray] = {"episode": np.repeat(np.arange(E), S), "k": np.tile(np.arange(S), E),
                                   "t": np.tile(tr.t, E)}
    cols.update({f"x{i}": tr.x[..., i].reshape(-1) for i in range(n)})
    cols.update({"r_a": tr.r[..., 0].reshape(-1), "r_b": tr.r[..., 1].reshape(-1),
                 "x_hat_a": tr.x_hat[..., 0].reshape(-1), "x_hat_b": tr.x_hat[..., 1].reshape(-1)})
    cols.update({f"u{i}": tr.u[..., i].reshape(-1) for i in range(m)})
    cols.update({f"u_star{i}": tr.u_star[..., i].reshape(-1) for i in range(m)})
    cols.update({"r_star_a": tr.r_star[..., 0].reshape(-1), "r_star_b": tr.r_star[..., 1].reshape(-1),
                 "z_norm": flat(tr.z_norm), "r_err": flat(tr.r_err), "lambda": np.tile(tr.lambda_k, E),
                 "waypoint": flat(tr.waypoint), "fault": flat(tr.fault),
                 "held": flat(tr.held, False, bool), "gated": flat(tr.gated, False, bool),
                 "confidence": flat(tr.confidence),
                 "clearance": (tr.clearance.min(axis=-1).reshape(-1) if tr.clearance.shape[-1]
                               else np.full(E * S, np.inf)),
                 "optimum_ok": flat(tr.optimum_ok, False, bool), "alive": flat(tr.alive)})
    return cols


def trajectory_frame(tr: Any) -> Any:
    """One loop as a ``pandas.DataFrame`` (module docstring)."""
    return _pandas().DataFrame(trajectory_columns(tr))


def run_frame(run: Any) -> Any:
    """Both loops of a run, the perception loop first, with a leading ``loop`` column."""
    pd = _pandas()
    parts = []
    for label, tr in (("perception", run.perception), ("oracle", run.oracle)):
        cols = trajectory_columns(tr)
        parts.append(pd.DataFrame({"loop": pd.Categorical([label] * len(cols["k"]),
                                                          categories=["perception", "oracle"]), **cols}))
    return pd.concat(parts, ignore_index=True)
