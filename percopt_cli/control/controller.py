"""Algorithm 1's update, the input set ``U_c`` with its exact projection, and the waypoint schedule.

    u_k = Proj_Uc{ u_{k-1} - eta (grad phi_k(u_{k-1}) + H^T grad psi_k(x_hat_k)) }

``U_c`` is a box (default: the workspace) or a convex polygon (:data:`UC_SETS`); both
project exactly in the Euclidean norm and expose their half-space form ``G u <= g`` for
the optimum. When the estimate ``x_hat_k`` lies where the barrier is undefined (outside
the inflated free space ``F_k``) the step is not taken: ``u_k = u_{k-1}`` and a fault is
flagged for that episode.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from percopt_cli.control.costs import Cost
from percopt_cli.core.config import ExperimentConfig, ScheduleConfig, UcConfig
from percopt_cli.core.errors import SimulationError

__all__ = ["Box", "Polygon", "UC_SETS", "make_uc", "step", "WaypointSchedule"]


# --------------------------------------------------------------------------- U_c


@dataclass(frozen=True)
class Box:
    """``U_c = {u : lower <= u <= upper}``."""

    lower: np.ndarray
    upper: np.ndarray

    @property
    def m(self) -> int:
        return int(self.lower.shape[0])

    def project(self, u: np.ndarray) -> np.ndarray:
        """Exact Euclidean projection (componentwise clip), ``(N, m)``."""
        return np.clip(u, self.lower, self.upper)

    def contains(self, u: np.ndarray, tol: float = 0.0) -> np.ndarray:
        return np.all((u >= self.lower - tol) & (u <= self.upper + tol), axis=-1)

    def halfspaces(self) -> tuple[np.ndarray, np.ndarray]:
        """``(G (2m, m), g (2m,))`` with ``U_c = {u : G u <= g}``."""
        eye = np.eye(self.m)
        return np.concatenate([eye, -eye]), np.concatenate([self.upper, -self.lower])


@dataclass(frozen=True)
class Polygon:
    """``U_c`` a convex polygon (2-D inputs), vertices stored counter-clockwise."""

    vertices: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
        object.__setattr__(self, "vertices", v if area > 0 else v[::-1].copy())

    m = 2

    def halfspaces(self) -> tuple[np.ndarray, np.ndarray]:
        """Outward unit normals ``G`` of the edges and offsets ``g``: ``U_c = {u : G u <= g}``."""
        v = self.vertices
        e = np.roll(v, -1, axis=0) - v
        normal = np.stack([e[:, 1], -e[:, 0]], axis=-1)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        return normal, np.einsum("ij,ij->i", normal, v)

    def contains(self, u: np.ndarray, tol: float = 0.0) -> np.ndarray:
        G, g = self.halfspaces()
        return np.all(u @ G.T <= g + tol, axis=-1)

    def project(self, u: np.ndarray) -> np.ndarray:
        """Exact Euclidean projection: ``u`` itself inside, else the nearest point of the boundary."""
        u = np.asarray(u, dtype=np.float64)
        a = self.vertices
        e = np.roll(a, -1, axis=0) - a
        rel = u[:, None, :] - a[None]
        t = np.clip(np.einsum("nej,ej->ne", rel, e) / np.einsum("ej,ej->e", e, e), 0.0, 1.0)
        q = a[None] + t[..., None] * e[None]
        d = np.einsum("nej,nej->ne", u[:, None] - q, u[:, None] - q)
        nearest = q[np.arange(u.shape[0]), np.argmin(d, axis=1)]
        return np.where(self.contains(u)[:, None], u, nearest)


def _box(cfg: UcConfig, workspace_box: tuple[np.ndarray, np.ndarray] | None, m: int) -> Box:
    if cfg.lower is None or cfg.upper is None:
        if workspace_box is None or m != 2:
            raise SimulationError(
                f"controller.Uc: a box U_c for {m} inputs needs lower and upper "
                "(the workspace default applies to 2 inputs only); set controller.Uc.lower and .upper"
            )
    lower = np.asarray(cfg.lower, dtype=np.float64) if cfg.lower is not None else workspace_box[0]
    upper = np.asarray(cfg.upper, dtype=np.float64) if cfg.upper is not None else workspace_box[1]
    problems = []
    for name, v in (("lower", lower), ("upper", upper)):
        if v.shape != (m,):
            problems.append(f"controller.Uc.{name}: has {v.size} entries but the plant has {m} inputs")
    if problems:
        raise SimulationError(*problems)
    if np.any(lower > upper):
        raise SimulationError(f"controller.Uc: U_c is empty (lower {lower.tolist()} > upper {upper.tolist()})")
    return Box(lower=lower, upper=upper)


def _polygon(cfg: UcConfig, workspace_box, m: int) -> Polygon:
    if m != 2:
        raise SimulationError(f"controller.Uc: a polygon U_c needs 2 inputs, the plant has {m}; use kind: box")
    return Polygon(vertices=np.asarray(cfg.vertices, dtype=np.float64))


UC_SETS: dict[str, Callable] = {"box": _box, "polygon": _polygon}
"""``controller.Uc.kind`` -> builder ``(section, workspace (lower, upper), m)``."""


def make_uc(cfg: ExperimentConfig, m: int) -> Box | Polygon:
    """``U_c`` of a config for a plant with ``m`` inputs (the box defaults to the workspace)."""
    ws = cfg.scene.workspace
    workspace_box = (np.array([ws.a[0], ws.b[0]], dtype=np.float64), np.array([ws.a[1], ws.b[1]], dtype=np.float64))
    return UC_SETS[cfg.controller.Uc.kind](cfg.controller.Uc, workspace_box, m)


# --------------------------------------------------------------------------- Algorithm 1


def step(u_prev: np.ndarray, x_hat: np.ndarray, k: int, cost: Cost, Uc: Box | Polygon, eta: float, *,
         r_d: np.ndarray, a: np.ndarray, b: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One projected-gradient step of Algorithm 1 for a batch of episodes.

    ``u_k = Proj_Uc{u_{k-1} - eta (grad phi_k(u_{k-1}) + H^T grad psi_k(x_hat_k))}``

    Parameters
    ----------
    u_prev : (N, m) ``u_{k-1}``.
    x_hat : (N, 2) estimated position ``x_hat_k``.
    k : sample index (sets ``lambda_k``).
    cost, Uc, eta : the cost, the input set and the step size.
    r_d : (N, 2) active waypoint of each episode.
    a, b : (N, M, 2), (N, M) half-planes of ``F_k`` built at ``x_hat``.
    H : (2, m) sensitivity of the steady-state position to the input.

    Returns
    -------
    u : (N, m) ``u_k``.
    fault : (N,) bool, True where ``x_hat`` is outside ``F_k``: there ``u_k = u_{k-1}``.
    """
    lam = cost.lam(k)
    fault = ~cost.psi.defined(x_hat, a, b)
    g_psi = cost.psi.grad(x_hat, r_d, lam, a, b)
    grad = cost.phi.grad(u_prev) + g_psi @ H
    u = Uc.project(u_prev - eta * np.where(fault[:, None], 0.0, grad))
    u = np.where(fault[:, None], u_prev, u)
    return u, fault


