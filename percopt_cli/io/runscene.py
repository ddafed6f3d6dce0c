"""What a run looks like in Foxglove's 3D panel: the ``foxglove.SceneUpdate`` entities of run.mcap.

* ``road``, ``obstacles``, ``waypoints`` in ``map`` (once; obstacles again each sample when they move);
* ``[oracle/]episode_E/vehicle/body``: a cube of the vehicle's size with an arrow along its
  heading (a plant with a heading: the unicycle's theta), frame-locked to the vehicle's
  frame, so it moves and turns with ``/tf`` (written once);
* ``[oracle/]episode_E/estimate``: the estimate ``x_hat_k`` as what it is, a position
  with no heading (a sphere in ``map``);
* ``[oracle/]episode_E/vehicle/halfplanes``: the boundary lines of ``F_k``;
* ``[oracle/]episode_E/markers``: the optimum's position ``r*_k`` (a flat disc, the loop's
  colour) and the input ``u_k`` where it is a position (two inputs: a white diamond), in ``map``.
"""

from __future__ import annotations

import math

import numpy as np
from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

from percopt_cli.core.config import SceneConfig
from percopt_cli.io.runformat import frame, stamp
from percopt_cli.world.scene import Scene

__all__ = ["static_scene", "obstacle_entity", "halfplane_entity", "vehicle_bodies", "estimate_entity", "markers_entity",
           "quat", "f0"]

WHITE = Color(r=1.0, g=1.0, b=1.0, a=1.0)
ROAD = Color(r=0.45, g=0.45, b=0.45, a=1.0)
OBSTACLE = Color(r=0.2, g=0.55, b=0.2, a=0.8)
WAYPOINT = Color(r=0.9, g=0.1, b=0.1, a=1.0)
#: Per loop: with perception blue, the perfect-state twin yellow (as in the figures).
LOOP_COLOR = {"perception": Color(r=0.12, g=0.37, b=0.84, a=0.9), "oracle": Color(r=0.95, g=0.76, b=0.0, a=0.9)}
ESTIMATE = {"perception": Color(r=1.0, g=0.25, b=0.25, a=1.0), "oracle": Color(r=1.0, g=0.9, b=0.5, a=1.0)}


def f0(v: float) -> float:
    """``v``, or 0 where it is not finite (Foxglove draws nothing at NaN)."""
    v = float(v)
    return v if math.isfinite(v) else 0.0


def p3(a: float, b: float, z: float = 0.0) -> Point3:
    return Point3(x=float(a), y=float(b), z=z)


def quat(theta: float) -> Quaternion:
    """Rotation by ``theta`` about the world z axis (the map is the a-b plane)."""
    if not math.isfinite(theta):
        theta = 0.0
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _at(a: float, b: float, z: float) -> Pose:
    return Pose(position=Vector3(x=float(a), y=float(b), z=z), orientation=quat(0.0))


def obstacle_entity(scene: Scene, t: float, ns: int) -> SceneEntity:
    """Discs as flat cylinders, polygons and enclosures as outlines, at time ``t``."""
    cyl, lines = [], []
    for obs in scene.obstacle_arrays(t):
        if obs["kind"] == "disc":
            c, r = obs["center"], float(obs["radius"])
            cyl.append(CylinderPrimitive(pose=_at(c[0], c[1], 0.0), size=Vector3(x=2 * r, y=2 * r, z=0.01),
                                         bottom_scale=1.0, top_scale=1.0, color=OBSTACLE))
        else:
            v = obs["vertices"]
            pts = [p3(p[0], p[1], 0.01) for p in v] + [p3(v[0][0], v[0][1], 0.01)]
            lines.append(LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=0.01, scale_invariant=False,
                                       points=pts, color=OBSTACLE, pose=Pose(orientation=quat(0.0))))
    return SceneEntity(timestamp=stamp(ns), frame_id="map", id="obstacles", cylinders=cyl, lines=lines)


def static_scene(cfg: SceneConfig, scene: Scene, ns: int) -> SceneUpdate:
    """Roads (lines of their width), the ring, obstacles, and the waypoints ``r_d,i`` with labels."""
    ident = Pose(orientation=quat(0.0))
    roads = [
        LinePrimitive(type=LinePrimitive.LINE_STRIP, thickness=float(road.width), scale_invariant=False,
                      points=[p3(p[0], p[1], -0.01) for p in road.points], color=ROAD, pose=ident)
        for road in cfg.roads
    ]
    if cfg.roundabout is not None:
        ring = cfg.roundabout
        mid = 0.5 * (ring.island_radius + ring.outer_radius)
        ang = np.linspace(0.0, 2 * np.pi, 97)
        roads.append(LinePrimitive(
            type=LinePrimitive.LINE_STRIP, thickness=float(ring.outer_radius - ring.island_radius),
            scale_invariant=False, color=ROAD, pose=ident,
            points=[p3(ring.center[0] + mid * math.cos(a), ring.center[1] + mid * math.sin(a), -0.01) for a in ang]))
    spheres = [SpherePrimitive(pose=_at(w[0], w[1], 0.02), size=Vector3(x=0.04, y=0.04, z=0.04), color=WAYPOINT)
               for w in cfg.waypoints]
    texts = [TextPrimitive(pose=_at(w[0], w[1] + 0.04, 0.05), billboard=True, font_size=14.0,
                           scale_invariant=True, color=WHITE, text=f"r_d,{i}") for i, w in enumerate(cfg.waypoints)]
    return SceneUpdate(entities=[
        SceneEntity(timestamp=stamp(ns), frame_id="map", id="road", lines=roads),
        obstacle_entity(scene, 0.0, ns),
        SceneEntity(timestamp=stamp(ns), frame_id="map", id="waypoints", spheres=spheres, texts=texts),
    ])


