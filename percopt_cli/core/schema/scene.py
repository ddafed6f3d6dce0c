"""The map and the camera: workspace, ring road, roads, obstacles, start, waypoints.

The obstacle checks use :mod:`percopt_cli.core.geometry`, the batched geometry the
simulator's free space uses too.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, Union

import numpy as np
from pydantic import Field, field_validator, model_validator

from percopt_cli.core.geometry import is_convex as _is_convex
from percopt_cli.core.geometry import obstacle_clearance
from percopt_cli.core.geometry import polygon_area as _polygon_area
from percopt_cli.core.schema.base import Section, Vec2


class Workspace(Section):
    """Axis-aligned rectangle of the world, in metres."""

    a: Vec2 = Field((-1.0, 1.0), description="Range of the first world coordinate a (east), metres: [min, max].")
    b: Vec2 = Field((-1.0, 1.0), description="Range of the second world coordinate b (north), metres: [min, max].")

    @model_validator(mode="after")
    def _ordered(self) -> "Workspace":
        for name in ("a", "b"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
                raise ValueError(f"{name} must be [min, max] with min < max (got [{lo}, {hi}])")
        return self

    def contains(self, p: Vec2) -> bool:
        return self.a[0] <= p[0] <= self.a[1] and self.b[0] <= p[1] <= self.b[1]


class Roundabout(Section):
    """The ring road: an annulus around a central island (the island itself is an obstacle)."""

    center: Vec2 = Field((0.32, -0.11), description="Centre of the roundabout, metres.")
    island_radius: float = Field(0.25, gt=0, description="Radius of the central island (grass), metres.")
    outer_radius: float = Field(0.5, gt=0, description="Outer radius of the ring road, metres.")
    lane_mark: bool = Field(True, description="Draw a dashed lane mark in the middle of the ring.")

    @model_validator(mode="after")
    def _radii(self) -> "Roundabout":
        if self.outer_radius <= self.island_radius:
            raise ValueError(
                f"outer_radius must be > island_radius (got {self.outer_radius} <= {self.island_radius})"
            )
        return self


class Road(Section):
    """A straight or polyline road segment of constant width."""

    name: str = Field("road", description="Label of the road (documentation only).")
    points: list[Vec2] = Field(..., min_length=2, description="Polyline of the road's centre line, metres.")
    width: float = Field(0.16, gt=0, description="Full width of the road, metres.")


def _default_roads() -> list[Road]:
    return [
        Road(name="west", points=[(-1.05, -0.14), (-0.05, -0.14)], width=0.16),
        Road(name="east", points=[(0.70, -0.22), (1.05, -0.26)], width=0.16),
        Road(name="north", points=[(0.32, 0.30), (0.32, 1.05)], width=0.16),
        Road(name="south", points=[(0.32, -0.52), (0.32, -1.05)], width=0.16),
    ]


class MovingMixin(Section):
    velocity: Vec2 = Field((0.0, 0.0), description="Constant velocity of the obstacle, metres/second.")
    name: str = Field("", description="Label (documentation and logs).")


class DiscObstacle(MovingMixin):
    """A keep-out disc (the island, a parked object)."""

    kind: Literal["disc"] = "disc"
    center: Vec2 = Field(..., description="Centre at t = 0, metres.")
    radius: float = Field(..., gt=0, description="Radius, metres.")


class _ConvexVertices(MovingMixin):
    """The check both polygon kinds share: their ``vertices`` form a convex polygon."""

    @field_validator("vertices", check_fields=False)
    @classmethod
    def _convex(cls, v: list[Vec2]) -> list[Vec2]:
        if _polygon_area(v) == 0.0 or not _is_convex(v):
            raise ValueError("vertices must form a convex polygon with non-zero area and no repeated vertex")
        return v


class PolygonObstacle(_ConvexVertices):
    """A keep-out convex polygon (vertices in counter-clockwise or clockwise order)."""

    kind: Literal["polygon"] = "polygon"
    vertices: list[Vec2] = Field(..., min_length=3, description="Vertices at t = 0, metres; convex.")


class EnclosureObstacle(_ConvexVertices):
    """A keep-in convex polygon (a curb): the vehicle must stay inside it."""

    kind: Literal["enclosure"] = "enclosure"
    vertices: list[Vec2] = Field(..., min_length=3, description="Vertices at t = 0, metres; convex.")


Obstacle = Annotated[Union[DiscObstacle, PolygonObstacle, EnclosureObstacle], Field(discriminator="kind")]


def signed_distance_to_obstacle(obs: DiscObstacle | PolygonObstacle | EnclosureObstacle, p: Vec2) -> float:
    """Signed distance from ``p`` to the obstacle's free side (negative: inside the keep-out)."""
    return float(obstacle_clearance([obs], np.asarray([p], dtype=np.float64))[0, 0])


