"""The costs of the time-varying problem ``min_u phi_k(u) + psi_k(h(u, w_k))``, batched.

* ``phi_k(u)``: zero (the paper) or ``1/2 weight |u - target|^2`` (:data:`PHI`).
* ``psi_k(r) = 1/2 |r - r_d,k|^2 - lambda_k sum_i log(b_i - a_i^T r)`` with
  ``lambda_k = lambda_0 exp(-gamma k)`` (paper: ``lambda_0 = 1``, ``gamma = 0.1``) over the
  free-space polytope ``F_k = {r : a_i^T r < b_i}``.

The half-planes arrive as arrays ``a (N, M, 2)``, ``b (N, M)`` (built by the caller from the
scene's obstacles; this module does not know the scene). Everything is analytic:
values, gradients and Hessians, each batched on the leading axis. Where a point is
outside ``F_k`` the barrier is undefined: values are ``+inf`` and :meth:`Psi.defined`
is False there.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from percopt_cli.core.config import CostConfig, PhiConfig

__all__ = ["barrier_weight", "ZeroPhi", "QuadraticPhi", "PHI", "make_phi", "Psi", "Cost", "make_cost"]


def barrier_weight(k: int | np.ndarray, lambda0: float, gamma: float) -> np.ndarray:
    """``lambda_k = lambda_0 exp(-gamma k)``."""
    return lambda0 * np.exp(-gamma * np.asarray(k, dtype=np.float64))


# --------------------------------------------------------------------------- phi


@dataclass(frozen=True)
class ZeroPhi:
    """``phi_k(u) = 0``."""

    m: int

    def value(self, u: np.ndarray) -> np.ndarray:
        return np.zeros(u.shape[:-1])

    def grad(self, u: np.ndarray) -> np.ndarray:
        return np.zeros_like(u)

    def hess(self, u: np.ndarray) -> np.ndarray:
        return np.zeros(u.shape + (u.shape[-1],))

    def quadratic(self) -> tuple[np.ndarray, np.ndarray]:
        """``(Q, q)`` with ``phi(u) = 1/2 u^T Q u + q^T u + const``."""
        return np.zeros((self.m, self.m)), np.zeros(self.m)


@dataclass(frozen=True)
class QuadraticPhi:
    """``phi_k(u) = 1/2 weight |u - target|^2``."""

    weight: float
    target: np.ndarray

    @property
    def m(self) -> int:
        return int(self.target.shape[0])

    def value(self, u: np.ndarray) -> np.ndarray:
        d = u - self.target
        return 0.5 * self.weight * np.einsum("...i,...i->...", d, d)

    def grad(self, u: np.ndarray) -> np.ndarray:
        return self.weight * (u - self.target)

    def hess(self, u: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.weight * np.eye(self.m), u.shape + (self.m,)).copy()

    def quadratic(self) -> tuple[np.ndarray, np.ndarray]:
        return self.weight * np.eye(self.m), -self.weight * self.target


def _zero_phi(cfg: PhiConfig, m: int) -> ZeroPhi:
    return ZeroPhi(m=m)


def _quadratic_phi(cfg: PhiConfig, m: int) -> QuadraticPhi:
    target = np.zeros(m) if cfg.target is None else np.asarray(cfg.target, dtype=np.float64)
    return QuadraticPhi(weight=float(cfg.weight), target=target)


PHI: dict[str, Callable[[PhiConfig, int], ZeroPhi | QuadraticPhi]] = {"zero": _zero_phi, "quadratic": _quadratic_phi}
"""``cost.phi.kind`` -> builder ``(section, m)``."""


def make_phi(cfg: PhiConfig, m: int) -> ZeroPhi | QuadraticPhi:
    return PHI[cfg.kind](cfg, m)


# --------------------------------------------------------------------------- psi


@dataclass(frozen=True)
class Psi:
    """``psi_k(r) = 1/2 |r - r_d|^2 - lambda sum_i log(b_i - a_i^T r)`` for a batch.

    Every method takes ``r (N, 2)``, ``r_d (N, 2)``, ``lam`` (scalar or ``(N,)``) and the
    half-planes ``a (N, M, 2)``, ``b (N, M)``; ``barrier=False`` drops the log term.
    """

    barrier: bool = True

    @staticmethod
    def slack(r: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``s_i = b_i - a_i^T r``, ``(N, M)``; positive inside ``F``."""
        return b - np.einsum("nmj,nj->nm", a, r)

    def defined(self, r: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: ``r`` is strictly inside every half-plane (the barrier is finite)."""
        if not self.barrier or a.shape[1] == 0:
            return np.ones(r.shape[0], dtype=bool)
        return np.all(self.slack(r, a, b) > 0, axis=1)

    def value(self, r, r_d, lam, a, b) -> np.ndarray:
        d = r - r_d
        out = 0.5 * np.einsum("ni,ni->n", d, d)
        if self.barrier and a.shape[1]:
            s = self.slack(r, a, b)
            with np.errstate(divide="ignore", invalid="ignore"):
                logs = np.where(s > 0, np.log(np.where(s > 0, s, 1.0)), -np.inf)
            out = out - np.asarray(lam) * logs.sum(axis=1)
            out = np.where(np.all(s > 0, axis=1), out, np.inf)
        return out

    def grad(self, r, r_d, lam, a, b) -> np.ndarray:
        """``r - r_d + lambda sum_i a_i / s_i`` (``nan`` rows where undefined)."""
        g = r - r_d
        if self.barrier and a.shape[1]:
            s = self.slack(r, a, b)
            ok = np.all(s > 0, axis=1)
            inv = 1.0 / np.where(s > 0, s, np.nan)
            g = g + np.asarray(lam).reshape(-1, 1) * np.einsum("nmj,nm->nj", a, inv)
            g = np.where(ok[:, None], g, np.nan)
        return g

    def hess(self, r, r_d, lam, a, b) -> np.ndarray:
        """``I + lambda sum_i a_i a_i^T / s_i^2``, ``(N, 2, 2)``."""
        n = r.shape[0]
        Hm = np.broadcast_to(np.eye(r.shape[1]), (n, r.shape[1], r.shape[1])).copy()
        if self.barrier and a.shape[1]:
            s = self.slack(r, a, b)
            inv2 = 1.0 / np.where(s > 0, s, np.nan) ** 2
            Hm = Hm + np.asarray(lam).reshape(-1, 1, 1) * np.einsum("nmi,nmj,nm->nij", a, a, inv2)
        return Hm


# --------------------------------------------------------------------------- the bundle


@dataclass(frozen=True)
class Cost:
    """``phi_k + psi_k``: the cost section resolved for a plant with ``m`` inputs, in metres.

    ``lambda0`` is the barrier weight in metres: the config's ``cost.lambda0 / units^2``
    (``units``: map units per metre of the config's ``cost.units``; see :func:`make_cost`).
    """

    phi: ZeroPhi | QuadraticPhi
    psi: Psi
    lambda0: float
    gamma: float
    units: float = 1.0

    def lam(self, k: int | np.ndarray) -> np.ndarray:
        """``lambda_k`` in metres (``lambda0 exp(-gamma k)``)."""
        return barrier_weight(k, self.lambda0, self.gamma)


def make_cost(cfg: CostConfig, m: int) -> Cost:
    """The cost of a config's ``cost`` section for ``m`` inputs.

    ``cost.units`` (``s`` map units per metre) states the cost in the map's units: every
    length ``l`` is ``s l`` there. Scaling every length of the problem by ``s`` (positions,
    obstacles, waypoints and the input, a position for the unicycle) leaves the tracking
    term's gradient step and ``phi`` unchanged and the barrier's gradient ``lambda a / s_i``
    smaller by ``s`` relative to them: ``psi`` in map units is ``s^2`` times ``psi`` in
    metres with the weight ``lambda / s^2``, plus a constant, so Algorithm 1's step and the
    optimum ``u*_k`` in map units are the metre ones with ``lambda0 / s^2``.
    """
    s = float(cfg.units)
    return Cost(phi=make_phi(cfg.phi, m), psi=Psi(barrier=bool(cfg.barrier)),
                lambda0=float(cfg.lambda0) / (s * s), gamma=float(cfg.gamma), units=s)
