"""Map geometry: roads, obstacles and their free-space half-planes, batched on the leading axis.

World frame: metres, ``a`` east, ``b`` north. Every function takes points as ``(N, 2)``
arrays and returns arrays with ``N`` leading. The obstacle geometry (nearest boundary
point, tangent half-plane, signed clearance) is :mod:`percopt_cli.core.geometry`'s, the
same code the config's validators use.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from percopt_cli.core.config import DiscObstacle, SceneConfig
from percopt_cli.core.geometry import ObstacleGeometry, obstacle_geometry, segment_distance
from percopt_cli.world.camera import Camera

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
            d, _ = segment_distance(p, self.road_a, self.road_b)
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
        """Nearest boundary points, tangent normals and clearances of every obstacle
        (:func:`percopt_cli.core.geometry.obstacle_geometry`; ``t`` moves moving obstacles)."""
        return obstacle_geometry(self.config.obstacles, points, t)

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
