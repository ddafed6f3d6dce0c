"""How q(x) draws a state and the training set of images: render, randomization, dataset."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field

from percopt_cli.core.schema.base import Channel, Section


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
