"""Convex obstacle geometry, batched on the leading axis: the one implementation.

World frame: metres, ``a`` east, ``b`` north. Points are ``(N, 2)`` arrays; results have
``N`` leading. The config's validators (is the start inside an obstacle?) and the
simulator's free space (:meth:`percopt_cli.world.scene.Scene.obstacle_geometry`) both call
:func:`obstacle_geometry`, so the check and the loop cannot disagree.

Obstacles are convex. For each obstacle and point ``p`` the geometry gives the nearest
boundary point ``q0`` and a unit vector ``a`` such that the half-plane
``{r : a^T r <= a^T q0}`` is the obstacle's free side tangent at ``q0``: for a keep-out
shape seen from outside, ``a = (q0 - p)/|q0 - p|`` points from the position to the
obstacle (the paper's ``a_i = r_obs_i - r_k`` for a disc); for a keep-in enclosure seen
from inside, ``a`` points from the position to the nearest wall. The signed clearance
``s = a^T q0 - a^T p`` is positive on the free side and negative inside a keep-out
shape (or outside an enclosure).

An obstacle is anything with the config's fields: ``kind`` (``disc``, ``polygon``,
``enclosure``), ``velocity``, and ``center``/``radius`` or ``vertices``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from points ``(N, 2)`` to segments ``(E, 2)-(E, 2)`` and nearest points.

    Returns ``d (N, E)`` and ``q (N, E, 2)``.
    """
    e = b - a  # (E, 2)
    ee = np.maximum(np.einsum("ej,ej->e", e, e), 1e-300)
    rel = p[:, None, :] - a[None, :, :]  # (N, E, 2)
    t = np.clip(np.einsum("nej,ej->ne", rel, e) / ee, 0.0, 1.0)
    q = a[None] + t[..., None] * e[None]
    d = np.linalg.norm(p[:, None, :] - q, axis=-1)
    return d, q


def polygon_ccw(vertices: np.ndarray) -> np.ndarray:
    """The vertices in counter-clockwise order."""
    v = np.asarray(vertices, dtype=np.float64)
    area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    return v if area > 0 else v[::-1].copy()


def polygon_nearest(p: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Nearest boundary point, its distance, and (inside flag, nearest edge's outward normal)
    of points to a convex CCW polygon; a point on the boundary counts as inside."""
    a = vertices
    b = np.roll(vertices, -1, axis=0)
    d, q = segment_distance(p, a, b)
    j = np.argmin(d, axis=1)
    n = np.arange(p.shape[0])
    e = b - a
    rel = p[:, None, :] - a[None]
    cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
    inside = np.all(cross >= 0, axis=1)
    # The outward normal of the nearest edge resolves points exactly on the boundary.
    normal = np.stack([e[:, 1], -e[:, 0]], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return q[n, j], d[n, j], (inside, normal[j])


def polygon_area(v: Sequence[Sequence[float]]) -> float:
    """Signed area of a vertex list (positive: counter-clockwise), summed in list order so
    that a degenerate polygon gives exactly 0."""
    s = 0.0
    for i in range(len(v)):
        x0, y0 = v[i]
        x1, y1 = v[(i + 1) % len(v)]
        s += x0 * y1 - x1 * y0
    return 0.5 * s


def is_convex(v: Sequence[Sequence[float]]) -> bool:
    """Convex, with every edge of non-zero length (a repeated vertex would make an edge of
    length 0, on which distances divide by zero)."""
    v = [tuple(p) for p in v]
    if any(v[i] == v[(i + 1) % len(v)] for i in range(len(v))):
        return False
    sign = 0
    n = len(v)
    for i in range(n):
        x0, y0 = v[i]
        x1, y1 = v[(i + 1) % n]
        x2, y2 = v[(i + 2) % n]
        cross = (x1 - x0) * (y2 - y1) - (y1 - y0) * (x2 - x1)
        if cross != 0:
            s = 1 if cross > 0 else -1
            if sign and s != sign:
                return False
            sign = s
    return sign != 0


@dataclass(frozen=True)
class ObstacleGeometry:
    """Per-point geometry of every obstacle: ``(N, n_obs, ...)`` arrays.

    ``q0``: nearest boundary point; ``a``: unit normal of the tangent half-plane
    (``{r : a^T r <= a^T q0}`` is the free side); ``clearance``: signed distance of the
    point to the obstacle's free side boundary (positive: free).
    """

    q0: np.ndarray
    a: np.ndarray
    clearance: np.ndarray

    def halfplanes(self, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """``(a (N, n_obs, 2), b (N, n_obs))`` of the free space inflated by ``margin``.

        ``F = {r : a_i^T r <= b_i}`` with ``b_i = a_i^T q0_i - margin``.
        """
        b = np.einsum("noj,noj->no", self.a, self.q0) - margin
        return self.a, b


def _one(obs: Any, local: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest boundary point, constraint normal and signed clearance of one obstacle at t = 0."""
    if obs.kind == "disc":
        c = np.asarray(obs.center, dtype=np.float64)
        rel = local - c
        r = np.linalg.norm(rel, axis=1)
        safe = np.where(r > 0, r, 1.0)
        direction = np.where(r[:, None] > 0, rel / safe[:, None], np.array([1.0, 0.0]))
        q = c + obs.radius * direction
        normal_out = direction
        dist = np.abs(r - obs.radius)
        free = r >= obs.radius
    else:
        verts = polygon_ccw(np.asarray(obs.vertices, dtype=np.float64))
        q, dist, (inside, edge_normal) = polygon_nearest(local, verts)
        outside = ~inside
        rel = local - q
        rn = np.linalg.norm(rel, axis=1)
        # Outward normal of the polygon at q: towards p when outside, away from p when inside.
        normal_out = np.where(
            (rn > 1e-12)[:, None],
            np.where(outside[:, None], 1.0, -1.0) * rel / np.where(rn > 1e-12, rn, 1.0)[:, None],
            edge_normal,
        )
        free = inside if obs.kind == "enclosure" else outside
    # keep-in: the constraint normal points outwards; keep-out: into the obstacle
    a = normal_out if obs.kind == "enclosure" else -normal_out
    return q, a, np.where(free, dist, -dist)


def obstacle_geometry(obstacles: Sequence[Any], points: np.ndarray, t: float | np.ndarray = 0.0) -> ObstacleGeometry:
    """Nearest boundary points, tangent normals and clearances of every obstacle.

    Parameters
    ----------
    obstacles : the config's obstacles (``scene.obstacles``).
    points : (N, 2) positions.
    t : time, seconds (scalar or (N,)): moving obstacles are displaced by ``velocity * t``.
    """
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    n = p.shape[0]
    t = np.broadcast_to(np.asarray(t, dtype=np.float64), (n,))
    m = len(obstacles)
    q0 = np.zeros((n, m, 2))
    a = np.zeros((n, m, 2))
    clear = np.zeros((n, m))
    for i, obs in enumerate(obstacles):
        shift = t[:, None] * np.asarray(obs.velocity, dtype=np.float64)[None]
        q, a[:, i], clear[:, i] = _one(obs, p - shift)  # in the obstacle's frame at t = 0
        q0[:, i] = q + shift
    return ObstacleGeometry(q0=q0, a=a, clearance=clear)


def obstacle_clearance(obstacles: Sequence[Any], points: np.ndarray, t: float | np.ndarray = 0.0) -> np.ndarray:
    """Signed clearance ``(N, n_obs)`` of each point from each obstacle (negative: inside)."""
    return obstacle_geometry(obstacles, points, t).clearance