def vehicle_bodies(labels: dict[str, int], size: float, ns: int, heading: bool = True) -> SceneUpdate:
    """A cube of side ``size`` per logged episode, frame-locked to ``[oracle/]episode_E/vehicle``,
    with (``heading``) a white arrow on its top along the frame's x axis: the vehicle's heading.

    ``labels`` maps each loop to its number of logged episodes. Written once: a
    frame-locked entity follows its frame's transforms in ``/tf``.
    """
    entities = []
    for label, count in labels.items():
        for e in range(count):
            cube = CubePrimitive(pose=_at(0.0, 0.0, size / 2), size=Vector3(x=size, y=size, z=size),
                                 color=LOOP_COLOR[label])
            arrows = [ArrowPrimitive(pose=_at(-0.4 * size, 0.0, 1.05 * size), shaft_length=0.6 * size,
                                     shaft_diameter=0.12 * size, head_length=0.3 * size, head_diameter=0.3 * size,
                                     color=WHITE)] if heading else []
            entities.append(SceneEntity(timestamp=stamp(ns), frame_id=frame(label, e), id=f"{frame(label, e)}/body",
                                        frame_locked=True, cubes=[cube], arrows=arrows))
    return SceneUpdate(entities=entities)


def markers_entity(label: str, e: int, r_star: np.ndarray, u: np.ndarray | None, size: float, ns: int) -> SceneEntity:
    """``r*_k`` as a flat disc of the loop's colour and ``u_k`` (a 2-D input: the commanded position) as a
    white diamond: one primitive each (no point lists: cheap to build for every sample)."""
    discs, cubes = [], []
    if math.isfinite(float(r_star[0])) and math.isfinite(float(r_star[1])):
        c = LOOP_COLOR[label]
        discs = [CylinderPrimitive(pose=_at(float(r_star[0]), float(r_star[1]), 0.012),
                                   size=Vector3(x=0.8 * size, y=0.8 * size, z=0.004), bottom_scale=1.0, top_scale=1.0,
                                   color=Color(r=c.r, g=c.g, b=c.b, a=0.5))]
    if u is not None and len(u) == 2 and math.isfinite(float(u[0])) and math.isfinite(float(u[1])):
        d = 0.35 * size
        cubes = [CubePrimitive(pose=Pose(position=Vector3(x=float(u[0]), y=float(u[1]), z=0.016), orientation=_DIAMOND),
                               size=Vector3(x=d, y=d, z=0.004), color=WHITE)]
    return SceneEntity(timestamp=stamp(ns), frame_id="map", id=f"{frame(label, e)[:-len('/vehicle')]}/markers",
                       cylinders=discs, cubes=cubes)


_DIAMOND = Quaternion(x=0.0, y=0.0, z=math.sin(math.pi / 8), w=math.cos(math.pi / 8))  # a square turned 45 degrees


def estimate_entity(label: str, e: int, x_hat: np.ndarray, size: float, ns: int) -> SceneEntity:
    """The estimate ``x_hat_k`` of one episode: a sphere of diameter ``size / 2`` in ``map``, no heading."""
    d = size / 2
    sphere = SpherePrimitive(pose=Pose(position=Vector3(x=f0(x_hat[0]), y=f0(x_hat[1]), z=size), orientation=_IDENT.orientation),
                             size=Vector3(x=d, y=d, z=d), color=ESTIMATE[label])
    return SceneEntity(timestamp=stamp(ns), frame_id="map", id=f"{frame(label, e)[:-len('/vehicle')]}/estimate",
                       spheres=[sphere])


_IDENT = Pose(orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def halfplane_entity(label: str, e: int, pos: np.ndarray, hp: np.ndarray, ns: int) -> SceneEntity:
    """Boundary segments ``a^T r = b`` of the half-planes, 0.6 m long, centred at the
    foot of the perpendicular from the position used to build them."""
    pts = []
    pa, pb = float(pos[0]), float(pos[1])
    if math.isfinite(pa) and math.isfinite(pb):
        for a1, a2, b in np.asarray(hp, dtype=np.float64).reshape(-1, 3).tolist():  # a few rows: plain floats
            nrm = math.hypot(a1, a2)
            if not (math.isfinite(nrm) and nrm > 0 and math.isfinite(b)):
                continue
            n1, n2 = a1 / nrm, a2 / nrm
            off = b / nrm - (n1 * pa + n2 * pb)
            fa, fb = pa + off * n1, pb + off * n2
            pts += [Point3(x=fa - 0.3 * n2, y=fb + 0.3 * n1, z=0.005), Point3(x=fa + 0.3 * n2, y=fb - 0.3 * n1, z=0.005)]
    line = LinePrimitive(type=LinePrimitive.LINE_LIST, thickness=0.006, scale_invariant=False, points=pts,
                         color=LOOP_COLOR[label], pose=_IDENT)
    return SceneEntity(timestamp=stamp(ns), frame_id="map", id=f"{frame(label, e)}/halfplanes", lines=[line])
