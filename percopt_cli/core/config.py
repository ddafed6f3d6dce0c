"""The experiment file: pydantic v2 models, loading, overrides and error reporting.

One YAML file describes an experiment; every subcommand reads the sections it needs.
All models forbid unknown keys. :func:`load_config` reads a file, applies ``--set``
overrides and returns an :class:`ExperimentConfig`, or raises :class:`ConfigError` with
one line per problem, ``FILE:LINE: yaml.path: message`` (the line where known).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from percopt_cli.core import numerics
from percopt_cli.core.errors import ConfigError

Vec2 = tuple[float, float]
Channel = Annotated[int, Field(ge=0, le=255)]  # a colour channel of an 8-bit image

__all__ = [
    "ExperimentConfig",
    "load_config",
    "parse_overrides",
    "config_to_yaml",
    "config_hash",
    "format_validation_error",
]


class Section(BaseModel):
    """Base of every config section: unknown keys are errors, values validated on assignment.

    Every float field, in tuples and lists too, rejects NaN and +-inf (``allow_inf_nan``):
    one rule for the whole file, so a new field cannot forget it. A field that accepts
    them would say so with ``Annotated[float, pydantic.AllowInfNan(True)]`` (none does);
    tests/test_config_numbers.py walks the schema and proves every float field is covered.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False, allow_inf_nan=False)


# --------------------------------------------------------------------------- scene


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


class PolygonObstacle(MovingMixin):
    """A keep-out convex polygon (vertices in counter-clockwise or clockwise order)."""

    kind: Literal["polygon"] = "polygon"
    vertices: list[Vec2] = Field(..., min_length=3, description="Vertices at t = 0, metres; convex.")

    @field_validator("vertices")
    @classmethod
    def _convex(cls, v: list[Vec2]) -> list[Vec2]:
        if _polygon_area(v) == 0.0 or not _is_convex(v):
            raise ValueError("vertices must form a convex polygon with non-zero area and no repeated vertex")
        return v


class EnclosureObstacle(MovingMixin):
    """A keep-in convex polygon (a curb): the vehicle must stay inside it."""

    kind: Literal["enclosure"] = "enclosure"
    vertices: list[Vec2] = Field(..., min_length=3, description="Vertices at t = 0, metres; convex.")

    @field_validator("vertices")
    @classmethod
    def _convex(cls, v: list[Vec2]) -> list[Vec2]:
        if _polygon_area(v) == 0.0 or not _is_convex(v):
            raise ValueError("vertices must form a convex polygon with non-zero area and no repeated vertex")
        return v


Obstacle = Annotated[Union[DiscObstacle, PolygonObstacle, EnclosureObstacle], Field(discriminator="kind")]


def _polygon_area(v: list[Vec2]) -> float:
    s = 0.0
    for i in range(len(v)):
        x0, y0 = v[i]
        x1, y1 = v[(i + 1) % len(v)]
        s += x0 * y1 - x1 * y0
    return 0.5 * s


def _is_convex(v: list[Vec2]) -> bool:
    """Convex, with every edge of non-zero length (a repeated vertex would make an edge of
    length 0, on which distances divide by zero)."""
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


def signed_distance_to_obstacle(obs: DiscObstacle | PolygonObstacle | EnclosureObstacle, p: Vec2) -> float:
    """Signed distance from ``p`` to the obstacle's free side (negative: inside the keep-out).

    A scalar helper used only to validate configuration values; the batched geometry
    the simulator uses lives in :mod:`percopt_cli.world.scene`.
    """
    if isinstance(obs, DiscObstacle):
        return math.hypot(p[0] - obs.center[0], p[1] - obs.center[1]) - obs.radius
    inside, dist = _polygon_inside_distance(obs.vertices, p)
    if isinstance(obs, PolygonObstacle):
        return -dist if inside else dist
    return dist if inside else -dist


def _polygon_inside_distance(v: list[Vec2], p: Vec2) -> tuple[bool, float]:
    n = len(v)
    best = math.inf
    orient = 1.0 if _polygon_area(v) > 0 else -1.0
    inside = True
    for i in range(n):
        ax, ay = v[i]
        bx, by = v[(i + 1) % n]
        ex, ey = bx - ax, by - ay
        t = ((p[0] - ax) * ex + (p[1] - ay) * ey) / (ex * ex + ey * ey)
        t = min(1.0, max(0.0, t))
        best = min(best, math.hypot(p[0] - ax - t * ex, p[1] - ay - t * ey))
        if orient * (ex * (p[1] - ay) - ey * (p[0] - ax)) < 0:
            inside = False
    return inside, best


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
        for name, p in points:
            if not all(math.isfinite(c) for c in p):
                problems.append(f"{name}: must be finite (got {list(p)})")
                continue
            if not ws.contains(p):
                problems.append(
                    f"{name}: {list(p)} is outside the workspace a in {list(ws.a)}, b in {list(ws.b)}"
                )
            for j, obs in enumerate(self.obstacles):
                if signed_distance_to_obstacle(obs, p) < 0:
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


class RandomizeConfig(Section):
    """Seeded per-image randomization; each effect is switched off by setting it to 0."""

    brightness: float = Field(0.08, ge=0, le=1, description="Max brightness offset, fraction of full scale.")
    contrast: float = Field(0.08, ge=0, le=1, description="Max contrast gain deviation from 1.")
    noise: float = Field(3.0, ge=0, le=64, description="Sensor noise standard deviation, grey levels.")
    blur: float = Field(0.0, ge=0, le=3, description="Gaussian blur sigma, pixels (0: off).")
    distractors: int = Field(2, ge=0, le=32, description="Max number of non-red distractor blobs per image.")


