"""The sweep file: its pydantic model, the axes, their expansion into points, the plan.

:func:`load_sweep` validates the file and *every* point before anything runs and
returns a :class:`SweepPlan`. A point is identified by its *point hash*, the SHA-256 of
the canonical JSON of ``{"config": resolved config, "compute": compute settings}``
(less :data:`UNHASHED_KEYS`); the sweep hash is that of the axes and the point hashes.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from percopt_cli import __version__
from percopt_cli.core.config import (
    ExperimentConfig,
    apply_overrides,
    config_to_dict,
    format_validation_error,
    load_config,
    read_yaml,
)
from percopt_cli.core.errors import ConfigError

FORMAT_VERSION = 1
MAX_LISTED_PROBLEMS = 50

#: ``where("axes", key)`` -> ``FILE:LINE`` of that key in the sweep file (``FILE`` when unknown).
Where = Callable[..., str]


# --------------------------------------------------------------------------- the sweep file


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class SimulateCompute(_Section):
    """Simulate the closed loop at each point."""

    episodes: int | None = Field(None, ge=1, description="Episodes per point; null: the config's simulation.episodes.")
    model: str | None = Field(
        None, description="Model directory for perception.kind network (relative to the sweep file)."
    )


class BoundsCompute(_Section):
    """Evaluate Theorem 1 at each point (printed and corrected variants)."""

    derive: bool = Field(True, description="Derive the constants from the plant, cost and perception (--derive).")


class ComputeSpec(_Section):
    """What each point computes; null switches a part off."""

    simulate: SimulateCompute | None = Field(default_factory=SimulateCompute, description="Closed-loop simulation.")
    bounds: BoundsCompute | None = Field(default_factory=BoundsCompute, description="Theorem 1.")

    @model_validator(mode="after")
    def _something(self) -> "ComputeSpec":
        if self.simulate is None and self.bounds is None:
            raise ValueError("nothing to compute: enable simulate or bounds")
        return self


class SweepSpec(_Section):
    """A sweep file: base experiment, overrides, axes, sampling mode and compute settings."""

    name: str = Field("sweep", description="Name of the study.")
    base: str | None = Field(None, description="Base experiment file, relative to the sweep file; null: defaults.")
    set: dict[str, Any] = Field(default_factory=dict, description="Overrides of the base: config.path: value.")
    axes: dict[str, Any] = Field(..., min_length=1, description="config.path: list | {linspace|logspace|range|...}.")
    mode: Literal["grid", "random"] = Field("grid", description="grid: every combination; random: samples draws.")
    samples: int | None = Field(None, ge=1, description="random: number of points.")
    seed: int = Field(0, ge=0, description="random: seed of the draws.")
    compute: ComputeSpec = Field(default_factory=ComputeSpec, description="What each point computes.")

    @model_validator(mode="after")
    def _mode(self) -> "SweepSpec":
        if self.mode == "random" and self.samples is None:
            raise ValueError("mode random needs samples: N")
        if self.mode == "grid" and self.samples is not None:
            raise ValueError("samples is for mode random; remove it or set mode: random")
        return self


# --------------------------------------------------------------------------- axes


@dataclass(frozen=True)
class Axis:
    """One axis: a config path and either grid values or a random-draw law.

    ``kind`` is ``list``, ``linspace``, ``logspace``, ``range``, ``uniform`` or
    ``loguniform``; ``params`` holds its arguments; ``values`` the grid values (empty
    for the continuous laws, which only random mode accepts).
    """

    path: str
    parts: tuple[str | int, ...]
    kind: str
    params: tuple[Any, ...]
    values: tuple[Any, ...]

    def draw(self, rng: np.random.Generator, n: int) -> list[Any]:
        """``n`` random values of this axis (random mode)."""
        if self.kind == "list":
            idx = rng.integers(0, len(self.values), n)
            return [self.values[i] for i in idx]
        if self.kind == "range":
            lo, hi, step = self.params
            count = len(range(lo, hi, step))
            return [lo + step * int(i) for i in rng.integers(0, count, n)]
        a, b = float(self.params[0]), float(self.params[1])
        if self.kind in ("linspace", "uniform"):
            return [float(v) for v in rng.uniform(a, b, n)]
        return [float(v) for v in np.exp(rng.uniform(math.log(a), math.log(b), n))]


def parse_axis(path: str, raw: Any, mode: str) -> Axis:
    """Parse one axis value; raises ValueError with a user-facing message."""
    from percopt_cli.core.config import _split_path  # the same dotted-path grammar as --set

    parts = tuple(_split_path(path))
    if isinstance(raw, list):
        if not raw:
            raise ValueError("an axis needs at least one value")
        return Axis(path, parts, "list", (), tuple(raw))
    if not isinstance(raw, dict) or len(raw) != 1:
        raise ValueError(
            "expected a list of values or one of {linspace: [a, b, n]}, {logspace: [a, b, n]}, "
            "{range: n | [start, stop(, step)]}, {uniform: [a, b]}, {loguniform: [a, b]}"
        )
    (kind, arg), = raw.items()
    if kind in ("linspace", "logspace"):
        return _spaced_axis(path, parts, kind, arg)
    if kind == "range":
        return _range_axis(path, parts, arg)
    if kind in ("uniform", "loguniform"):
        return _law_axis(path, parts, kind, arg, mode)
    raise ValueError(
        f"unknown axis form {kind!r}; expected linspace, logspace, range, uniform, loguniform or a list"
    )


def _spaced_axis(path: str, parts: tuple[str | int, ...], kind: str, arg: Any) -> Axis:
    """``{linspace: [a, b, n]}`` (numpy.linspace) or ``{logspace: [a, b, n]}`` (numpy.geomspace)."""
    if not (isinstance(arg, list) and len(arg) == 3 and all(is_number(v) for v in arg)
            and float(arg[2]).is_integer() and arg[2] >= 1):
        raise ValueError(f"{kind} takes [a, b, n] with numbers a, b and an integer n >= 1 (got {arg!r})")
    a, b, n = float(arg[0]), float(arg[1]), int(arg[2])
    if kind == "logspace":
        if a <= 0 or b <= 0:
            raise ValueError(f"logspace takes the end values (not exponents) and they must be > 0 (got [{a}, {b}])")
        values = np.geomspace(a, b, n)
    else:
        values = np.linspace(a, b, n)
    return Axis(path, parts, kind, (a, b, n), tuple(float(v) for v in values))


def _range_axis(path: str, parts: tuple[str | int, ...], arg: Any) -> Axis:
    """``{range: n}`` or ``{range: [start, stop(, step)]}``: Python's range of integers."""
    spec = [arg] if not isinstance(arg, list) else arg
    if not (1 <= len(spec) <= 3 and all(isinstance(v, int) and not isinstance(v, bool) for v in spec)):
        raise ValueError(f"range takes n or [start, stop] or [start, stop, step] with integers (got {arg!r})")
    lo, hi, step = (0, spec[0], 1) if len(spec) == 1 else (spec[0], spec[1], spec[2] if len(spec) == 3 else 1)
    if step == 0 or not range(lo, hi, step):
        raise ValueError(f"range {arg!r} is empty")
    return Axis(path, parts, "range", (lo, hi, step), tuple(range(lo, hi, step)))


