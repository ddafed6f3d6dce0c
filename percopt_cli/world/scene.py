"""Map geometry: roads, obstacles and their free-space half-planes, batched on the leading axis.

World frame: metres, ``a`` east, ``b`` north. Every function takes points as ``(N, 2)``
arrays and returns arrays with ``N`` leading.

Obstacles are convex. For each obstacle and point ``p`` the geometry gives the nearest
boundary point ``q0`` and a unit vector ``a`` such that the half-plane
``{r : a^T r <= a^T q0}`` is the obstacle's free side tangent at ``q0``: for a keep-out
shape seen from outside, ``a = (q0 - p)/|q0 - p|`` points from the position to the
obstacle (the paper's ``a_i = r_obs_i - r_k`` for a disc); for a keep-in enclosure seen
from inside, ``a`` points from the position to the nearest wall. The signed clearance
``s = a^T q0 - a^T p`` is positive on the free side and negative inside a keep-out
shape (or outside an enclosure).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from percopt_cli.core.config import DiscObstacle, EnclosureObstacle, PolygonObstacle, SceneConfig
from percopt_cli.world.camera import Camera

# --------------------------------------------------------------------------- helpers


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def _polygon_ccw(vertices: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    return v if area > 0 else v[::-1].copy()


def _polygon_nearest(p: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest boundary point, its distance and inside flag of points to a convex CCW polygon."""
    a = vertices
    b = np.roll(vertices, -1, axis=0)
    d, q = _segment_distance(p, a, b)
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


# --------------------------------------------------------------------------- scene