class RenderConfig(Section):
    """How q(x) draws a state: vehicle appearance, background and randomization."""

    difficulty: Literal["paper", "realistic", "hard"] = Field(
        "realistic",
        description="Preset of image effects: 'realistic' (the default: perception that needs a network), 'hard', "
        "or 'paper' (the paper's easy images; configs/paper.yaml).",
    )
    vehicle_size: float = Field(0.1, gt=0, description="Side of the red square vehicle, metres.")
    vehicle_color: tuple[Channel, Channel, Channel] = Field((220, 30, 30), description="Vehicle colour, RGB 0-255.")
    texture_seed: int = Field(7, ge=0, description="Seed of the background texture (grass, asphalt).")
    randomize: RandomizeConfig = Field(default_factory=RandomizeConfig, description="Per-image randomization.")
    effects: dict[str, Any] = Field(
        default_factory=dict, description="Overrides of the difficulty preset's individual effects."
    )


class CellsConfig(Section):
    """The paper's road-cell classes: a grid over the camera view; cells on the road are classes."""

    nx: int = Field(20, ge=1, le=512, description="Number of grid columns across the camera extent.")
    ny: int = Field(20, ge=1, le=512, description="Number of grid rows across the camera extent.")
    min_road_fraction: float = Field(
        0.3, gt=0, le=1, description="A cell is a class when at least this fraction of it is drivable."
    )


class DatasetConfig(Section):
    """The training set X_tr = X_eq + B[r_tr]: positions near the road, headings uniform."""

    n: int = Field(94_500, ge=1, description="Number of images.")
    r_tr: float = Field(0.05, ge=0, description="Dilation radius of the drivable region, metres.")
    shard_size: int = Field(16_384, ge=1, description="Images per shard file.")
    chunk_size: int = Field(2_048, ge=1, description="Images rendered per seeded chunk (determinism unit).")
    workers: int = Field(2, ge=1, le=256, description="Worker processes for rendering.")
    cells: CellsConfig = Field(default_factory=CellsConfig, description="Road-cell class grid.")


# --------------------------------------------------------------------------- perception model


#: Named architectures: the fields each preset fills (``model.heading`` always comes from the section).
MODEL_PRESETS: dict[str, dict[str, Any]] = {
    # For tests: trains in seconds on a few hundred images.
    "tiny": {"head": "heatmap", "width": 8, "depth": [1], "stem": "patch", "stem_stride": 4},
    # The measured best per CPU minute (docs/performance-train.md): a 4x4 patch stem (small
    # channel counts at full resolution are memory-bound on a CPU) and two blocks whose
    # soft-argmax with sub-cell offsets sits on the stride-4 map.
    "default": {"head": "heatmap", "width": 32, "depth": [2], "stem": "patch", "stem_stride": 4},
    # The paper's choice at CPU scale: a ResNet-18 body (four stages of two basic blocks,
    # stride-2 stem + max pool) with the road-cell classifier.
    "paper": {"head": "cells", "width": 16, "depth": [2, 2, 2, 2], "stem": "resnet", "stem_stride": 4},
}
#: The values ``preset: custom`` starts from.
MODEL_CUSTOM_DEFAULTS: dict[str, Any] = {"head": "heatmap", "width": 16, "depth": [1, 1, 1], "stem": "conv",
                                         "stem_stride": 2}


