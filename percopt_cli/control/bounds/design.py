"""``percopt bounds --derive --design``: the loop parameters with the smallest certified asymptotic radius.

The search is over ``tau`` and ``eta`` and, where the user gives ranges, ``plant.kappa``,
``cost.lambda0`` and ``cost.safety``. Each outer point (``kappa, lambda0, safety``) is derived
once (its constants are valid on the region ``bounds.delta`` states); ``tau`` then changes only
``c_w`` (through the unicycle's ``J(kappa tau)``, or ``exp(-d3 tau / 2)``), and ``eta`` only
``c_P`` and the step's gains, so the inner search replaces those in the derived
:class:`~.theorem.BoundInputs`. For each ``tau`` the radius is minimised over ``eta`` by a grid
and a bounded scalar search inside the Schur interval ``(0, eta_max_schur)``.

A point counts only where the theorem certifies it; whether a run stays in the region is a
property of a run, which the caller checks by simulating the best points
(``cli/bounds_design.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from percopt_cli.control.bounds.contraction import unicycle_J
from percopt_cli.control.bounds.report import _corrected_bound
from percopt_cli.control.bounds.theorem import (
    BoundInputs,
    choose_c,
    eta_max_schur,
    jump_column,
    output_matrices,
    spectral_norm,
    spectral_radius,
    theorem_matrices,
)
from percopt_cli.core.reprs import short_repr

__all__ = ["DesignPoint", "DesignResult", "asymptotic_radius", "retime", "search"]

OUTER_POINTS = 4  # points per optional range (kappa, lambda0, safety)
TAU_POINTS = 14


@dataclass(frozen=True)
class DesignPoint:
    """One evaluated parameter set and its certified radius (``inf``: not certified)."""

    params: dict[str, float]
    radius: float
    rho: float | None

    def to_dict(self) -> dict[str, Any]:
        return {"params": self.params, "radius": self.radius if math.isfinite(self.radius) else None, "rho": self.rho}


@dataclass(frozen=True)
class DesignResult:
    """The ranked certified points (best first) and how many points were evaluated."""

    __repr__ = short_repr

    ranked: tuple[DesignPoint, ...]
    evaluated: int
    outer: int


def asymptotic_radius(inp: BoundInputs, variant: str) -> tuple[float, float | None]:
    """``(radius, rho)``: the variant's asymptotic term where it certifies, ``inf`` otherwise.

    tight: ``|P (I - M1)^-1 (M2 nu + M3 sqrt(sigma_w) + M4 jump)|``; corrected:
    ``N1 r / (1 - c) (|M2| |nu| + |M3| sqrt(sigma_w) + |M4| jump)`` at the ``c`` of :func:`choose_c`.
    """
    c_P = inp.c_P
    if c_P is None or not c_P < 1:
        return math.inf, None
    mats = theorem_matrices(variant, inp)
    if mats is None or not np.all(np.isfinite(mats[0])):
        return math.inf, None
    M1, M2, M3 = mats
    rho = spectral_radius(M1)
    if not rho < 1:
        return math.inf, rho
    P, Q = output_matrices(inp)
    if variant == "tight":
        drive = M2 @ np.array([inp.drift, inp.eps]) + M3[:, 0] * math.sqrt(inp.sigma_w) + jump_column(inp) * inp.jump
        return float(np.linalg.norm(P @ np.linalg.solve(np.eye(2) - M1, drive))), rho
    c, r, K = choose_c(M1, lambda r, c: r / (1 - c))
    if K is None:
        return math.inf, rho
    N1, N2 = float(spectral_norm(P)), float(spectral_norm(Q))
    return float(_corrected_bound(inp, M2, M3, np.zeros(1), N1, N2, c, r)[2]), rho


def retime(inp: BoundInputs, tau: float, eta: float) -> BoundInputs:
    """``inp`` at another ``tau`` and ``eta``: ``d3`` follows ``J(kappa tau)`` for the unicycle (fixed ``d3`` otherwise)."""
    if inp.unicycle_kappa is not None:
        J = unicycle_J(inp.unicycle_kappa * tau)
        d3 = 2 * J / tau if J > 0 else 1e-300
        return replace(inp, tau=float(tau), eta=float(eta), d3=d3)
    return replace(inp, tau=float(tau), eta=float(eta))


def _best_eta(inp: BoundInputs, variant: str, eta_range: tuple[float, float]) -> tuple[float, float, float | None, int]:
    """The ``eta`` in ``eta_range`` (and the Schur interval) with the smallest radius at ``inp.tau``."""
    from scipy.optimize import minimize_scalar

    hi = eta_max_schur("corrected", inp)
    if hi is None:
        return math.inf, math.nan, None, 1
    lo, hi = eta_range[0], min(eta_range[1], hi)
    if not lo < hi:
        return math.inf, math.nan, None, 1
    grid = np.linspace(lo, hi, 9)[:-1] + (hi - lo) / 16
    vals = [asymptotic_radius(replace(inp, eta=float(e)), variant) for e in grid]
    n = len(grid)
    i = int(np.argmin([v[0] for v in vals]))
    if not math.isfinite(vals[i][0]):
        return math.inf, math.nan, None, n
    a, b = max(lo, grid[i] - (hi - lo) / 8), min(hi, grid[i] + (hi - lo) / 8)
    res = minimize_scalar(lambda e: asymptotic_radius(replace(inp, eta=float(e)), variant)[0], bounds=(a, b),
                          method="bounded", options={"xatol": 1e-4 * (hi - lo)})
    n += int(res.nfev)
    if math.isfinite(res.fun) and res.fun < vals[i][0]:
        r, rho = asymptotic_radius(replace(inp, eta=float(res.x)), variant)
        return r, float(res.x), rho, n
    return vals[i][0], float(grid[i]), vals[i][1], n


def _grid(lo: float, hi: float, n: int, log: bool) -> np.ndarray:
    if log and lo > 0:
        return np.geomspace(lo, hi, n)
    return np.linspace(lo, hi, n)


def search(derive: Callable[[dict[str, float]], BoundInputs], variant: str, ranges: dict[str, tuple[float, float]],
           defaults: dict[str, float], progress: Callable[[int], None] | None = None) -> DesignResult:
    """Evaluate the grid; ``derive(outer_params)`` gives the derived inputs of an outer point.

    ``ranges`` may hold ``tau``, ``eta``, ``kappa``, ``lambda0``, ``safety``; ``defaults`` gives
    the config's value of each (an absent range stays at its default; ``tau`` defaults to
    ``[tau / 4, 8 tau]`` and ``eta`` to ``(0, 2]``).
    """
    tau_r = ranges.get("tau", (defaults["tau"] / 4, defaults["tau"] * 8))
    eta_r = ranges.get("eta", (1e-4, 2.0))
    outer_axes = {name: _grid(*ranges[name], OUTER_POINTS, log=name == "lambda0")
                  for name in ("kappa", "lambda0", "safety") if name in ranges}
    combos = [dict(zip(outer_axes, vals, strict=True)) for vals in _product(list(outer_axes.values()))] or [{}]
    taus = _grid(*tau_r, TAU_POINTS, log=True)
    points: list[DesignPoint] = []
    evaluated = 0
    for outer in combos:
        base = derive(outer)
        for tau in taus:
            r, eta, rho, n = _best_eta(retime(base, tau, base.eta), variant, eta_r)
            evaluated += n
            params = {**{k: float(v) for k, v in outer.items()}, "tau": float(tau), "eta": eta}
            points.append(DesignPoint(params=params, radius=r, rho=rho))
            if progress is not None:
                progress(1)
    ranked = sorted((p for p in points if math.isfinite(p.radius)), key=lambda p: p.radius)
    return DesignResult(ranked=tuple(ranked), evaluated=evaluated, outer=len(combos))


def _product(axes: list[np.ndarray]) -> list[tuple[float, ...]]:
    out: list[tuple[float, ...]] = [()]
    for ax in axes:
        out = [t + (float(v),) for t in out for v in ax]
    return out if axes else []
