"""The perception network, its training and how the controller gets x_hat_k."""

from __future__ import annotations

import json
import math
from typing import Any, Literal, Union

from pydantic import Field, StrictInt, field_validator, model_validator
from pydantic_core import PydanticCustomError

from percopt_cli.core.schema.base import Section, _factory_spec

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
        "auto",
        description="Hold the step (u_k = u_{k-1}, counted as held, not as a fault) where the estimator's "
        "confidence is below this value; 0: never (estimators without a confidence are never held). 'auto' (the "
        "default): the network model's own threshold, measured by percopt train on its calibration images "
        "(model.json confidence.reject_below): the confidence that holds 0.75 % of them, raised above every one "
        "whose error exceeds 1.5 px, so an under-trained model holds more instead of passing confident gross "
        "errors (docs/perception.md, Confidence).",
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
    max_held: int | None = Field(
        None, ge=0,
        description="At most this many held steps in a row (a low confidence, the motion gate, or an estimate "
        "outside F_k); after them the step is taken from the prediction x_hat_k = h(u_{k-1}) (where the held "
        "input leads the plant) unless the estimate is accepted, so the loop cannot deadlock and the a priori "
        "bound covers every hold pattern (docs/theory.md, 'The confidence gate inside the theorem'); "
        "null: no limit (a step is held as long as its estimate is rejected).",
    )

    @field_validator("max_held", mode="before")
    @classmethod
    def _max_held(cls, v):
        if v is None:
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"must be a whole number >= 0 or null (got {v!r})")
        return v

    device: Literal["auto", "cpu", "cuda"] = Field("cpu", description="network: inference device.")
    backend: Literal["auto", "eager", "channels_last", "jit", "onnx", "int8", "bf16"] = Field(
        "auto", description="network: how the forward pass runs on a CPU (docs/perception.md, Inference backends); "
        "auto: the first of onnx, jit, eager that runs here, a fixed order (never int8 or bf16; eager off the CPU).",
    )

    _check_factory = field_validator("factory")(_factory_spec)

    @model_validator(mode="after")
    def _python(self) -> "PerceptionConfig":
        if self.kind == "python" and self.factory is None:
            raise ValueError("a python estimator needs perception.factory: 'package.module:function'")
        return self