class ModelConfig(Section):
    """The perception network p_hat: a ResNet body and a head.

    A named ``preset`` fills head, width, depth, stem and stem_stride; a field given beside
    it must agree with the preset (or the preset must be ``custom``), so the resolved
    config never shows a value that is not used.
    """

    preset: Literal["default", "paper", "tiny", "custom"] = Field(
        "default", description="Named architecture (fills head, width, depth, stem, stem_stride); 'custom': the fields below."
    )
    head: Literal["cells", "regress", "heatmap"] = Field("heatmap", description="Output head (set by the preset).")
    width: int = Field(16, ge=4, le=512, description="Channels of the first stage (set by the preset).")
    depth: list[int] = Field(default_factory=lambda: [1, 1, 1], description="Residual blocks per stage (set by the preset).")
    stem: Literal["conv", "resnet", "patch"] = Field("conv", description="Stem kind, docs/perception.md (set by the preset).")
    stem_stride: int = Field(2, ge=1, le=8, description="Stride of the stem (set by the preset).")
    heading: bool = Field(False, description="Also predict the heading (cos, sin).")
    window: int = Field(
        1, ge=0, le=4,
        description="heatmap: the soft-argmax uses only the locations within this many cells of the heatmap's peak "
        "(0: the whole map).",
    )

    @model_validator(mode="before")
    @classmethod
    def _fill_preset(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        preset = data.get("preset", "default")
        spec = MODEL_PRESETS.get(preset) if isinstance(preset, str) else None
        if spec is None:
            if preset == "custom":
                return {**MODEL_CUSTOM_DEFAULTS, **data}
            return data  # an unknown preset is reported by the field's own check
        conflicts = [
            f"{key} {json.dumps(data[key])} conflicts with preset {preset} ({key} {json.dumps(value)}); "
            f"remove model.{key} or set model.preset: custom"
            for key, value in spec.items() if key in data and _as_list(data[key]) != _as_list(value)
        ]
        if conflicts:
            raise ValueError("; ".join(conflicts))
        return {**data, **spec}


def _as_list(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


HARD_EFFECTS_DEFAULT: dict[str, Any] = {
    "occlusion": {"trees": 0.5, "bridges": 0.3},
    "red_objects": {"near": 0.9},
    "shadows": {"probability": 0.9},
}


DEFAULT_TRAIN_STEPS = 10_000
"""``train.steps``'s default (docs/perception.md, Stopping by steps)."""


class FreshConfig(Section):
    """Fresh-image training (``percopt train`` without ``--data``): where the data are spent."""

    hard_share: float = Field(
        0.5, ge=0, le=1,
        description="Share of every fresh batch rendered with hard_effects merged over the scene's effects.",
    )
    hard_effects: dict[str, Any] = Field(
        default_factory=lambda: dict(HARD_EFFECTS_DEFAULT),
        description="Effect parameters (as render.effects) for the hard share: more bridges, canopies, shadows, "
        "red cars beside the vehicle. Only effects the scene has on are changed.",
    )
    mine_share: float = Field(
        0.0, ge=0, lt=1,
        description="Share of every batch (either mode) replaced by the highest-loss images seen so far (hard "
        "example mining); 0: off.",
    )


class TrainConfig(Section):
    """Training of the perception network (AdamW, one-cycle cosine schedule)."""

    steps: StrictInt | None = Field(
        DEFAULT_TRAIN_STEPS, ge=1,
        description="Optimizer steps: the stopping rule, so the same config, seed and thread count give the same "
        "bytes on any load. The default meets every tail target on seeds 0-2 (docs/perception.md, Stopping by "
        "steps); null: train.epochs.",
    )
    epochs: StrictInt | None = Field(
        None, ge=1, description="Epochs of dataset.n images (or of --data) instead of train.steps; wins when set."
    )
    budget: str | None = Field(
        None, description="Optional wall-clock cap, e.g. '90s', '5m', '1h', on the whole run including calibration "
        "and evaluation; when it stops training early, model.json (training.stopped_by: budget) and the last "
        "line say so. null: no cap.",
    )
    snapshots: list[StrictInt] = Field(
        default_factory=list,
        description="Steps at which the weights are also saved, as snapshots/step-<N>.pt in the model directory "
        "(for a tail-against-steps study, benchmarks/bench_perception_tail.py --snapshots).",
    )
    batch_size: int = Field(64, ge=1, description="Mini-batch size. 64: in the default 5-minute budget on a 2-core "
                            "CPU, 4.8 times the steps of 256 for about the same images, and a quarter less error "
                            "(docs/perception.md, Choices measured).")
    lr: float = Field(6e-3, gt=0, description="Peak learning rate.")
    weight_decay: float = Field(1e-4, ge=0, description="AdamW weight decay.")
    split: tuple[float, float, float] = Field(
        (0.05, 0.05, 0.06),
        description="Validation, calibration and test fractions (train: the rest); test is capped at max_test.",
    )
    max_test: int = Field(5_000, ge=1, description="Cap on the test split size, images.")
    delta: float = Field(0.01, gt=0, lt=1, description="Miscoverage of the conformal bound eps_hat (confidence 1 - delta).")
    augment: bool = Field(True, description="Light photometric augmentation (brightness, contrast, noise).")
    threads: int | None = Field(None, ge=1, description="torch threads; null: the number of cores.")
    device: Literal["auto", "cpu", "cuda"] = Field(
        "cpu", description="Training device: auto (CUDA when present), cpu or cuda (mixed precision)."
    )
    heatmap_loss: float = Field(
        0.5, ge=0,
        description="heatmap: weight of a cross-entropy that peaks the heatmap at the true position (0: off).",
    )
    calibration: int = Field(
        20_000, ge=1,
        description="Fresh-image training: calibration images for eps_hat (delta = 1e-4 needs at least 9,999).",
    )
    fresh: FreshConfig = Field(default_factory=FreshConfig, description="Fresh-image training (no --data).")

    @field_validator("snapshots")
    @classmethod
    def _snapshots(cls, v: list[int]) -> list[int]:
        bad = [s for s in v if s < 1]
        if bad:
            raise ValueError(f"snapshot steps must be >= 1 (got {bad[0]})")
        return sorted(set(v))


# --------------------------------------------------------------------------- plant / cost / controller


class DisturbanceConfig(Section):
    """Drift velocity w(t) added to the position dynamics (unicycle) or through E (lti)."""

    kind: Literal["none", "constant", "sinusoidal"] = Field("none", description="Shape of w(t).")
    amplitude: list[float] = Field(default_factory=lambda: [0.0, 0.0], description="Amplitude per component.")
    frequency: float = Field(0.0, ge=0, description="Frequency of the sinusoid, Hz.")
    phase: float = Field(0.0, description="Phase of the sinusoid, radians.")


_FACTORY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*$")


def _factory_spec(v: str | None) -> str | None:
    if v is not None and not _FACTORY.match(v):
        raise ValueError(f"must be 'package.module:function' (got {json.dumps(v)[:80]})")
    return v


class PlantConfig(Section):
    """The plant x' = f(x, u, w): the stabilized unicycle of the paper, an LTI system, or your own (python)."""

    kind: Literal["unicycle", "lti", "python"] = Field(
        "unicycle", description="Plant model; 'python': the object plant.factory returns (runs that code; docs/api.md)."
    )
    factory: str | None = Field(
        None, description="python: 'package.module:function' returning an object with the Plant protocol (docs/api.md)."
    )
    params: dict[str, Any] = Field(default_factory=dict, description="python: keyword arguments of plant.factory.")
    kappa: float = Field(4.0, gt=0, description="Gain of the unicycle's stabilizer, 1/second (the paper gives none; 4 tracks the default waypoints).")
    A: list[list[float]] | None = Field(None, description="lti: Hurwitz state matrix (n x n).")
    B: list[list[float]] | None = Field(None, description="lti: input matrix (n x m).")
    E: list[list[float]] | None = Field(None, description="lti: disturbance matrix (n x p); default zero.")
    C: list[list[float]] | None = Field(
        None, description="lti: output matrix (2 x n): the position r = C x the cost and camera see; default identity (n = 2)."
    )
    x0: list[float] | None = Field(None, description="lti: initial state; default the steady state of u0.")
    disturbance: DisturbanceConfig = Field(default_factory=DisturbanceConfig, description="w(t).")

    _check_factory = field_validator("factory")(_factory_spec)

    @model_validator(mode="after")
    def _lti(self) -> "PlantConfig":
        if self.kind == "python" and self.factory is None:
            raise ValueError("a python plant needs plant.factory: 'package.module:function'")
        if self.kind != "lti":
            return self
        import numpy as np

        if self.A is None or self.B is None:
            raise ValueError("an lti plant needs A and B")
        try:
            A = np.asarray(self.A, dtype=float)
            B = np.asarray(self.B, dtype=float)
        except ValueError as exc:
            raise ValueError(f"A and B must be rectangular matrices ({exc})") from None
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square (got shape {list(A.shape)})")
        if B.ndim != 2 or B.shape[0] != A.shape[0]:
            raise ValueError(f"B must have {A.shape[0]} rows like A (got shape {list(B.shape)})")
        if self.E is not None:
            E = np.asarray(self.E, dtype=float)
            if E.ndim != 2 or E.shape[0] != A.shape[0]:
                raise ValueError(f"E must have {A.shape[0]} rows like A (got shape {list(E.shape)})")
        if self.C is not None:
            C = np.asarray(self.C, dtype=float)
            if C.ndim != 2 or C.shape != (2, A.shape[0]):
                raise ValueError(f"C must be 2 x {A.shape[0]} (got shape {list(C.shape)})")
        elif A.shape[0] != 2:
            raise ValueError(f"C (2 x {A.shape[0]}) is required: the default identity output needs n = 2")
        if self.x0 is not None and len(self.x0) != A.shape[0]:
            raise ValueError(f"x0 must have {A.shape[0]} entries (got {len(self.x0)})")
        eig = np.linalg.eigvals(A)
        if not np.all(np.isfinite(eig)) or eig.real.max() >= 0:
            raise ValueError(
                f"A must be Hurwitz (all eigenvalues with negative real part); max real part is {eig.real.max():.4g}"
            )
        return self


class PhiConfig(Section):
    """phi_k(u): zero (the paper) or a quadratic 1/2 weight |u - target|^2."""

    kind: Literal["zero", "quadratic"] = Field("zero", description="Form of phi_k.")
    weight: float = Field(0.0, ge=0, description="Weight of the quadratic.")
    target: list[float] | None = Field(None, description="Target input of the quadratic; default zero.")


class CostConfig(Section):
    """psi_k(r) = 1/2 |r - r_d,k|^2 - lambda_k sum_i log(b_i - a_i^T r), lambda_k = lambda0 exp(-gamma k)."""

    phi: PhiConfig = Field(default_factory=PhiConfig, description="The input cost phi_k.")
    lambda0: float = Field(0.002, ge=0, description="Barrier weight at k = 0, in the map units of cost.units (m^2 when units is 1; the paper: 1 in image pixels, see docs/paper.md).")
    gamma: float = Field(0.002, ge=0, description="Decay rate of the barrier weight per sample (paper: 0.1; see docs/dynamics.md).")
    safety: float = Field(0.02, ge=0, description="Safety distance added to the vehicle half-size, metres.")
    barrier: bool = Field(True, description="Include the obstacle log-barrier.")
    units: float = Field(
        1.0, gt=0, description="Map units per metre in which psi_k is stated (1: metres; the paper's map: image "
        "pixels, camera.size / camera.extent). Algorithm 1 and u*_k with every length in these units are the "
        "metre problem with the barrier weight lambda_k / units^2 (docs/paper.md).")

class UcConfig(Section):
    """The input constraint set U_c: a box or a convex polygon."""

    kind: Literal["box", "polygon"] = Field("box", description="Shape of U_c.")
    lower: list[float] | None = Field(None, description="box: lower corner; default the workspace's.")
    upper: list[float] | None = Field(None, description="box: upper corner; default the workspace's.")
    vertices: list[Vec2] | None = Field(None, description="polygon: convex vertices (2-D inputs only).")

    @model_validator(mode="after")
    def _shape(self) -> "UcConfig":
        if self.kind == "box" and self.lower is not None and self.upper is not None:
            if len(self.lower) != len(self.upper):
                raise ValueError("lower and upper must have the same length")
            bad = [i for i, (lo, hi) in enumerate(zip(self.lower, self.upper)) if not lo <= hi]
            if bad:
                raise ValueError(f"U_c is empty: lower > upper in components {bad}")
        if self.kind == "polygon":
            if not self.vertices or len(self.vertices) < 3:
                raise ValueError("a polygon U_c needs at least 3 vertices")
            if _polygon_area(self.vertices) == 0.0 or not _is_convex(self.vertices):
                raise ValueError("U_c vertices must form a convex polygon with non-zero area and no repeated vertex")
        return self


class ScheduleConfig(Section):
    """When the active waypoint advances: on a timer or on arrival."""

    kind: Literal["time", "arrival"] = Field("time", description="Switching rule.")
    period: float = Field(6.0, gt=0, description="time: seconds per waypoint.")
    radius: float = Field(0.05, gt=0, description="arrival: distance that counts as arrived, metres.")


class ControllerConfig(Section):
    """Algorithm 1: u_k = Proj_Uc{u_{k-1} - eta (grad phi_k + H^T grad psi_k(x_hat_k))}."""

    eta: float = Field(0.05, gt=0, description="Step size of the projected-gradient update (eta / tau = kappa / 4: critically damped).")
    Uc: UcConfig = Field(default_factory=UcConfig, description="Input constraint set.")
    u0: list[float] | None = Field(None, description="Initial input u_{-1}; default the start position.")
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig, description="Waypoint schedule.")


class SimulationConfig(Section):
    """Sampling and integration of the closed loop."""

    tau: float = Field(0.05, gt=0, description="Sampling period, seconds.")
    horizon: int = Field(600, ge=1, description="Number of samples.")
    substeps: int = Field(4, ge=1, le=10_000, description="RK4 steps per sampling interval.")
    integrator: Literal["rk4", "scipy"] = Field("rk4", description="Integrator between samples.")
    episodes: int = Field(1, ge=1, description="Episodes simulated as one batch.")
    start_spread: Vec2 = Field(
        (0.02, 0.2), description="Spread of the initial conditions: position (metres) and heading (radians)."
    )
    log_images: bool = Field(True, description="Log the camera images to run.mcap.")
    log_episodes: int = Field(4, ge=0, description="Episodes logged in full to run.mcap (0: all).")

    @model_validator(mode="after")
    def _arithmetic(self) -> "SimulationConfig":
        problems = numerics.time_problems(self.tau, self.horizon, self.substeps)
        if problems:
            raise ValueError("; ".join(problems))
        return self


class PerceptionConfig(Section):
    """How x_hat_k is obtained: exact, noisy, a trained network or a colour-centroid."""

    kind: Literal["exact", "noisy", "network", "centroid", "python"] = Field(
        "exact", description="Estimator; 'python': the object perception.factory returns (runs that code; docs/api.md)."
    )
    factory: str | None = Field(
        None, description="python: 'package.module:function' called as function(config, **params), returning an estimator."
    )
    params: dict[str, Any] = Field(default_factory=dict, description="python: keyword arguments of perception.factory.")
    noise: float = Field(0.0, ge=0, description="noisy: error size, metres (bound or standard deviation).")
    noise_kind: Literal["bounded", "gaussian", "bias"] = Field("bounded", description="noisy: error law.")
    batch_size: int = Field(1024, ge=1, description="network: inference batch size.")
    reject_below: Union[float, Literal["auto"]] = Field(
        0.65,
        description="Hold the step (u_k = u_{k-1}, counted as held, not as a fault) where the estimator's "
        "confidence is below this value; 0: never (estimators without a confidence are never held). The default "
        "holds about 0.8 % of the default scene's fresh images with the default training (docs/perception.md, "
        "Confidence); on hard images more (docs/perception-difficulty.md). 'auto': "
        "the network model's own threshold, the confidence that percopt train measured at 0.75 % of its calibration "
        "images (model.json confidence.reject_below).",
    )

    @field_validator("reject_below", mode="before")
    @classmethod
    def _reject_below(cls, v):
        if isinstance(v, str) and v.strip().lower() == "auto":
            return "auto"
        if isinstance(v, float) and not math.isfinite(v):
            raise PydanticCustomError("finite_number", "Input should be a finite number")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
            got = repr(v) if isinstance(v, str) else v
            raise ValueError(f"must be a number in [0, 1] or auto (got {got})")
        return float(v)

    gate: float | None = Field(
        0.04, ge=0,
        description="Hold the step (counted as held and as gated) where an image estimate moved farther from the "
        "previous one than the plant can move in one sample (its displacement_bound at the previous estimate and "
        "input) plus this slack, metres; null: never. Only estimators that read images, on plants with a "
        "displacement bound (unicycle; python plants that give one). The default holds 0.1-0.4 % of the default "
        "loop's steps and removes every one-frame misreading over 2 px there (docs/perception.md, Motion gate).",
    )
    device: Literal["auto", "cpu", "cuda"] = Field("cpu", description="network: inference device.")
    backend: Literal["auto", "eager", "channels_last", "jit", "onnx", "winograd", "int8", "bf16"] = Field(
        "auto", description="network: how the forward pass runs on a CPU (docs/perception.md, Inference backends); "
        "auto: the fastest lossless backend measured at load that agrees with eager fp32 (never int8 or bf16).",
    )

    _check_factory = field_validator("factory")(_factory_spec)

    @model_validator(mode="after")
    def _python(self) -> "PerceptionConfig":
        if self.kind == "python" and self.factory is None:
            raise ValueError("a python estimator needs perception.factory: 'package.module:function'")
        return self


# --------------------------------------------------------------------------- bounds


class BoundConstants(Section):
    """Constants of Theorem 1; any left out come from --derive."""

    d1: float | None = Field(None, description="Lower Lyapunov constant: d1 |x - h|^2 <= V.")
    d2: float | None = Field(None, description="Upper Lyapunov constant: V <= d2 |x - h|^2.")
    d3: float | None = Field(None, description="Decay rate: V' <= -d3 V.")
    mu: float | None = Field(None, description="Strong convexity of the cost in u.")
    l_u: float | None = Field(None, description="Lipschitz constant of grad phi.")
    l_x: float | None = Field(None, description="Lipschitz constant of grad psi.")
    l_hu: float | None = Field(None, description="Lipschitz constant of h in u.")
    sigma_w: float | None = Field(None, description="Disturbance term sigma_w(sup |w'|).")
    drift: float | None = Field(None, description="sup_k |u*_{k+1} - u*_k|.")
    eps: float | None = Field(None, description="Perception error bound eps_hat + eps_bar, metres.")
    z0: float | None = Field(None, description="Initial error |z_0|.")
    l_F: float | None = Field(None, description="Lipschitz constant of r_hat -> grad psi(r; F(r_hat)) (0 without obstacles).")
    l_self: float | None = Field(None, description="Lipschitz constant of r -> grad psi(r; F(r)) (default l_x).")
    jump: float | None = Field(None, description="Largest jump of grad psi(r; F(r)) (an enclosure's medial axis; default 0).")


class EpsBoundConfig(Section):
    """In what sense the perception bound eps holds (docs/theory.md)."""

    kind: Literal["sup", "conformal"] = Field(
        "sup", description="sup: a supremum (by hand, the estimator's, or the largest error over a model's calibration "
                           "set); conformal: a split-conformal eps_hat at level 1 - delta per sample.")
    delta: float | None = Field(None, gt=0, lt=1, description="conformal: the per-sample miscoverage (default: the "
                                                            "model's train.delta); model.json must have eps_hat at it.")


class BoundsConfig(Section):
    """Theorem 1 as printed and as derived."""

    variant: Literal["printed", "corrected", "tight", "all"] = Field("corrected", description="Bound to report.")
    constants: BoundConstants = Field(default_factory=BoundConstants, description="Explicit constants.")
    eps: EpsBoundConfig = Field(default_factory=EpsBoundConfig, description="Kind and level of the perception bound.")
    delta: float = Field(0.05, gt=0, description="derivation's region: every slack the recursion uses is at least "
                                                 "delta, metres.")
    k: int = Field(100, ge=0, description="Length of the bound sequence.")


# --------------------------------------------------------------------------- experiment


class ExperimentConfig(Section):
    """A whole experiment: every subcommand reads the sections it needs."""

    name: str = Field("experiment", description="Name of the experiment.")
    seed: int = Field(0, ge=0, description="Root seed; every random stream is spawned from it.")
    scene: SceneConfig = Field(default_factory=SceneConfig, description="Map geometry: workspace, roads, obstacles, start, waypoints.")
    camera: CameraConfig = Field(default_factory=CameraConfig, description="The top-down camera that takes the images.")
    render: RenderConfig = Field(default_factory=RenderConfig, description="How q(x) draws a state into an image.")
    dataset: DatasetConfig = Field(default_factory=DatasetConfig, description="The training set X_tr and its files.")
    model: ModelConfig = Field(default_factory=ModelConfig, description="The perception network p_hat.")
    train: TrainConfig = Field(default_factory=TrainConfig, description="Training and calibration of the network.")
    plant: PlantConfig = Field(default_factory=PlantConfig, description="The plant x' = f(x, u, w).")
    cost: CostConfig = Field(default_factory=CostConfig, description="phi_k and psi_k of the time-varying problem.")
    controller: ControllerConfig = Field(default_factory=ControllerConfig, description="Algorithm 1: step size, U_c, waypoint schedule.")
    simulation: SimulationConfig = Field(default_factory=SimulationConfig, description="Sampling, horizon, integration, episodes, logging.")
    perception: PerceptionConfig = Field(default_factory=PerceptionConfig, description="How the controller gets x_hat_k.")
    bounds: BoundsConfig = Field(default_factory=BoundsConfig, description="Theorem 1: variant and constants.")

    @model_validator(mode="after")
    def _cross(self) -> "ExperimentConfig":
        problems = []
        # The camera must see some of the road: the drivable region's bounding box meets the view.
        half = self.camera.extent / 2
        ca, cb = self.camera.center
        view = (ca - half, ca + half, cb - half, cb + half)
        boxes = []
        for road in self.scene.roads:
            xs = [p[0] for p in road.points]
            ys = [p[1] for p in road.points]
            w = road.width / 2
            boxes.append((min(xs) - w, max(xs) + w, min(ys) - w, max(ys) + w))
        if self.scene.roundabout is not None:
            r = self.scene.roundabout
            boxes.append(
                (r.center[0] - r.outer_radius, r.center[0] + r.outer_radius,
                 r.center[1] - r.outer_radius, r.center[1] + r.outer_radius)
            )
        sees = any(b[0] < view[1] and b[1] > view[0] and b[2] < view[3] and b[3] > view[2] for b in boxes)
        if not sees:
            problems.append(
                f"camera: the view a in [{view[0]:.3g}, {view[1]:.3g}], b in [{view[2]:.3g}, {view[3]:.3g}] "
                "sees none of the road; move camera.center or enlarge camera.extent"
            )
        # Start and waypoints must be clear of the obstacles inflated by the controller's margin.
        if self.plant.kind == "unicycle" and self.cost.barrier:
            margin = self.render.vehicle_size / 2 + self.cost.safety
            pts = [("scene.start", (self.scene.start[0], self.scene.start[1]))] + [
                (f"scene.waypoints[{i}]", tuple(w)) for i, w in enumerate(self.scene.waypoints)
            ]
            for name, p in pts:
                for j, obs in enumerate(self.scene.obstacles):
                    d = signed_distance_to_obstacle(obs, p)
                    if 0 <= d < margin:
                        label = f" ({obs.name})" if obs.name else ""
                        problems.append(
                            f"{name}: {list(p)} lies inside obstacles[{j}]{label} inflated by the margin "
                            f"{margin:.3g} m (vehicle half-size + cost.safety); distance {d:.3g} m"
                        )
        sim = self.simulation
        problems += numerics.schedule_problems(sim.tau * sim.horizon, self.controller.schedule.kind,
                                               self.controller.schedule.period)
        if problems:
            raise ValueError("; ".join(problems))
        return self


# --------------------------------------------------------------------------- loading


_INDEX = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


def _split_path(path: str) -> list[str | int]:
    parts: list[str | int] = []
    for token in path.split("."):
        m = _INDEX.match(token)
        if not m:
            raise ValueError(f"'{path}' is not a dotted config path like section.key or list[0].key")
        parts.append(m.group(1))
        for idx in re.findall(r"\[(\d+)\]", m.group(2)):
            parts.append(int(idx))
    return parts


def format_loc(loc: tuple[Any, ...] | list[Any]) -> str:
    """('scene', 'obstacles', 1, 'radius') -> 'scene.obstacles[1].radius'."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def parse_overrides(overrides: list[str] | tuple[str, ...] | None) -> list[tuple[str, list[str | int], Any]]:
    """Parse ``--set section.key=value`` items; the value is parsed as YAML."""
    parsed = []
    problems = []
    for item in overrides or ():
        if "=" not in item:
            problems.append(f"--set {item}: expected section.key=value")
            continue
        key, raw = item.split("=", 1)
        key = key.strip()
        try:
            parts = _split_path(key)
        except ValueError as exc:
            problems.append(f"--set {item}: {exc}")
            continue
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as exc:
            problems.append(f"--set {item}: value is not valid YAML ({str(exc).splitlines()[0]})")
            continue
        parsed.append((key, parts, value))
    if problems:
        raise ConfigError(*problems)
    return parsed


def apply_overrides(data: dict[str, Any], overrides: list[tuple[str, list[str | int], Any]]) -> None:
    """Set each override's value in the raw config mapping (creating mappings as needed)."""
    problems = []
    for key, parts, value in overrides:
        node: Any = data
        try:
            for i, part in enumerate(parts[:-1]):
                nxt = parts[i + 1]
                if isinstance(part, int):
                    if not isinstance(node, list) or part >= len(node):
                        raise KeyError(f"index [{part}] is out of range")
                    node = node[part]
                else:
                    if not isinstance(node, dict):
                        raise KeyError(f"'{part}' is not inside a mapping")
                    if part not in node or node[part] is None:
                        node[part] = [] if isinstance(nxt, int) else {}
                    node = node[part]
            last = parts[-1]
            if isinstance(last, int):
                if not isinstance(node, list) or last >= len(node):
                    raise KeyError(f"index [{last}] is out of range")
                node[last] = value
            else:
                if not isinstance(node, dict):
                    raise KeyError(f"'{last}' is not inside a mapping")
                node[last] = value
        except KeyError as exc:
            problems.append(f"--set {key}: {exc.args[0]}")
    if problems:
        raise ConfigError(*problems)


def _line_table(node: yaml.Node, prefix: tuple = (), table: dict | None = None) -> dict[tuple, int]:
    """Map every YAML path to its 1-based line number."""
    if table is None:
        table = {}
    table.setdefault(prefix, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        for knode, vnode in node.value:
            key = knode.value
            table[prefix + (key,)] = knode.start_mark.line + 1
            _line_table(vnode, prefix + (key,), table)
            table[prefix + (key,)] = knode.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            table[prefix + (i,)] = item.start_mark.line + 1
            _line_table(item, prefix + (i,), table)
    return table


def _num(value: Any) -> str:
    """A number as a user wrote it: 0 rather than 0.0."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return _short(value)


def _short(value: Any) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)  # inf, -inf, nan (JSON would say Infinity)
    text = json.dumps(value, default=str) if not isinstance(value, str) else value
    return text if len(text) <= 60 else text[:57] + "..."


def format_validation_error(
    exc: ValidationError,
    source: str | None = None,
    lines: dict[tuple, int] | None = None,
    overridden: set[tuple] | None = None,
) -> list[str]:
    """Turn a pydantic ValidationError into ``FILE:LINE: path: message`` lines."""
    out = []
    seen = set()
    for err in exc.errors(include_url=False):
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p in ("disc", "polygon", "enclosure")))
        path = format_loc(loc)
        msg = err["msg"]
        typ = err["type"]
        if typ == "extra_forbidden":
            msg = "unknown key"
        elif typ == "missing":
            msg = "required key is missing"
        elif typ == "value_error":
            msg = msg.removeprefix("Value error, ")
        elif typ == "finite_number":
            msg = f"must be a finite number (got {_short(err.get('input'))})"
        elif typ == "union_tag_invalid":
            msg = f"unknown kind {_short(err.get('input', {}).get('kind') if isinstance(err.get('input'), dict) else err.get('input'))}; expected one of disc, polygon, enclosure"
        elif typ in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
            ctx = err.get("ctx", {})
            op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}[typ]
            limit = next(iter(ctx.values())) if ctx else "?"
            msg = f"must be {op} {_num(limit)} (got {_num(err.get('input'))})"
        elif "input" in err and typ not in ("model_type", "dict_type"):
            msg = f"{msg} (got {_short(err['input'])})"
        place = ""
        # An error at or below an overridden path, or on a section an override changed
        # (a model-level check of that section), is the override's.
        if overridden and any(loc[: len(o)] == o or (loc and o[: len(loc)] == loc) for o in overridden):
            place = "--set: "
        elif source is not None:
            line = None
            if lines:
                for n in range(len(loc), -1, -1):
                    if loc[:n] in lines:
                        line = lines[loc[:n]]
                        break
            place = f"{source}:{line}: " if line else f"{source}: "
        text = f"{place}{path or '(top level)'}: {msg}"
        if text not in seen:
            seen.add(text)
            out.append(text)
    return out


def read_yaml(path: Path) -> tuple[Any, dict[tuple, int]]:
    """Read a YAML file safely; returns the data and its line table. Raises ConfigError."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: config file not found")
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not a config file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc.__class__.__name__}: {exc})") from None
    # libyaml's parser where PyYAML has it (3-10x faster; the same safe constructors and marks)
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        node = yaml.compose(text, Loader=loader)
        data = yaml.load(text, Loader=loader)  # noqa: S506 - a safe loader (CSafeLoader or SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f":{mark.line + 1}:{mark.column + 1}" if mark else ""
        raise ConfigError(f"{path}{where}: YAML syntax error: {exc.problem}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: YAML error: {exc}") from None
    lines = _line_table(node) if node is not None else {}
    return data, lines