@dataclass(frozen=True)
class Scene:
    """The map: drivable region, obstacles, start and waypoints, from a SceneConfig."""

    config: SceneConfig
    road_a: np.ndarray = field(repr=False)  # (R, 2) segment starts
    road_b: np.ndarray = field(repr=False)  # (R, 2) segment ends
    road_halfwidth: np.ndarray = field(repr=False)  # (R,)

    @classmethod
    def from_config(cls, cfg: SceneConfig) -> "Scene":
        sa, sb, hw = [], [], []
        for road in cfg.roads:
            pts = np.asarray(road.points, dtype=np.float64)
            sa.append(pts[:-1])
            sb.append(pts[1:])
            hw.append(np.full(len(pts) - 1, road.width / 2))
        if sa:
            road_a, road_b, halfw = np.concatenate(sa), np.concatenate(sb), np.concatenate(hw)
        else:
            road_a = road_b = np.zeros((0, 2))
            halfw = np.zeros(0)
        return cls(config=cfg, road_a=road_a, road_b=road_b, road_halfwidth=halfw)

    # ----------------------------------------------------------------- road

    @property
    def waypoints(self) -> np.ndarray:
        return np.asarray(self.config.waypoints, dtype=np.float64)

    @property
    def start(self) -> np.ndarray:
        return np.asarray(self.config.start, dtype=np.float64)

    @property
    def n_obstacles(self) -> int:
        return len(self.config.obstacles)

    def road_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance ``(N,)`` from each point to the drivable region (0 on the road)."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        dist = np.full(p.shape[0], np.inf)
        if self.road_a.shape[0]:
            d, _ = _segment_distance(p, self.road_a, self.road_b)
            dist = np.minimum(dist, np.min(np.maximum(d - self.road_halfwidth[None], 0.0), axis=1))
        ring = self.config.roundabout
        if ring is not None:
            r = np.linalg.norm(p - np.asarray(ring.center), axis=1)
            dist = np.minimum(dist, np.maximum(np.maximum(ring.island_radius - r, r - ring.outer_radius), 0.0))
        return dist

    def drivable(self, points: np.ndarray) -> np.ndarray:
        """Boolean ``(N,)``: the point lies on the road or the ring."""
        return self.road_distance(points) <= 0.0

    def in_workspace(self, points: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        ws = self.config.workspace
        return (p[:, 0] >= ws.a[0]) & (p[:, 0] <= ws.a[1]) & (p[:, 1] >= ws.b[0]) & (p[:, 1] <= ws.b[1])

    def road_coverage(self, camera: Camera, supersample: int = 4) -> np.ndarray:
        """Fraction ``(H, W)`` of each pixel that is drivable (supersampled)."""
        s = supersample
        offs = (np.arange(s) + 0.5) / s - 0.5
        idx = np.arange(camera.size, dtype=np.float64)
        uu = (idx[:, None] + offs[None, :]).ravel()
        U, V = np.meshgrid(uu, uu)
        w = camera.pixel_to_world(np.stack([U.ravel(), V.ravel()], axis=-1))
        m = self.drivable(w).reshape(camera.size, s, camera.size, s)
        return m.mean(axis=(1, 3))

    # ----------------------------------------------------------------- obstacles

    def obstacle_geometry(self, points: np.ndarray, t: float | np.ndarray = 0.0) -> ObstacleGeometry:
        """Nearest boundary points, tangent normals and clearances of every obstacle.

        Parameters
        ----------
        points : (N, 2) positions.
        t : time, seconds (scalar or (N,)): moving obstacles are displaced by ``velocity * t``.
        """
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        n = p.shape[0]
        t = np.broadcast_to(np.asarray(t, dtype=np.float64), (n,))
        m = len(self.config.obstacles)
        q0 = np.zeros((n, m, 2))
        a = np.zeros((n, m, 2))
        clear = np.zeros((n, m))
        for i, obs in enumerate(self.config.obstacles):
            shift = t[:, None] * np.asarray(obs.velocity, dtype=np.float64)[None]
            local = p - shift  # obstacle frame at t = 0
            if isinstance(obs, DiscObstacle):
                c = np.asarray(obs.center, dtype=np.float64)
                rel = local - c
                r = np.linalg.norm(rel, axis=1)
                safe = np.where(r > 0, r, 1.0)
                direction = np.where(r[:, None] > 0, rel / safe[:, None], np.array([1.0, 0.0]))
                q = c + obs.radius * direction
                outside = r >= obs.radius
                normal_out = direction
                dist = np.abs(r - obs.radius)
                free = outside
            else:
                verts = _polygon_ccw(np.asarray(obs.vertices, dtype=np.float64))
                q, dist, (inside, edge_normal) = _polygon_nearest(local, verts)
                outside = ~inside
                rel = local - q
                rn = np.linalg.norm(rel, axis=1)
                # Outward normal of the polygon at q: towards p when outside, away from p when inside.
                normal_out = np.where(
                    (rn > 1e-12)[:, None],
                    np.where(outside[:, None], 1.0, -1.0) * rel / np.where(rn > 1e-12, rn, 1.0)[:, None],
                    edge_normal,
                )
                free = outside if isinstance(obs, PolygonObstacle) else inside
            if isinstance(obs, EnclosureObstacle):
                ai = normal_out  # the free side is inside: constraint normal points outwards
                s = np.where(free, dist, -dist)
            else:
                ai = -normal_out  # the free side is outside: normal points into the obstacle
                s = np.where(free, dist, -dist)
            q0[:, i] = q + shift
            a[:, i] = ai
            clear[:, i] = s
        return ObstacleGeometry(q0=q0, a=a, clearance=clear)

    def obstacle_clearance(self, points: np.ndarray, t: float | np.ndarray = 0.0) -> np.ndarray:
        """Signed clearance ``(N, n_obs)`` of each point from each obstacle (negative: inside)."""
        return self.obstacle_geometry(points, t).clearance

    def obstacle_arrays(self, t: float = 0.0) -> list[dict]:
        """Obstacle shapes at time ``t`` as plain arrays (for drawing and logging)."""
        out = []
        for obs in self.config.obstacles:
            shift = t * np.asarray(obs.velocity, dtype=np.float64)
            if isinstance(obs, DiscObstacle):
                out.append({"kind": "disc", "name": obs.name, "center": np.asarray(obs.center) + shift,
                            "radius": obs.radius})
            else:
                out.append({"kind": obs.kind, "name": obs.name,
                            "vertices": np.asarray(obs.vertices, dtype=np.float64) + shift})
        return out


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    th = np.asarray(theta, dtype=np.float64)
    out = np.pi - np.mod(np.pi - th, 2 * np.pi)
    return out
