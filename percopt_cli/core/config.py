"""The experiment file: :class:`ExperimentConfig`, loading, dumping and hashing.

One YAML file describes an experiment; every subcommand reads the sections it needs.
The sections live in :mod:`percopt_cli.core.schema`, the ``--set`` grammar in
:mod:`percopt_cli.core.overrides`, YAML reading and error lines in
:mod:`percopt_cli.core.yamlio`; every name stays importable from here.
All models forbid unknown keys. :func:`load_config` reads a file, applies ``--set``
overrides and returns an :class:`ExperimentConfig`, or raises :class:`ConfigError` with
one line per problem, ``FILE:LINE: yaml.path: message`` (the line where known).
"""

# ruff: noqa: F401 - the names imported from the section modules are re-exported: callers keep
# importing every config name from percopt_cli.core.config
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, Field, ValidationError, model_validator

from percopt_cli.core import numerics
from percopt_cli.core.errors import ConfigError
from percopt_cli.core.geometry import obstacle_clearance
from percopt_cli.core.overrides import _INDEX, _split_path, apply_overrides, format_loc, parse_overrides
from percopt_cli.core.schema.base import _FACTORY, Channel, Section, Vec2, _factory_spec
from percopt_cli.core.schema.bounds import BoundConstants, BoundsConfig, EpsBoundConfig
from percopt_cli.core.schema.control import (
    ControllerConfig,
    CostConfig,
    DisturbanceConfig,
    PhiConfig,
    PlantConfig,
    ScheduleConfig,
    SimulationConfig,
    UcConfig,
)
from percopt_cli.core.schema.perception import (
    HARD_EFFECTS_DEFAULT,
    MODEL_CUSTOM_DEFAULTS,
    MODEL_PRESETS,
    FreshConfig,
    ModelConfig,
    PerceptionConfig,
    TrainConfig,
    _as_list,
)
from percopt_cli.core.schema.render import CellsConfig, DatasetConfig, RandomizeConfig, RenderConfig
from percopt_cli.core.schema.scene import (
    CameraConfig,
    DiscObstacle,
    EnclosureObstacle,
    MovingMixin,
    Obstacle,
    PolygonObstacle,
    Road,
    Roundabout,
    SceneConfig,
    Workspace,
    _default_obstacles,
    _default_roads,
    _is_convex,
    _polygon_area,
    signed_distance_to_obstacle,
)
from percopt_cli.core.yamlio import _line_table, _num, _short, format_validation_error, read_yaml

__all__ = [
    "ExperimentConfig",
    "load_config",
    "parse_overrides",
    "config_to_yaml",
    "config_hash",
    "format_validation_error",
]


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
            clearance = obstacle_clearance(self.scene.obstacles, np.asarray([p for _, p in pts], dtype=np.float64))
            for (name, p), row in zip(pts, clearance):
                for j, (obs, d) in enumerate(zip(self.scene.obstacles, row)):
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
        raise ConfigError(*format_validation_error(exc, source, lines, overridden, ExperimentConfig)) from None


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