def _deep_merge(base: Any, over: Any) -> Any:
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = _deep_merge(base[k], v) if k in base else v
        return out
    return over


def load_config(
    path: str | Path | None,
    overrides: list[str] | tuple[str, ...] | None = None,
    seed: int | None = None,
) -> ExperimentConfig:
    """Load an experiment file, apply ``--set`` overrides and ``--seed``, validate.

    Parameters
    ----------
    path : path of the YAML file, or None for the built-in defaults.
    overrides : ``section.key=value`` strings (value parsed as YAML).
    seed : replaces the file's ``seed`` when given.

    Raises
    ------
    ConfigError
        With one line per problem: ``FILE:LINE: yaml.path: message``.
    """
    source = str(path) if path is not None else "<defaults>"
    if path is None:
        data, lines = {}, {}
    else:
        data, lines = read_yaml(Path(path))
    if data is None:
        raise ConfigError(f"{source}: empty file; write `{{}}` for the built-in defaults")
    if not isinstance(data, dict):
        raise ConfigError(f"{source}:1: the config must be a mapping of sections (got {type(data).__name__})")
    parsed = parse_overrides(overrides)
    if parsed:
        # Overrides may address defaults the file does not spell out (a list item, say). The
        # fields a model preset fills are left to the preset (an override may change it).
        defaults = config_to_dict(ExperimentConfig())
        for key in MODEL_CUSTOM_DEFAULTS:
            defaults["model"].pop(key, None)
        data = _deep_merge(defaults, data)
    _drop_replaced_architecture(data, parsed)
    apply_overrides(data, parsed)
    overridden = {tuple(p) for _, p, _ in parsed}
    if seed is not None:
        data["seed"] = seed
        overridden.add(("seed",))
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(*format_validation_error(exc, source, lines, overridden)) from None


