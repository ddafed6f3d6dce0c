"""The unicycle's worst-heading contraction ``J(T)`` over one sampling interval (docs/theory.md).

With ``u`` held, the stabilizer gives ``|u - r|' = -kappa cos^2(phi) |u - r|`` and
``phi' = -kappa (phi + sin phi)``, so ``W`` contracts by ``exp(-J(kappa tau))`` per interval.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

__all__ = ["unicycle_J", "unicycle_tau_for_J"]


_PHI_TABLE: dict[float, Any] = {}


def _phi_table(t_end: float) -> tuple[np.ndarray, Any]:
    """``G(t) = int_0^t cos^2 Phi``, ``Phi' = -(Phi + sin Phi)``, ``Phi(0) = pi``, on a grid to ``t_end``."""
    # One table per 5 s block of t_end (at least 40 s), never a longer one left by an earlier
    # call: J(T) must not depend on the process's history (a sweep's points give identical
    # bytes on any worker).
    t_end = max(40.0, 5.0 * math.ceil(t_end / 5.0))
    cached = _PHI_TABLE.get(t_end)
    if cached is not None:
        return cached
    from scipy.integrate import solve_ivp
    from scipy.interpolate import CubicSpline

    grid = np.linspace(0.0, t_end, int(t_end * 2000) + 1)

    def rhs(t, y):
        return [-(y[0] + math.sin(y[0])), math.cos(y[0]) ** 2]

    sol = solve_ivp(rhs, (0.0, t_end), [math.pi, 0.0], t_eval=grid, rtol=1e-12, atol=1e-14, method="DOP853")
    G = CubicSpline(grid, sol.y[1])
    _PHI_TABLE[t_end] = (grid, G)
    return grid, G


def unicycle_J(T: float) -> float:
    """``J(T) = min_phi0 int_0^T cos^2 phi(s) ds`` along ``phi' = -(phi + sin phi)`` (time ``s = kappa t``).

    The stabilizer gives ``|u - r|' = -kappa cos^2(phi) |u - r|`` and ``phi' = -kappa (phi + sin phi)``,
    so over one interval ``W`` contracts by ``exp(-J(kappa tau))`` in the worst heading. Every
    heading lies on the one trajectory ``Phi`` from ``pi`` (the flow is monotone towards 0 and
    symmetric), so ``J(T) = min_t0 G(t0 + T) - G(t0)`` (``t0 = inf``: ``phi0 = 0``, value ``T``).
    The worst window straddles ``phi = pi/2``, where ``cos phi = 0`` and ``phi`` moves at speed
    ``pi/2 + 1``: ``J(T) ~ (pi/2 + 1)^2 T^3 / 12`` for small ``T``.
    """
    T = float(T)
    if T <= 0:
        return 0.0
    from scipy.optimize import minimize_scalar

    grid, G = _phi_table(T + 40.0)
    t0 = grid[grid <= grid[-1] - T]
    vals = G(t0 + T) - G(t0)
    i = int(np.argmin(vals))
    best = float(vals[i])
    lo, hi = t0[max(i - 1, 0)], t0[min(i + 1, t0.size - 1)]
    if hi > lo:
        res = minimize_scalar(lambda s: float(G(s + T) - G(s)), bounds=(lo, hi), method="bounded",
                              options={"xatol": 1e-12})
        best = min(best, float(res.fun))
    return max(0.0, min(best, T))


@functools.lru_cache(maxsize=256)
def unicycle_tau_for_J(target: float) -> float:
    """The smallest ``T`` with ``J(T) >= target`` (``J`` is increasing): Brent's method.

    Cached per target: a report asks for the same ``c*`` from several variants.
    """
    if target <= 0:
        return 0.0
    from scipy.optimize import brentq

    hi = max(1.0, target)
    while unicycle_J(hi) < target:
        hi *= 2
    return float(brentq(lambda T: unicycle_J(T) - target, 0.0, hi, xtol=1e-12, rtol=1e-12))