def _law_axis(path: str, parts: tuple[str | int, ...], kind: str, arg: Any, mode: str) -> Axis:
    """``{uniform: [a, b]}`` or ``{loguniform: [a, b]}``: a random-draw law (random mode only)."""
    if not (isinstance(arg, list) and len(arg) == 2 and all(is_number(v) for v in arg)):
        raise ValueError(f"{kind} takes [a, b] with numbers (got {arg!r})")
    a, b = float(arg[0]), float(arg[1])
    if not a < b:
        raise ValueError(f"{kind} needs a < b (got [{a}, {b}])")
    if kind == "loguniform" and a <= 0:
        raise ValueError(f"loguniform needs 0 < a < b (got [{a}, {b}])")
    if mode == "grid":
        raise ValueError(f"{kind} is a random-draw law: use it with mode: random, or linspace/logspace for a grid")
    return Axis(path, parts, kind, (a, b), ())


def is_number(v: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_path(data: Any, parts: tuple[str | int, ...]) -> str | None:
    """None when ``parts`` names an existing value in the resolved config, else why not."""
    node = data
    where = ""
    for part in parts:
        if isinstance(part, int):
            if not isinstance(node, list):
                return f"{where or '(top level)'} is not a list"
            if part >= len(node):
                return f"{where}[{part}] is out of range ({where} has {len(node)} items)"
            node = node[part]
            where += f"[{part}]"
        else:
            if not isinstance(node, dict):
                return f"{where or '(top level)'} is not a section"
            if part not in node:
                keys = ", ".join(sorted(node))
                return f"'{part}' is not a key of {where or 'the config'} (keys: {keys})"
            node = node[part]
            where += ("." if where else "") + part
    return None


def expand_axes(axes: list[Axis], mode: str, samples: int | None, seed: int) -> list[dict[str, Any]]:
    """The points' axis values, in point-index order.

    grid: the Cartesian product, the first axis varying slowest; random: ``samples``
    draws, each axis from its own stream of ``SeedSequence(seed)``.
    """
    if mode == "grid":
        return [dict(zip((a.path for a in axes), combo)) for combo in itertools.product(*(a.values for a in axes))]
    streams = np.random.SeedSequence(seed).spawn(len(axes))
    columns = [a.draw(np.random.default_rng(s), int(samples or 0)) for a, s in zip(axes, streams)]
    return [dict(zip((a.path for a in axes), row)) for row in zip(*columns)]


# --------------------------------------------------------------------------- points and the plan


@dataclass(frozen=True)
class Point:
    """One point: its index, axis values, resolved config (plain data) and point hash."""

    index: int
    values: dict[str, Any]
    config: dict[str, Any]
    hash: str


@dataclass(frozen=True)
class SweepPlan:
    """A validated sweep: every point resolved, ready to run."""

    source: Path
    spec: SweepSpec
    axes: tuple[Axis, ...]
    points: tuple[Point, ...]
    compute: dict[str, Any]
    base_config: dict[str, Any]
    sweep_hash: str

    def identity(self) -> dict[str, Any]:
        """What ``spec.json`` records, and what ``--resume`` compares."""
        return {
            "format": FORMAT_VERSION,
            "percopt_version": __version__,
            "name": self.spec.name,
            "source": str(self.source),
            "sweep_hash": self.sweep_hash,
            "mode": self.spec.mode,
            "axes": [{"path": a.path, "kind": a.kind, "params": list(a.params), "values": list(a.values)}
                     for a in self.axes],
            "compute": self.compute,
            "points": len(self.points),
            "point_hashes": [p.hash for p in self.points],
        }


#: Config keys no point reads (the closed loop and Theorem 1 do not use them): left out of the
#: point hash, so editing them (or a new default there) keeps a sweep resumable.
UNHASHED_KEYS = ("name", "dataset", "train")


def _point_hash(config: dict[str, Any], compute: dict[str, Any]) -> str:
    """SHA-256 of the canonical JSON of ``{"config": config less UNHASHED_KEYS, "compute": compute}``."""
    used = {k: v for k, v in config.items() if k not in UNHASHED_KEYS}
    text = json.dumps({"config": used, "compute": compute}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def label(values: dict[str, Any]) -> str:
    """``path=value, ...``: how messages name a point."""
    return ", ".join(f"{k}={_fmt(v)}" for k, v in values.items())


def _fmt(v: Any) -> str:
    return f"{v:.6g}" if isinstance(v, float) else json.dumps(v) if not isinstance(v, str) else v


# --------------------------------------------------------------------------- load_sweep


def load_sweep(path: str | Path, overrides: list[str] | None = None, seed: int | None = None) -> SweepPlan:
    """Read and validate a sweep file and every one of its points.

    Parameters
    ----------
    path : the sweep YAML file.
    overrides : ``--set`` items applied to the base config after the file's ``set:``.
    seed : replaces the base config's seed (an axis over ``seed`` still wins).

    Raises
    ------
    ConfigError
        One line per problem: sweep-file keys, axes naming paths the config lacks, and
        every point whose values make the base config invalid (with the point's index
        and values), before anything runs.
    """
    path = Path(path)
    spec, lines = _read_spec(path)

    def where(*loc: Any) -> str:
        line = lines.get(tuple(loc))
        return f"{path}:{line}" if line else str(path)

    base = _base_config(path, spec, where, overrides, seed)
    axes = _parse_axes(spec, base, where)
    compute = _resolved_compute(spec.compute, path)
    points = _resolve_points(path, base, axes, expand_axes(axes, spec.mode, spec.samples, spec.seed), compute)
    _refuse_repeats(points, where)
    sweep_hash = hashlib.sha256(
        json.dumps({"axes": [a.path for a in axes], "points": [p.hash for p in points]}).encode()
    ).hexdigest()
    return SweepPlan(path, spec, tuple(axes), tuple(points), compute, base, sweep_hash)


def _read_spec(path: Path) -> tuple[SweepSpec, dict[tuple[Any, ...], int]]:
    """The validated sweep file and the line of each of its keys."""
    data, lines = read_yaml(path)
    if data is None:
        raise ConfigError(f"{path}: empty file; a sweep file names a base config, axes and what to compute "
                          "(configs/sweeps/*.yaml)")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}:1: a sweep file must be a mapping (got {type(data).__name__})")
    try:
        return SweepSpec.model_validate(data), lines
    except ValidationError as exc:
        raise ConfigError(*format_validation_error(exc, str(path), lines, model=SweepSpec)) from None


def _base_config(path: Path, spec: SweepSpec, where: Where, overrides: list[str] | None,
                 seed: int | None) -> dict[str, Any]:
    """The base config with the file's ``set:`` and the CLI's ``--set``, as plain data."""
    base_path = None
    if spec.base is not None:
        base_path = (path.parent / spec.base).resolve() if not Path(spec.base).is_absolute() else Path(spec.base)
        if not base_path.is_file():
            raise ConfigError(f"{where('base')}: base: {spec.base} not found (resolved to {base_path}); "
                              "give a path relative to the sweep file")
    set_items = [f"{k}={json.dumps(v)}" for k, v in spec.set.items()]
    try:
        base_cfg = load_config(base_path, set_items + list(overrides or []), seed)
    except ConfigError as exc:
        n_file = len(set_items)
        fixed = []
        for line in exc.problems:
            if line.startswith("--set") and n_file and not overrides:
                line = f"{where('set')}: set" + line[len("--set"):]
            fixed.append(line)
        raise ConfigError(*fixed) from None
    return config_to_dict(base_cfg)


def _parse_axes(spec: SweepSpec, base: dict[str, Any], where: Where) -> list[Axis]:
    """Every axis of the file, each on a path the base config has; one line per bad axis."""
    axes: list[Axis] = []
    problems: list[str] = []
    for key, raw in spec.axes.items():
        try:
            axis = parse_axis(key, raw, spec.mode)
        except ValueError as exc:
            problems.append(f"{where('axes', key)}: axes.{key}: {exc}")
            continue
        why = _check_path(base, axis.parts)
        if why is not None:
            problems.append(f"{where('axes', key)}: axes.{key}: no such config path: {why}")
            continue
        axes.append(axis)
    if problems:
        raise ConfigError(*problems)
    return axes


def _resolve_points(path: Path, base: dict[str, Any], axes: list[Axis], rows: list[dict[str, Any]],
                    compute: dict[str, Any]) -> list[Point]:
    """Each row of axis values applied to the base and validated; every invalid point is listed."""
    points: list[Point] = []
    bad: list[str] = []
    n_bad = n_listed = 0
    for index, values in enumerate(rows):
        cfg_data = copy.deepcopy(base)
        apply_overrides(cfg_data, [(a.path, list(a.parts), values[a.path]) for a in axes])
        try:
            cfg = ExperimentConfig.model_validate(cfg_data)
        except ValidationError as exc:
            n_bad += 1
            if len(bad) < MAX_LISTED_PROBLEMS:
                n_listed += 1
                bad += [f"{path}: point {index} ({label(values)}): {msg}" for msg in format_validation_error(exc, model=ExperimentConfig)]
            continue
        resolved = config_to_dict(cfg)
        points.append(Point(index, values, resolved, _point_hash(resolved, compute)))
    if bad:
        tail = [f"{path}: ... and {n_bad - n_listed} more invalid points"] if n_bad > n_listed else []
        raise ConfigError(*bad, *tail, f"{path}: {n_bad} of {len(rows)} points make the base config invalid; "
                          "narrow the axes")
    return points


def _refuse_repeats(points: list[Point], where: Where) -> None:
    seen: dict[str, int] = {}
    for p in points:
        if p.hash in seen:
            raise ConfigError(f"{where('axes')}: points {seen[p.hash]} and {p.index} resolve to the same config "
                              f"({label(p.values)}); remove the repeated axis value")
        seen[p.hash] = p.index


def _resolved_compute(c: ComputeSpec, source: Path) -> dict[str, Any]:
    """The compute settings as plain data, the model directory made absolute."""
    out = json.loads(c.model_dump_json())
    sim = out.get("simulate")
    if sim and sim.get("model"):
        model = Path(sim["model"])
        sim["model"] = str(model if model.is_absolute() else (source.parent / model).resolve())
    return out