def _drop_replaced_architecture(data: dict[str, Any], parsed: list[tuple[str, list[str | int], Any]]) -> None:
    """An override of ``model.preset`` replaces the architecture the file spelled out.

    A config printed by ``config show`` (or stored in a run) lists the fields its preset
    filled; ``--set model.preset=tiny`` on it means "this architecture instead", so those
    fields are dropped unless an override sets them too."""
    paths = {tuple(p) for _, p, _ in parsed}
    model = data.get("model")
    if ("model", "preset") not in paths or not isinstance(model, dict):
        return
    for key in MODEL_CUSTOM_DEFAULTS:
        if ("model", key) not in paths:
            model.pop(key, None)


def flat_fields(d: Any, prefix: str = "") -> dict[str, Any]:
    """A nested mapping as ``{"section.key": value}`` (lists stay values): what two configs'
    fields are, to name the ones that differ."""
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(flat_fields(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: d}


def config_to_dict(cfg: BaseModel) -> dict[str, Any]:
    """The resolved config as plain JSON-compatible data (tuples become lists)."""
    return json.loads(cfg.model_dump_json())


def config_to_yaml(cfg: BaseModel) -> str:
    """The resolved config as YAML text (stable key order)."""
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None, width=100)


def config_hash(cfg: BaseModel | dict[str, Any]) -> str:
    """SHA-256 of the canonical JSON of a config (or a part of it)."""
    data = config_to_dict(cfg) if isinstance(cfg, BaseModel) else cfg
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