def _default_obstacles() -> list[Any]:
    return [
        DiscObstacle(name="island", center=(0.32, -0.11), radius=0.25),
        DiscObstacle(name="parked", center=(-0.33, 0.0), radius=0.05),
        EnclosureObstacle(name="workspace", vertices=[(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]),
    ]


class SceneConfig(Section):
    """Map geometry: workspace, roads, obstacles, start and waypoints (world frame, metres)."""

    workspace: Workspace = Field(default_factory=Workspace, description="The world rectangle, metres.")
    roundabout: Roundabout | None = Field(default_factory=Roundabout, description="The ring road; null for none.")
    roads: list[Road] = Field(default_factory=_default_roads, description="Approach roads (drivable).")
    obstacles: list[Obstacle] = Field(
        default_factory=_default_obstacles,
        description="Convex obstacles: keep-out discs and polygons, keep-in enclosures; optionally moving.",
    )
    start: tuple[float, float, float] = Field(
        (-0.87, -0.14, 0.0), description="Initial state (a, b, theta): metres, metres, radians."
    )
    waypoints: list[Vec2] = Field(
        default_factory=lambda: [(-0.55, -0.14), (-0.15, -0.16), (0.05, -0.32), (0.30, -0.45), (0.81, -0.26)],
        min_length=1,
        description="Waypoints r_d visited in order, metres.",
    )

    @model_validator(mode="after")
    def _geometry(self) -> "SceneConfig":
        problems: list[str] = []
        ws = self.workspace
        points = [("start", (self.start[0], self.start[1]))] + [
            (f"waypoints[{i}]", tuple(w)) for i, w in enumerate(self.waypoints)
        ]
        finite = [p for _, p in points if all(math.isfinite(c) for c in p)]
        clearance = iter(obstacle_clearance(self.obstacles, np.asarray(finite, dtype=np.float64).reshape(-1, 2)))
        for name, p in points:
            if not all(math.isfinite(c) for c in p):
                problems.append(f"{name}: must be finite (got {list(p)})")
                continue
            if not ws.contains(p):
                problems.append(
                    f"{name}: {list(p)} is outside the workspace a in {list(ws.a)}, b in {list(ws.b)}"
                )
            for j, (obs, d) in enumerate(zip(self.obstacles, next(clearance))):
                if d < 0:
                    label = f" ({obs.name})" if obs.name else ""
                    problems.append(f"{name}: {list(p)} lies inside obstacles[{j}]{label}")
        if problems:
            raise ValueError("; ".join(problems))
        return self


# --------------------------------------------------------------------------- camera / render


class CameraConfig(Section):
    """A top-down orthographic camera. Pixel (col u, row v); row 0 is the top (largest b)."""

    size: int = Field(64, ge=16, le=512, description="Image width and height, pixels (square images).")
    center: Vec2 = Field((0.0, 0.0), description="World point at the image centre, metres.")
    extent: float = Field(2.0, gt=0, description="World width (and height) seen by the image, metres.")
