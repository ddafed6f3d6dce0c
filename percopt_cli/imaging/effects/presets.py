"""The difficulty presets (:data:`PRESETS`), the effects' parameters (:data:`SPEC`) and :func:`resolve`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from percopt_cli.core.errors import ConfigError

PAPER = ("background", "distractors", "vehicle", "blur", "noise")
"""The paper preset's pipeline (render.py's effects)."""

ORDER = (
    "background", "distractors", "red_objects", "vehicle", "occlusion", "shadows", "tilt",
    "white_balance", "blur", "noise", "sensor_noise", "jpeg",
)
"""Pipeline order; ``marking`` and ``motion_blur`` are properties of the ``vehicle`` stage."""

VEHICLE_SWITCHES = ("marking", "motion_blur")

# Parameters of each effect when it is on: name -> (default, minimum, maximum, kind).
SPEC: dict[str, dict[str, tuple[float, float, float, type]]] = {
    "red_objects": {
        "cars": (2, 0, 16, int),          # max parked red cars per image
        "roofs": (1, 0, 8, int),          # max red roofs per image
        "brake_lights": (1, 0, 8, int),   # max dark cars with lit brake lights per image
        "near": (0.3, 0.0, 1.0, float),   # probability that one red car is parked next to the vehicle
    },
    "marking": {
        "size": (0.5, 0.2, 0.8, float),   # side of the white roof square, fraction of the vehicle side
    },
    "motion_blur": {
        "max_px": (1.5, 0.0, 8.0, float),  # longest smear along the heading, pixels (uniform in [0, max])
    },
    "occlusion": {
        "trees": (0.15, 0.0, 1.0, float),    # probability of a canopy over part of the vehicle
        "bridges": (0.05, 0.0, 1.0, float),  # probability of a bridge over part of the vehicle
        "cover": (0.35, 0.0, 0.5, float),    # how far an occluder's edge reaches in from the vehicle's edge,
                                             # fraction of the side (<= 0.5: never past the centre)
    },
    "shadows": {
        "probability": (0.5, 0.0, 1.0, float),  # fraction of images in the shade of a low sun
        "strength": (0.35, 0.0, 0.9, float),    # darkening inside a shadow (0: none, 1: black)
        "length_px": (10.0, 1.0, 64.0, float),  # mean shadow length, pixels
    },
    "tilt": {
        "degrees": (3.0, 0.0, 15.0, float),          # tilt of the optical axis from the vertical
        "azimuth_degrees": (30.0, -360.0, 360.0, float),  # direction of the tilt, from +a towards +b
    },
    "white_balance": {
        "exposure": (0.25, 0.0, 1.0, float),  # exposure change up to +-this many stops
        "balance": (0.06, 0.0, 0.5, float),   # red and blue channel gain change up to +-this fraction
    },
    "sensor_noise": {
        "read": (1.5, 0.0, 32.0, float),  # read-noise standard deviation, grey levels
        "shot": (0.15, 0.0, 4.0, float),  # shot-noise variance per grey level (var = read^2 + shot * x)
    },
    "jpeg": {
        "quality": (70, 1, 100, int),  # JPEG quality (IJG scale, 4:2:0 chroma)
    },
}

DEFAULTS: dict[str, dict[str, Any]] = {name: {k: v[0] for k, v in spec.items()} for name, spec in SPEC.items()}

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {},
    "realistic": {
        "red_objects": {},
        "marking": {},
        "motion_blur": {},
        "occlusion": {},
        "shadows": {},
        "white_balance": {},
        "sensor_noise": {},
        "jpeg": {},
    },
    "hard": {
        "red_objects": {"cars": 4, "roofs": 2, "brake_lights": 2, "near": 0.7},
        "marking": {"size": 0.7},  # issue 13: at 0.5 the vehicle vanished in deep shade (docs/perception-difficulty.md)
        "motion_blur": {"max_px": 2.5},
        "occlusion": {"trees": 0.3, "bridges": 0.1, "cover": 0.4},
        "shadows": {"probability": 0.7, "strength": 0.5, "length_px": 14.0},
        "white_balance": {"exposure": 0.5, "balance": 0.12},
        "sensor_noise": {"read": 3.0, "shot": 0.4},
        "jpeg": {"quality": 70},  # issue 13: at 40 too little of the vehicle's red survived (the same doc)
    },
}
"""Difficulty -> {effect: parameter overrides of :data:`DEFAULTS`} (absent: off). ``tilt``
is in no preset: a tilted camera is a property of the set-up, asked for in the config."""


@dataclass(frozen=True)
class ResolvedEffects:
    """The pipeline a render config asks for: effect names in order and their parameters."""

    names: tuple[str, ...]
    params: dict[str, dict[str, Any]]

    @property
    def vehicle(self) -> str:
        """The vehicle stage: ``'vehicle'`` (the paper's) or ``'marked_vehicle'``."""
        return "marked_vehicle" if "marked_vehicle" in self.names else "vehicle"


def _check_params(name: str, given: dict[str, Any]) -> dict[str, Any]:
    spec = SPEC[name]
    problems = []
    out = {}
    for key, value in given.items():
        where = f"render.effects.{name}.{key}"
        if key not in spec:
            problems.append(f"{where}: unknown parameter; expected one of {', '.join(spec)}")
            continue
        _, lo, hi, kind = spec[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and value != int(value)):
            problems.append(f"{where}: must be {'an integer' if kind is int else 'a number'} (got {value!r})")
            continue
        if not (lo <= value <= hi) or not math.isfinite(value):
            problems.append(f"{where}: must be in [{lo}, {hi}] (got {value!r})")
            continue
        out[key] = kind(value)
    if problems:
        raise ConfigError(*problems)
    return out


def resolve(difficulty: str, overrides: dict[str, Any] | None = None) -> ResolvedEffects:
    """The effect pipeline of ``render.difficulty`` with ``render.effects`` applied.

    Parameters
    ----------
    difficulty : ``paper``, ``realistic`` or ``hard`` (a key of :data:`PRESETS`).
    overrides : ``render.effects``: effect name -> ``true`` / ``false`` / a mapping of
        parameters. The paper's effects (``distractors``, ``blur``, ``noise``) take
        ``true`` / ``false`` only; ``background`` and ``vehicle`` cannot be switched off.

    Returns
    -------
    ResolvedEffects
        Names in :data:`ORDER` (``vehicle`` becomes ``marked_vehicle`` when ``marking``
        or ``motion_blur`` is on) and the merged parameters of every effect that is on.

    Raises
    ------
    ConfigError
        Unknown difficulty, effect or parameter; a value of the wrong type or range.
    """
    if difficulty not in PRESETS:
        raise ConfigError(f"render.difficulty: unknown preset {difficulty!r}; use one of {', '.join(PRESETS)}")
    on: dict[str, dict[str, Any]] = {k: {**DEFAULTS[k], **v} for k, v in PRESETS[difficulty].items()}
    paper_on = {k: True for k in PAPER}
    problems: list[str] = []
    known = [*PAPER, *SPEC]
    for key, value in (overrides or {}).items():
        where = f"render.effects.{key}"
        if key not in known:
            problems.append(f"{where}: unknown effect; expected one of {', '.join(known)}")
        elif key in PAPER:
            if not isinstance(value, bool):
                problems.append(f"{where}: must be true or false (got {value!r})")
            elif key in ("background", "vehicle") and not value:
                problems.append(f"{where}: the {key} cannot be switched off")
            else:
                paper_on[key] = value
        elif value is False or value is None:
            on.pop(key, None)
        elif value is True:
            on.setdefault(key, dict(DEFAULTS[key]))
        elif isinstance(value, dict):
            try:
                on[key] = {**on.get(key, DEFAULTS[key]), **_check_params(key, value)}
            except ConfigError as exc:
                problems.extend(exc.problems)
        else:
            problems.append(f"{where}: must be true, false or a mapping of parameters (got {value!r})")
    if problems:
        raise ConfigError(*problems)
    names = []
    for nm in ORDER:
        if nm == "vehicle":
            names.append("marked_vehicle" if any(s in on for s in VEHICLE_SWITCHES) else "vehicle")
        elif nm in PAPER:
            if paper_on[nm]:
                names.append(nm)
        elif nm in on:
            names.append(nm)
    if "marked_vehicle" in names:
        on["marked_vehicle"] = {"marking": on.get("marking"), "motion_blur": on.get("motion_blur")}
    return ResolvedEffects(names=tuple(names), params=on)
