"""How the free space ``F_k`` moves with the point it is built at: ``l_F``, ``l_self`` and ``jump`` (docs/theory.md).

The controller evaluates ``G(x_hat) = grad psi(x_hat; F(x_hat))``: the half-planes
``a_i(p)^T r <= b_i(p)`` are built at ``p = x_hat``. The optimum's problem uses ``F(r)``, built
at the true position. The perception term of Theorem 1 needs

    |G(x_hat) - G(r)| <= l_e |x_hat - r| + jump.

With the barrier term ``g_i(r; p) = lambda a_i(p) / s_i(r; p)``, ``s_i = b_i(p) - a_i(p)^T r``:

* a keep-out convex obstacle (a disc of radius ``rho0``, or a polygon, ``rho0 = 0``): its normal
  is ``a(p) = -grad d(p)`` (``d`` the distance to the obstacle), so ``|da/dp| <= 1 / (d + rho0)``
  and, on the diagonal ``r = p``, ``ds/dp = 0``: ``|d g / dp| = lambda / ((d + rho0) s)`` and
  ``|d g / dr| = lambda / s^2``. With the slack ``s >= delta`` and ``d = margin + s``:
  ``l_F = sum_i lambda / ((margin + rho0_i + delta) delta)``. The two derivatives act on
  orthogonal directions (``dg/dr ~ a a^T``, ``dg/dp ~ I - a a^T``), so the total derivative of
  ``G`` is at most ``lambda max(1/s^2, 1/((d + rho0) s)) = lambda / s^2``: ``l_self = l_x``.
  The nearest-boundary map is the projection onto a convex set: continuous, no jump.
* an enclosure (keep-in convex polygon): inside, the nearest wall is constant on each cell of
  the medial axis, so ``dg/dp = 0`` there and ``dg/dr = lambda n n^T / s^2``; where the nearest
  wall changes the gradient jumps. When ``r`` and ``x_hat`` lie in different cells,
  ``|g(x_hat) - g(r)| <= lambda (1 / s(x_hat) + 1 / s(r)) <= 2 lambda / delta``: ``jump``.

Pure numpy; no printing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from percopt_cli.core.config import DiscObstacle, EnclosureObstacle
from percopt_cli.world.scene import Scene

__all__ = ["FreeSpaceConstants", "freespace_constants", "obstacle_kinds", "curvature_radii"]


@dataclass(frozen=True)
class FreeSpaceConstants:
    """``l_F``, ``l_self`` and ``jump`` of the barrier on the region ``{every slack >= delta}``, position units."""

    l_F: float
    l_self: float
    jump: float
    sources: dict[str, str]


def obstacle_kinds(scene: Scene) -> np.ndarray:
    """``(M,)`` bool: True for an enclosure (keep-in), False for a keep-out obstacle."""
    return np.array([isinstance(o, EnclosureObstacle) for o in scene.config.obstacles], dtype=bool)


def curvature_radii(scene: Scene) -> np.ndarray:
    """``(M,)`` ``rho0``: a disc's radius, 0 for a polygon (its normal turns only around a vertex)."""
    return np.array([float(o.radius) if isinstance(o, DiscObstacle) else 0.0 for o in scene.config.obstacles])


def freespace_constants(scene: Scene, margin: float, lam0: float, delta: float) -> FreeSpaceConstants:
    """The a priori constants on the region where every slack the derivation uses is at least ``delta``.

    ``lam0`` is the largest barrier weight (``lambda_0``; 0 without the barrier). Returns
    ``l_F = sum_keep-out lam0 / ((margin + rho0 + delta) delta)``, ``l_self = 1 + lam0 M / delta^2``
    (the quadratic part's Hessian is ``I``) and ``jump = 2 lam0 / delta`` per enclosure.
    """
    enclosure = obstacle_kinds(scene)
    rho0 = curvature_radii(scene)
    M = enclosure.size
    if lam0 <= 0 or M == 0:
        why = "no barrier" if lam0 <= 0 else "no obstacles"
        return FreeSpaceConstants(l_F=0.0, l_self=1.0, jump=0.0, sources={
            "l_F": f"derived: 0 ({why}: F_k does not act on the gradient)",
            "l_self": f"derived: 1 ({why}: psi's Hessian is I)",
            "jump": f"derived: 0 ({why})"})
    keep_out = ~enclosure
    l_F = float(np.sum(lam0 / ((margin + rho0[keep_out] + delta) * delta)))
    l_self = 1.0 + lam0 * M / delta ** 2
    n_enc = int(enclosure.sum())
    jump = 2.0 * lam0 / delta * n_enc
    return FreeSpaceConstants(l_F=l_F, l_self=l_self, jump=jump, sources={
        "l_F": (f"derived: sum over the {int(keep_out.sum())} keep-out obstacles of lambda0 / ((margin + rho0 + delta) "
                f"delta), margin = {margin:g}, delta = {delta:g} (the half-plane's turn as the point it is built at "
                "moves; valid where every slack >= bounds.delta)"),
        "l_self": (f"derived: 1 + lambda0 M / delta^2 = 1 + {lam0:g} * {M} / {delta:g}^2 (total derivative of "
                   "r -> grad psi(r; F(r)): normal and tangential parts are orthogonal)"),
        "jump": (f"derived: 2 lambda0 / delta per enclosure = {jump:.4g} (its nearest wall changes across the medial "
                 "axis)" if n_enc else "derived: 0 (no enclosure: the nearest-boundary maps are continuous)"),
    })