# --------------------------------------------------------------------------- waypoints


@dataclass(frozen=True)
class WaypointSchedule:
    """Which waypoint ``r_d,k`` is active.

    ``kind='time'``: waypoint ``j = min(floor(t_k / period), n - 1)`` (the paper's error
    jumps "coincide with variations of the reference"). ``kind='arrival'``: advance to
    the next waypoint (at most one per sample) once the *estimated* position is within
    ``radius`` of the active one; the last waypoint stays active.
    """

    waypoints: np.ndarray
    kind: str = "time"
    period: float = 6.0
    radius: float = 0.05

    @classmethod
    def from_config(cls, cfg: ScheduleConfig, waypoints: np.ndarray) -> "WaypointSchedule":
        return cls(waypoints=np.asarray(waypoints, dtype=np.float64), kind=cfg.kind,
                   period=float(cfg.period), radius=float(cfg.radius))

    @property
    def n(self) -> int:
        return int(self.waypoints.shape[0])

    def update(self, index: np.ndarray, t: float, position: np.ndarray) -> np.ndarray:
        """Active waypoint index ``(N,)`` at time ``t`` given the previous index and the estimate."""
        if self.kind == "time":
            # The small offset keeps k tau / period from rounding down at exact multiples.
            j = min(int(np.floor(t / self.period + 1e-9)), self.n - 1)
            return np.full(index.shape, j, dtype=np.int64)
        d = np.linalg.norm(position - self.waypoints[index], axis=1)
        return np.where((d < self.radius) & (index < self.n - 1), index + 1, index).astype(np.int64)

    def target(self, index: np.ndarray) -> np.ndarray:
        """``r_d`` ``(N, 2)`` of each episode."""
        return self.waypoints[index]
