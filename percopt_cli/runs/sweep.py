"""Parameter studies over the closed loop: a sweep file, its points, executors, results.

A sweep file names a base experiment, axes over config paths and what to compute at
each point. :func:`load_sweep` validates the file and *every* point before anything
runs and returns a :class:`SweepPlan`; :func:`run_sweep` evaluates the points on an
executor (sequential, a local process pool, a Dask ``LocalCluster`` or an existing Dask
scheduler), streams one JSON line per finished point to ``results.jsonl`` and, when all
points have a row, writes ``results.csv`` and the figures and renames the directory
onto its target.

Each point is a pure function of its resolved config and the compute settings
(:func:`evaluate_point`), so the rows do not depend on the executor, the number of
workers or the completion order. A point is identified by its *point hash*, the SHA-256
of the canonical JSON of ``{"config": resolved config, "compute": compute settings}``.

While running, the output lives in the sibling ``.NAME.partial-sweep`` (the name marks
it as incomplete); ``--resume`` finds it there (or in a complete ``NAME``) and runs
only the points without an ``ok`` row.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import hashlib
import io
import itertools
import json
import math
import os
import shutil
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from percopt_cli import __version__
from percopt_cli.core.atomic import PARTIAL_TAG, atomic_file, check_output_path, output_lock, sigterm_as_interrupt
from percopt_cli.core.config import (
    ExperimentConfig,
    apply_overrides,
    config_to_dict,
    format_validation_error,
    load_config,
    read_yaml,
)
from percopt_cli.core.errors import ArgumentError, ConfigError, DataError, PercoptError
from percopt_cli.runs import dask_peer

__all__ = [
    "SweepSpec",
    "Axis",
    "Point",
    "SweepPlan",
    "SweepOutcome",
    "load_sweep",
    "expand_axes",
    "evaluate_point",
    "parse_scheduler",
    "open_executor",
    "check_target",
    "prepare_output",
    "run_sweep",
    "read_results",
    "write_csv",
    "SCHEDULERS",
    "METRIC_COLUMNS",
    "BOUND_VARIANTS",
]

FORMAT_VERSION = 1
PARTIAL_SUFFIX = PARTIAL_TAG + "sweep"
MAX_LISTED_PROBLEMS = 50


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


def _parse_axis(path: str, raw: Any, mode: str) -> Axis:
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
        if not (isinstance(arg, list) and len(arg) == 3 and all(_is_number(v) for v in arg)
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
    if kind == "range":
        spec = [arg] if not isinstance(arg, list) else arg
        if not (1 <= len(spec) <= 3 and all(isinstance(v, int) and not isinstance(v, bool) for v in spec)):
            raise ValueError(f"range takes n or [start, stop] or [start, stop, step] with integers (got {arg!r})")
        lo, hi, step = (0, spec[0], 1) if len(spec) == 1 else (spec[0], spec[1], spec[2] if len(spec) == 3 else 1)
        if step == 0 or not range(lo, hi, step):
            raise ValueError(f"range {arg!r} is empty")
        return Axis(path, parts, "range", (lo, hi, step), tuple(range(lo, hi, step)))
    if kind in ("uniform", "loguniform"):
        if not (isinstance(arg, list) and len(arg) == 2 and all(_is_number(v) for v in arg)):
            raise ValueError(f"{kind} takes [a, b] with numbers (got {arg!r})")
        a, b = float(arg[0]), float(arg[1])
        if not a < b:
            raise ValueError(f"{kind} needs a < b (got [{a}, {b}])")
        if kind == "loguniform" and a <= 0:
            raise ValueError(f"loguniform needs 0 < a < b (got [{a}, {b}])")
        if mode == "grid":
            raise ValueError(f"{kind} is a random-draw law: use it with mode: random, or linspace/logspace for a grid")
        return Axis(path, parts, kind, (a, b), ())
    raise ValueError(
        f"unknown axis form {kind!r}; expected linspace, logspace, range, uniform, loguniform or a list"
    )


def _is_number(v: Any) -> bool:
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


def _label(values: dict[str, Any]) -> str:
    return ", ".join(f"{k}={_fmt(v)}" for k, v in values.items())


def _tick(v: Any) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def _fmt(v: Any) -> str:
    return f"{v:.6g}" if isinstance(v, float) else json.dumps(v) if not isinstance(v, str) else v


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
    data, lines = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(f"{path}:1: a sweep file must be a mapping (got {type(data).__name__})")
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(*format_validation_error(exc, str(path), lines)) from None

    def where(*loc: Any) -> str:
        line = lines.get(tuple(loc))
        return f"{path}:{line}" if line else str(path)

    # The base config with the file's set: and the CLI's --set.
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
    base = config_to_dict(base_cfg)

    axes: list[Axis] = []
    problems: list[str] = []
    for key, raw in spec.axes.items():
        try:
            axis = _parse_axis(key, raw, spec.mode)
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

    compute = _resolved_compute(spec.compute, path)
    rows = expand_axes(axes, spec.mode, spec.samples, spec.seed)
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
                bad += [f"{path}: point {index} ({_label(values)}): {msg}" for msg in format_validation_error(exc)]
            continue
        resolved = config_to_dict(cfg)
        points.append(Point(index, values, resolved, _point_hash(resolved, compute)))
    if bad:
        tail = [f"{path}: ... and {n_bad - n_listed} more invalid points"] if n_bad > n_listed else []
        raise ConfigError(*bad, *tail, f"{path}: {n_bad} of {len(rows)} points make the base config invalid; "
                          "narrow the axes")
    seen: dict[str, int] = {}
    for p in points:
        if p.hash in seen:
            raise ConfigError(f"{where('axes')}: points {seen[p.hash]} and {p.index} resolve to the same config "
                              f"({_label(p.values)}); remove the repeated axis value")
        seen[p.hash] = p.index
    sweep_hash = hashlib.sha256(
        json.dumps({"axes": [a.path for a in axes], "points": [p.hash for p in points]}).encode()
    ).hexdigest()
    return SweepPlan(path, spec, tuple(axes), tuple(points), compute, base, sweep_hash)


def _resolved_compute(c: ComputeSpec, source: Path) -> dict[str, Any]:
    out = json.loads(c.model_dump_json())
    sim = out.get("simulate")
    if sim and sim.get("model"):
        model = Path(sim["model"])
        sim["model"] = str(model if model.is_absolute() else (source.parent / model).resolve())
    return out


# --------------------------------------------------------------------------- the point function

#: Empirical columns of results.csv, from the simulated perception loop.
METRIC_COLUMNS = (
    "z_tail",        # mean |z_k| over episodes and the last half of the samples (the tracking error)
    "z_final_mean",  # mean over episodes of |z_K|
    "z_final_max",   # max over episodes of |z_K|
    "z_max",         # max over episodes and samples of |z_k|
    "r_err_tail",    # mean |r_k - r*_k| over episodes and the last half of the samples
    "diverged",      # episodes whose status is not 'ok'
    "faults",        # skipped steps (estimate outside the inflated free space), all episodes
    "episodes",
)

BOUND_VARIANTS = ("printed", "corrected")
#: Per variant v: certified_v, rho_M1_v, radius_v (asymptotic radius), ratio_v (max simulated/bound).
BOUND_FIELDS = ("certified", "rho_M1", "radius", "ratio")


def _finite_or_none(v: Any) -> Any:
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if math.isfinite(v) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def trajectory_metrics(z_norm: np.ndarray, r_err: np.ndarray, alive: np.ndarray, fault: np.ndarray,
                       status: Iterable[str]) -> dict[str, Any]:
    """The empirical metrics of :data:`METRIC_COLUMNS` from a Trajectory's arrays.

    The tail is samples ``k >= K/2`` where the episode is still alive; a diverged
    episode contributes its alive samples only (and is counted in ``diverged``).
    """
    z = np.asarray(z_norm, dtype=np.float64)
    r = np.asarray(r_err, dtype=np.float64)
    live = np.asarray(alive, dtype=bool) & np.isfinite(z)
    k_total = z.shape[1]
    tail = live.copy()
    tail[:, : k_total // 2] = False
    zl = np.where(live, z, np.nan)
    with np.errstate(invalid="ignore"), warnings_off():
        return {
            "z_tail": float(z[tail].mean()) if tail.any() else math.nan,
            "z_final_mean": float(np.nanmean(zl[:, -1])) if live[:, -1].any() else math.nan,
            "z_final_max": float(np.nanmax(zl[:, -1])) if live[:, -1].any() else math.nan,
            "z_max": float(np.nanmax(zl)) if live.any() else math.nan,
            "r_err_tail": float(r[tail & np.isfinite(r)].mean()) if (tail & np.isfinite(r)).any() else math.nan,
            "diverged": int(sum(1 for s in status if s != "ok")),
            "faults": int(np.asarray(fault, dtype=bool).sum()),
            "episodes": int(z.shape[0]),
        }


@contextlib.contextmanager
def warnings_off() -> Iterator[None]:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def _simulate_point(cfg: ExperimentConfig, sim: dict[str, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    from percopt_cli.runs import simulate as simulate_mod
    from percopt_cli.runs.experiment import Experiment

    model = Path(sim["model"]) if sim.get("model") else None
    exp = Experiment.from_config(cfg, model_dir=model)
    traj = simulate_mod.simulate(exp, episodes=sim.get("episodes"), keep_images=0, keep_dense=False)
    metrics = trajectory_metrics(traj.z_norm, traj.r_err, traj.alive, traj.fault, traj.status)
    return metrics, {"z_norm": np.asarray(traj.z_norm, dtype=np.float64), "u_star": np.asarray(traj.u_star)}


def _bounds_point(cfg: ExperimentConfig, bnd: dict[str, Any], log: dict[str, np.ndarray] | None,
                  model: str | None) -> dict[str, Any]:
    """Theorem 1 for both variants: verdict, rho(M1), asymptotic radius, max simulated/bound.

    With a simulation at the point, its ``u*`` and ``|z_k|`` feed the derivation (measured
    drift and ``|z_0|``, as ``percopt bounds --derive --log``) and the bound sequence is
    compared with every simulated sample.
    """
    from percopt_cli.control import bounds as bounds_mod

    k = cfg.bounds.k if log is None else max(cfg.bounds.k, log["z_norm"].shape[1] - 1)
    from percopt_cli.control.loop import ControlLoop

    inp = bounds_mod.resolve_inputs(ControlLoop.from_config(cfg), cfg.bounds, cfg.perception,
                                    derive=bool(bnd.get("derive", True)), model_dir=Path(model) if model else None,
                                    log=log)
    rep = bounds_mod.compute_report(inp, variant="all", k=k)
    out: dict[str, Any] = {}
    for variant in BOUND_VARIANTS:
        v = rep.variants[variant]
        out[f"certified_{variant}"] = bool(v.certified)
        out[f"rho_M1_{variant}"] = math.nan if v.rho is None else float(v.rho)
        out[f"radius_{variant}"] = float(v.asymptotic) if v.certified and v.asymptotic is not None else math.inf
        ratio = math.nan
        if log is not None and v.certified and v.bound is not None:
            ratio = bounds_mod.compare_with_log(variant, np.asarray(v.bound), log["z_norm"]).max_ratio
        out[f"ratio_{variant}"] = ratio
    return out


def evaluate_point(task: dict[str, Any]) -> dict[str, Any]:
    """Evaluate one sweep point: a pure function of its resolved config and compute settings.

    Parameters
    ----------
    task : ``{"index", "hash", "values", "config", "compute"}`` as built by :func:`run_sweep`.

    Returns
    -------
    dict
        The point's row: ``index``, ``hash``, ``values``, ``status`` (``ok`` or
        ``error``), ``error`` (one line, or null), ``metrics`` (see
        :data:`METRIC_COLUMNS`), ``bounds`` (per variant: certified, rho(M1),
        asymptotic radius, max over samples of ``|z_k| / bound_k``) and ``seconds``.
        A failure never raises: it becomes a row with ``status: error``.
    """
    t0 = time.perf_counter()
    row: dict[str, Any] = {
        "index": task["index"], "hash": task["hash"], "values": task["values"],
        "status": "ok", "error": None, "metrics": {}, "bounds": {},
    }
    compute = task["compute"]
    try:
        cfg = ExperimentConfig.model_validate(task["config"])
        log = None
        if compute.get("simulate") is not None:
            row["metrics"], log = _simulate_point(cfg, compute["simulate"])
        if compute.get("bounds") is not None:
            model = (compute.get("simulate") or {}).get("model")
            row["bounds"] = _bounds_point(cfg, compute["bounds"], log, model)
    except PercoptError as exc:
        row.update(status="error", error="; ".join(exc.problems))
    except Exception as exc:  # noqa: BLE001 - a failing point is a row, never a crash of the sweep
        tb = traceback.extract_tb(exc.__traceback__)
        at = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        row.update(status="error", error=f"{type(exc).__name__}: {exc}{at}".replace("\n", " "))
    row["metrics"] = {k: _finite_or_none(v) for k, v in row["metrics"].items()}
    row["bounds"] = {k: _finite_or_none(v) for k, v in row["bounds"].items()}
    row["seconds"] = round(time.perf_counter() - t0, 6)
    return row


# --------------------------------------------------------------------------- executors


@dataclass(frozen=True)
class SchedulerSpec:
    """Parsed ``--scheduler``: kind (a key of :data:`SCHEDULERS`), workers, address."""

    kind: str
    workers: int | None = None
    address: str | None = None

    def describe(self) -> str:
        if self.kind == "dask-local":
            return f"Dask LocalCluster with {self.workers} workers"
        if self.kind == "dask":
            return f"Dask scheduler {self.address}"
        if self.kind == "local":
            return f"local process pool with {self.workers or os.cpu_count() or 1} workers"
        return "sequential (this process)"


def parse_scheduler(text: str, workers: int | None = None) -> SchedulerSpec:
    """``local`` | ``local:N`` | ``tcp://HOST:PORT`` | ``sequential`` -> :class:`SchedulerSpec`.

    ``workers`` sizes the local process pool (default: the number of cores).
    """
    t = text.strip()
    if t == "local":
        return SchedulerSpec("local", workers)
    if t == "sequential":
        return SchedulerSpec("sequential")
    if t.startswith("local:"):
        n = t[len("local:"):]
        if not n.isdigit() or int(n) < 1:
            raise ArgumentError(f"--scheduler {text}: local:N needs a worker count N >= 1 (e.g. local:4)")
        return SchedulerSpec("dask-local", int(n))
    if t.startswith(("tcp://", "tls://", "ws://", "wss://", "inproc://")):
        rest = t.split("://", 1)[1]
        if not rest or (t.startswith(("tcp://", "tls://")) and ":" not in rest):
            raise ArgumentError(f"--scheduler {text}: expected tcp://HOST:PORT (the Dask scheduler's address)")
        return SchedulerSpec("dask", address=t)
    raise ArgumentError(
        f"--scheduler {text}: unknown scheduler; expected local, local:N (Dask LocalCluster), "
        "tcp://HOST:PORT (an existing Dask scheduler) or sequential"
    )


PointFn = Callable[[dict[str, Any]], dict[str, Any]]


def _error_row(task: dict[str, Any], message: str) -> dict[str, Any]:
    return {"index": task["index"], "hash": task["hash"], "values": task["values"], "status": "error",
            "error": message.replace("\n", " "), "metrics": {}, "bounds": {}, "seconds": 0.0}


def _checked(row: Any, task: dict[str, Any]) -> dict[str, Any]:
    """The row a worker returned for ``task``, or an error row when it is not one (garbage, another point's)."""
    ok = (isinstance(row, dict) and row.get("hash") == task["hash"] and row.get("index") == task["index"]
          and row.get("status") in ("ok", "error") and isinstance(row.get("metrics", {}), dict))
    if ok:
        try:
            _json_line(row)
        except (TypeError, ValueError):
            ok = False
    return row if ok else _error_row(task, f"the worker returned {type(row).__name__} {str(row)[:80]!r}, "
                                           "not this point's row")


class SequentialExecutor:
    """Every point in this process, one after the other (the reference for the others)."""

    def __init__(self, spec: SchedulerSpec, connect_timeout: float = 10.0) -> None:
        self.spec = spec

    def run(self, fn: PointFn, tasks: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
        for task in tasks:
            try:
                row = fn(task)
            except Exception as exc:  # noqa: BLE001 - as the pools do: a raising point function is a failed row
                row = _error_row(task, f"{type(exc).__name__}: {exc}")
            yield _checked(row, task)

    def close(self, abort: bool = False) -> None:
        pass


_ONE_THREAD = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


@contextlib.contextmanager
def _env(values: dict[str, str]) -> Iterator[None]:
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class LocalPoolExecutor:
    """A ``concurrent.futures.ProcessPoolExecutor`` over ``workers`` processes (default: all cores)."""

    def __init__(self, spec: SchedulerSpec, connect_timeout: float = 10.0) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures.process import BrokenProcessPool

        self.spec = spec
        n = spec.workers or os.cpu_count() or 1
        # forkserver: workers are forked from a clean server that has imported percopt once,
        # not from this process (whose threads, e.g. the progress bar's, must not be forked).
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["percopt_cli.runs.sweep", "percopt_cli.runs.simulate", "percopt_cli.control.bounds"])
        with _env(_ONE_THREAD):  # one BLAS thread per worker process, like Dask's nanny
            self.pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx)
            # Start every worker now (as a Dask cluster does), so a broken start fails before any output.
            try:
                for f in [self.pool.submit(os.getpid) for _ in range(n)]:
                    f.result()
            except BrokenProcessPool:
                self.pool.shutdown(wait=False, cancel_futures=True)
                raise PercoptError(
                    "--scheduler local: the process pool's workers died while starting; a script that runs a "
                    "sweep must guard its main code with `if __name__ == '__main__':`"
                ) from None

    def run(self, fn: PointFn, tasks: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        futures = {self.pool.submit(fn, t): t for t in tasks}
        for fut in as_completed(futures):
            try:
                row = fut.result()
            except BrokenProcessPool as exc:
                row = _error_row(futures[fut], f"worker process died ({type(exc).__name__}); rerun with --resume")
            except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable result
                row = _error_row(futures[fut], f"{type(exc).__name__}: {exc}")
            yield _checked(row, futures[fut])

    def close(self, abort: bool = False) -> None:
        if self.pool is None:
            return
        if abort:  # interrupted: do not wait for the points in flight
            for proc in list(getattr(self.pool, "_processes", {}).values()):
                with contextlib.suppress(Exception):
                    proc.terminate()
        self.pool.shutdown(wait=not abort, cancel_futures=True)
        self.pool = None


def _preload() -> None:
    """Import what a point needs once per worker, before timing starts (the pool's forkserver
    preloads the same modules), so no point pays the imports."""
    import importlib

    for name in ("percopt_cli.runs.sweep", "percopt_cli.runs.simulate", "percopt_cli.control.bounds"):
        importlib.import_module(name)


#: Finished Dask futures are forgotten on the cluster in batches of this many (one message per
#: batch): the rows are a few kB each, and releasing them one by one cost a message per point.
_RELEASE_BATCH = 32


class DaskExecutor:
    """A Dask ``LocalCluster`` started here (``local:N``) or an existing scheduler (``tcp://``).

    Connecting happens in the constructor, so an unreachable address fails (within
    ``connect_timeout`` seconds) before any output exists.
    """

    def __init__(self, spec: SchedulerSpec, connect_timeout: float = 10.0) -> None:
        import logging

        from distributed import Client, LocalCluster

        for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker"):
            logging.getLogger(name).setLevel(logging.ERROR)
        self.spec = spec
        self.cluster = None
        if spec.kind == "dask-local":
            import dask

            # The worker's statistical profiler samples every running thread's stack every
            # 10 ms while holding the GIL: for CPU-bound Python points that is pure overhead.
            # The event loop's tick and the monitors wake it up less often too.
            quiet = {"distributed.worker.profile.enabled": False,
                     "distributed.admin.tick.interval": "1s",
                     "distributed.admin.system-monitor.interval": "5s",
                     "distributed.worker.memory.monitor-interval": "1s"}
            with dask.config.set(quiet), _env(_ONE_THREAD):
                self.cluster = LocalCluster(n_workers=spec.workers, threads_per_worker=1, processes=True,
                                            dashboard_address=None)
            # direct_to_workers: the client fetches each row from the worker that holds it,
            # instead of asking the scheduler to fetch and relay it (two messages fewer per
            # point in this process; measured about 1-2% of the run on 2 cores).
            self.client = Client(self.cluster, direct_to_workers=True)
            self.client.run(_preload)
            return
        # Every failure of the handshake (refused, silent, garbage, a huge frame length, TLS)
        # is one line naming the address, within connect_timeout (runs/dask_peer.py).
        self.client = dask_peer.connect(spec.address, connect_timeout)
        try:
            self.client.wait_for_workers(1, timeout=connect_timeout)
        except Exception:  # noqa: BLE001 - a timeout, or the scheduler went away
            self.client.close()
            raise ArgumentError(
                f"--scheduler {spec.address}: the scheduler has no workers after {connect_timeout:g} s; "
                "start some with `dask worker ADDRESS` in an environment where percopt is installed"
            ) from None
        self.client.run(_preload)

    def run(self, fn: PointFn, tasks: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
        from distributed import as_completed

        # On 2 cores every message the scheduler, the client and the workers' event loops
        # handle takes CPU from the points. Per point this loop used to do a submit, a
        # blocking fut.result(), a fut.release() and, at the end, a blocking fut.cancel():
        # the main process's event loop spent 0.35-0.47 s of CPU per 64 points, the workers'
        # loops 0.26-0.29 s, and the points were preempted 1400 times (measured with psutil
        # and getrusage). As below: 0.18-0.25 s, 0.16-0.23 s, 870 times, and a run 2-7%
        # shorter than the old loop's in the same paired repeats.
        keys = [f"percopt-point-{t['index']}-{t['hash'][:16]}" for t in tasks]
        by_key = dict(zip(keys, tasks))
        # One graph update for all the points (client.map), not one scheduler message per
        # point; the scheduler still queues them and hands them to the workers one by one.
        futures = self.client.map(fn, tasks, key=keys, pure=False)
        finished: list[Any] = []
        try:
            # with_results: the client's event loop fetches each row as its task finishes,
            # instead of a blocking round trip from this thread per future (fut.result()).
            for fut, result in as_completed(futures, with_results=True, raise_errors=False):
                if fut.status == "finished":
                    row = _checked(result, by_key[fut.key])
                else:  # an exception in the point function, a lost worker (KilledWorker), ...
                    exc = result[1] if isinstance(result, tuple) and len(result) == 3 else result
                    row = _error_row(by_key[fut.key], f"{type(exc).__name__}: {exc}")
                finished.append(fut)
                if len(finished) >= _RELEASE_BATCH:
                    self._forget(finished)
                    finished = []
                yield row
        finally:
            # Cancels what has not run (interrupted) and forgets the rest: one message in all.
            self._forget(futures)

    def _forget(self, futures: list[Any]) -> None:
        """Drop the futures' results on the cluster in one message (``client.cancel`` of a
        finished future forgets it); per-future ``release()`` costs a message per point."""
        with contextlib.suppress(Exception):
            self.client.cancel(futures)

    def close(self, abort: bool = False) -> None:
        with contextlib.suppress(Exception):
            self.client.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()


#: --scheduler kinds -> executor classes: ``cls(spec, connect_timeout)``, ``.run(fn, tasks)`` yields
#: one row per task as it finishes, ``.close(abort=False)``.
SCHEDULERS: dict[str, type] = {
    "sequential": SequentialExecutor,
    "local": LocalPoolExecutor,
    "dask-local": DaskExecutor,
    "dask": DaskExecutor,
}


@contextlib.contextmanager
def open_executor(spec: SchedulerSpec, connect_timeout: float = 10.0) -> Iterator[Any]:
    """Start (or connect to) the executor ``spec`` names; closed when the block ends.

    Raises
    ------
    ArgumentError
        A ``tcp://`` scheduler that cannot be reached, or has no worker, within
        ``connect_timeout`` seconds.
    """
    ex = SCHEDULERS[spec.kind](spec, connect_timeout)
    try:
        yield ex
    except BaseException:
        ex.close(abort=True)
        raise
    ex.close()


# --------------------------------------------------------------------------- output directory


def partial_dir(target: Path) -> Path:
    """The fixed sibling where a sweep into ``target`` runs (found again by --resume)."""
    target = Path(target)
    return target.with_name(f".{target.name}{PARTIAL_SUFFIX}")


def read_results(path: Path) -> list[dict[str, Any]]:
    """The rows of a results.jsonl; a torn last line (a killed writer) is skipped."""
    rows = []
    if not path.exists():
        return rows
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            if not line.endswith("\n"):
                break  # torn write
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(row, dict) and "hash" in row and "status" in row:
                rows.append(row)
    return rows


@dataclass(frozen=True)
class Prepared:
    """An output directory ready for :func:`run_sweep`: the partial dir and what is done."""

    target: Path
    work: Path
    done: dict[str, dict[str, Any]]
    pending: tuple[Point, ...]
    resumed_from: Path | None


def _read_identity(d: Path) -> dict[str, Any] | None:
    f = d / "spec.json"
    if not f.exists():
        return None
    try:
        return json.loads(f.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def check_target(plan: SweepPlan, target: Path, resume: bool = False, force: bool = False) -> Path | None:
    """Check the output path of a sweep without touching it; returns the directory to resume from.

    Raises
    ------
    ArgumentError
        The target exists (without --resume/--force), a partial sweep exists (without
        --resume/--force), or the directory holds a different sweep.
    """
    target = Path(target)
    work = partial_dir(target)
    if resume and force:
        raise ArgumentError("--resume and --force contradict each other: --resume keeps the finished points, "
                            "--force starts over; pass one")
    source: Path | None = None
    if resume:
        if work.is_dir():
            source = work
        elif target.is_dir():
            source = target
        elif target.exists():
            raise ArgumentError(f"{target}: is a file, not a sweep directory; choose another --out")
        if source is not None:
            ident = _read_identity(source)
            if ident is None:
                raise ArgumentError(f"{source}: is not a percopt sweep directory (no readable spec.json); "
                                    "choose another --out or pass --force to replace it")
            if ident.get("sweep_hash") != plan.sweep_hash:
                raise ArgumentError(
                    f"{source}: holds a different sweep ({ident.get('name')!r}, {ident.get('points')} points, "
                    f"hash {str(ident.get('sweep_hash'))[:12]} vs {plan.sweep_hash[:12]}: the base config, axes or "
                    "compute settings differ); choose another --out or pass --force to replace it"
                )
    else:
        check_output_path(target, force, "output directory")
        if work.exists() and not force:
            raise ArgumentError(f"{work}: an unfinished sweep into {target} is there; pass --resume to continue it "
                                "or --force to start over")
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise ArgumentError(f"{target}: parent directory {parent} does not exist")
    return source


def prepare_output(plan: SweepPlan, target: Path, resume: bool = False, force: bool = False) -> Prepared:
    """Create (or reopen with ``resume``) the partial output directory of a sweep.

    Raises
    ------
    ArgumentError
        As :func:`check_target`, or another sweep is writing to the same directory.
    """
    target = Path(target)
    work = partial_dir(target)
    source = check_target(plan, target, resume, force)
    if source != work:
        if work.exists():
            shutil.rmtree(work)
        work.mkdir()
    _lock(target, work)
    done: dict[str, dict[str, Any]] = {}
    if source is not None:
        wanted = {p.hash for p in plan.points}
        for row in read_results(source / "results.jsonl"):
            if row["hash"] in wanted and row["status"] == "ok":
                done[row["hash"]] = row
    # (Re)write the identity and the kept rows; failed rows are dropped and retried.
    with atomic_file(work / "spec.json") as tmp:
        tmp.write_text(json.dumps(plan.identity(), indent=1) + "\n", encoding="utf-8")
    kept = sorted(done.values(), key=lambda r: r["index"])
    with atomic_file(work / "results.jsonl") as tmp:
        tmp.write_text("".join(_json_line(r) for r in kept), encoding="utf-8")
    with atomic_file(work / "base.json") as tmp:
        tmp.write_text(json.dumps(plan.base_config, indent=1) + "\n", encoding="utf-8")
    pending = tuple(p for p in plan.points if p.hash not in done)
    return Prepared(target, work, done, pending, source)


_LOCKS: dict[str, Any] = {}


def _lock(target: Path, work: Path) -> None:
    """Hold ``target``'s output lock (core/atomic.py: one writer, beside the target) until :func:`_unlock`."""
    stack = contextlib.ExitStack()
    stack.enter_context(output_lock(target))  # re-entrant: the CLI took it before check_target
    _LOCKS[str(work)] = stack


def _unlock(work: Path) -> None:
    stack = _LOCKS.pop(str(work), None)
    if stack is not None:
        stack.close()


def _json_line(row: dict[str, Any]) -> str:
    return json.dumps(row, sort_keys=True, allow_nan=False) + "\n"


# --------------------------------------------------------------------------- running


@dataclass(frozen=True)
class SweepOutcome:
    """What a finished sweep wrote: directory, counts and the figure paths."""

    out: Path
    points: int
    computed: int
    skipped: int
    failed: int
    failures: tuple[str, ...] = ()
    figures: tuple[str, ...] = ()
    seconds: float = 0.0
    scheduler: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)


def _task(p: Point, compute: dict[str, Any]) -> dict[str, Any]:
    return {"index": p.index, "hash": p.hash, "values": p.values, "config": p.config, "compute": compute}


def run_sweep(
    plan: SweepPlan,
    prepared: Prepared,
    executor: Any,
    *,
    point_fn: PointFn = evaluate_point,
    progress: Callable[..., None] | None = None,
    figures: bool = True,
) -> SweepOutcome:
    """Evaluate the pending points, stream their rows, then finish the output directory.

    Parameters
    ----------
    plan, prepared : from :func:`load_sweep` and :func:`prepare_output`.
    executor : from :func:`open_executor`.
    point_fn : the point function (module-level, picklable); :func:`evaluate_point`.
    progress : called as ``progress(1, failed=n)`` after each finished point.
    figures : draw ``stability_map.png`` / ``sweep.png``.

    Notes
    -----
    Rows go to ``results.jsonl`` in completion order (append + flush). If the run is
    interrupted the directory keeps its ``.partial-sweep`` name (it never looks
    complete) and ``--resume`` continues it. A point that fails is a row with its error.
    """
    t0 = time.perf_counter()
    tasks = [_task(p, plan.compute) for p in prepared.pending]
    failed = 0
    failures: list[str] = []
    try:
        with sigterm_as_interrupt(), open(prepared.work / "results.jsonl", "a", encoding="utf-8") as fh:
            if tasks:
                for row in executor.run(point_fn, tasks):
                    fh.write(_json_line(row))
                    fh.flush()
                    if row["status"] != "ok":
                        failed += 1
                        failures.append(f"point {row['index']} ({_label(row['values'])}): {row['error']}")
                    if progress is not None:
                        progress(1, failed=failed)
        rows = _final_rows(plan, prepared.work)
        with atomic_file(prepared.work / "results.csv") as tmp:
            tmp.write_text(write_csv(plan, rows), encoding="utf-8", newline="")
        drawn: list[str] = []
        notes: list[str] = []
        if figures:
            drawn, notes = draw_figures(plan, rows, prepared.work)
        _finish(prepared)
    finally:
        _unlock(prepared.work)
    return SweepOutcome(
        out=prepared.target, points=len(plan.points), computed=len(tasks), skipped=len(prepared.done),
        failed=sum(1 for r in rows if r["status"] != "ok"), failures=tuple(failures), figures=tuple(drawn),
        seconds=time.perf_counter() - t0, scheduler=executor.spec.describe(), notes=tuple(notes),
    )


def _final_rows(plan: SweepPlan, work: Path) -> list[dict[str, Any]]:
    latest: dict[str, dict[str, Any]] = {}
    for row in read_results(work / "results.jsonl"):
        latest[row["hash"]] = row
    missing = [p.index for p in plan.points if p.hash not in latest]
    if missing:
        raise DataError(f"{work}/results.jsonl: points {missing[:10]} have no row; rerun with --resume")
    return [latest[p.hash] for p in plan.points]


def _finish(prepared: Prepared) -> None:
    target, work = prepared.target, prepared.work
    if target.exists() or target.is_symlink():
        old = target.with_name(f".{target.name}{PARTIAL_TAG}old-{os.getpid()}")
        os.replace(target, old)
        os.replace(work, target)
        if old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink(missing_ok=True)
    else:
        os.replace(work, target)


# --------------------------------------------------------------------------- results.csv


def csv_columns(plan: SweepPlan) -> list[str]:
    """Header of results.csv: index, axes, status, error, metrics, bounds per variant, hash."""
    cols = ["index"] + [a.path for a in plan.axes] + ["status", "error"]
    if plan.compute.get("simulate") is not None:
        cols += list(METRIC_COLUMNS)
    if plan.compute.get("bounds") is not None:
        cols += [f"{f}_{v}" for v in BOUND_VARIANTS for f in BOUND_FIELDS]
    return cols + ["hash"]


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=True)
    return str(v)


def write_csv(plan: SweepPlan, rows: list[dict[str, Any]]) -> str:
    """results.csv text: one row per point in index order; empty cells for missing values.

    Timings are left out (they are in results.jsonl), so the file is identical
    whichever executor produced it.
    """
    cols = csv_columns(plan)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for row in sorted(rows, key=lambda r: r["index"]):
        flat = {"index": row["index"], "status": row["status"], "error": row.get("error"), "hash": row["hash"]}
        flat.update(row.get("values", {}))
        flat.update(row.get("metrics", {}))
        flat.update(row.get("bounds", {}))
        w.writerow([_cell(flat.get(c)) for c in cols])
    return buf.getvalue()


# --------------------------------------------------------------------------- figures


def _study_axes(plan: SweepPlan) -> list[Axis]:
    """The axes a figure is drawn over: all but a ``seed`` axis (averaged over as Monte Carlo)."""
    return [a for a in plan.axes if a.path != "seed"]


def _numeric(values: Iterable[Any]) -> bool:
    return all(_is_number(v) for v in values)


def _grid_stats(plan: SweepPlan, rows: list[dict[str, Any]], axes: list[Axis]):
    """Mean over the seed axis of z_tail and rho per (axis0, axis1) cell; NaN where none ok."""
    shape = tuple(len(a.values) for a in axes)
    lookup = [{v: i for i, v in enumerate(a.values)} for a in axes]
    sums = {k: np.zeros(shape) for k in ("z", "rho_printed", "rho_corrected", "certified")}
    counts = {k: np.zeros(shape) for k in sums}
    diverged = np.zeros(shape, dtype=bool)
    failed = np.zeros(shape, dtype=bool)
    for row in rows:
        idx = tuple(lookup[i][row["values"][a.path]] for i, a in enumerate(axes))
        if row["status"] != "ok":
            failed[idx] = True
            continue
        m, b = row.get("metrics", {}), row.get("bounds", {})
        if m.get("diverged"):
            diverged[idx] = True
        for key, val in (("z", m.get("z_tail")), ("rho_printed", b.get("rho_M1_printed")),
                         ("rho_corrected", b.get("rho_M1_corrected")),
                         ("certified", b.get("certified_corrected"))):
            if val is not None:
                sums[key][idx] += val
                counts[key][idx] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        means = {k: np.where(counts[k] > 0, sums[k] / np.maximum(counts[k], 1), np.nan) for k in sums}
    return means, diverged, failed


def draw_figures(plan: SweepPlan, rows: list[dict[str, Any]], out: Path) -> tuple[list[str], list[str]]:
    """stability_map.png for a 2-axis grid, sweep.png for 1 axis (a seed axis is averaged over)."""
    axes = _study_axes(plan)
    if not axes:
        return [], ["no figure: the sweep has only a seed axis"]
    if len(axes) > 2:
        return [], [f"no figure: {len(axes)} axes (figures are drawn for 1 or 2 axes)"]
    import matplotlib

    matplotlib.use("Agg")
    if len(axes) == 2 and plan.spec.mode == "grid":
        path = out / "stability_map.png"
        _stability_map(plan, rows, axes, path)
        return [path.name], []
    if len(axes) == 1:
        path = out / "sweep.png"
        _line_figure(plan, rows, axes[0], path)
        return [path.name], []
    return [], ["no figure: a 2-axis random sweep (figures need a grid)"]


def _stability_map(plan: SweepPlan, rows: list[dict[str, Any]], axes: list[Axis], path: Path) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    means, diverged, failed = _grid_stats(plan, rows, axes)
    z = means["z"]
    ay, ax = axes  # the first axis runs down the rows, the second across the columns
    fig, axp = plt.subplots(figsize=(7.2, 6.2), dpi=110)
    have_z = np.isfinite(z).any()
    if have_z:
        pos = z[np.isfinite(z) & (z > 0)]
        lo = float(pos.min()) if pos.size else 1e-6
        hi = float(np.nanmax(z)) if np.nanmax(z) > lo else lo * 10
        from matplotlib.colors import LogNorm

        im = axp.imshow(np.where(z > 0, z, lo), origin="lower", aspect="auto", cmap="viridis",
                        norm=LogNorm(vmin=lo, vmax=hi), interpolation="nearest")
        fig.colorbar(im, ax=axp, label="tracking error: mean |z_k| over the last half (m)")
    else:
        axp.imshow(np.zeros(z.shape), origin="lower", aspect="auto", cmap="Greys", vmin=0, vmax=1)
    rr, cc = np.nonzero(diverged)
    if rr.size:
        axp.scatter(cc, rr, marker="x", color="red", s=40, label="an episode diverged")
    rr, cc = np.nonzero(failed)
    if rr.size:
        axp.scatter(cc, rr, marker="s", facecolor="none", edgecolor="white", s=60, label="point failed")
    rr, cc = np.nonzero(np.nan_to_num(means["certified"]) >= 0.5)
    if rr.size:
        axp.scatter(cc, rr, marker="o", color="white", edgecolor="black", s=14, label="certified (corrected)")
    handles = []
    for key, color, style in (("rho_printed", "orange", "--"), ("rho_corrected", "deeppink", "-")):
        rho = means[key]
        variant = key.split("_", 1)[1]
        if np.isfinite(rho).sum() >= 4 and min(rho.shape) >= 2 and np.nanmin(rho) < 1 < np.nanmax(rho):
            axp.contour(np.arange(rho.shape[1]), np.arange(rho.shape[0]), np.nan_to_num(rho, nan=np.inf),
                        levels=[1.0], colors=[color], linestyles=[style], linewidths=2)
            handles.append(Line2D([], [], color=color, linestyle=style, label=f"rho(M1) = 1, {variant}"))
        elif np.isfinite(rho).any():
            state = "Schur everywhere" if np.nanmax(rho) < 1 else "Schur nowhere"
            handles.append(Line2D([], [], color=color, linestyle=style, label=f"{variant}: {state} on this grid"))
    axp.set_xticks(range(len(ax.values)), [_tick(v) for v in ax.values], rotation=45, ha="right", fontsize=8)
    axp.set_yticks(range(len(ay.values)), [_tick(v) for v in ay.values], fontsize=8)
    axp.set_xlabel(ax.path)
    axp.set_ylabel(ay.path)
    n_seed = next((len(a.values) for a in plan.axes if a.path == "seed"), 1)
    extra = f", mean of {n_seed} seeds" if n_seed > 1 else ""
    axp.set_title(f"{plan.spec.name}: empirical tracking error and Theorem 1's Schur boundary{extra}", fontsize=9)
    sc_handles, _ = axp.get_legend_handles_labels()
    if handles or sc_handles:
        axp.legend(handles=sc_handles + handles, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2,
                   fontsize=7, frameon=False)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _line_figure(plan: SweepPlan, rows: list[dict[str, Any]], axis: Axis, path: Path) -> None:
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r["status"] == "ok"]
    groups: dict[Any, list[dict[str, Any]]] = {}
    for r in ok:
        groups.setdefault(r["values"][axis.path], []).append(r)
    xs = sorted(groups, key=lambda v: (not _is_number(v), v if _is_number(v) else str(v)))
    numeric = _numeric(xs)
    pos = xs if numeric else list(range(len(xs)))

    def series(fn: Callable[[dict[str, Any]], Any]) -> np.ndarray:
        out = []
        for x in xs:
            vals = [fn(r) for r in groups[x]]
            vals = [v for v in vals if v is not None]
            out.append(float(np.mean(vals)) if vals else np.nan)
        return np.array(out)

    fig, axp = plt.subplots(figsize=(7.0, 4.4), dpi=110)
    z_tail = series(lambda r: r.get("metrics", {}).get("z_tail"))
    z_max = series(lambda r: r.get("metrics", {}).get("z_max"))
    if np.isfinite(z_tail).any():
        axp.plot(pos, z_tail, "o-", color="C0", label="simulated: mean |z_k|, last half")
        axp.plot(pos, z_max, "s:", color="C0", alpha=0.6, label="simulated: max |z_k|")
    for variant, color, style in (("printed", "C1", "--"), ("corrected", "C3", "-")):
        rad = series(lambda r, v=variant: r.get("bounds", {}).get(f"radius_{v}"))
        if np.isfinite(rad).any():
            axp.plot(pos, rad, style, color=color, marker=".", label=f"bound ({variant}): asymptotic radius")
    yvals = np.concatenate([z_tail, z_max])
    if np.isfinite(yvals).any() and np.nanmin(np.where(yvals > 0, yvals, np.nan)) > 0:
        axp.set_yscale("log")
    cert = series(lambda r: r.get("bounds", {}).get("certified_corrected"))
    if np.isfinite(cert).any() and numeric and len(pos) > 1:
        for x, c in zip(pos, cert):
            if c == 1.0:
                axp.axvline(x, color="C3", alpha=0.08, linewidth=8)
    if axis.kind in ("logspace", "loguniform") and numeric:
        axp.set_xscale("log")
    if not numeric:
        axp.set_xticks(pos, [str(x) for x in xs])
    axp.set_xlabel(axis.path)
    axp.set_ylabel("|z_k| (m)")
    axp.set_title(f"{plan.spec.name}: tracking error and Theorem 1's bound (shaded: certified, corrected)",
                  fontsize=9)
    axp.grid(True, alpha=0.3)
    axp.legend(fontsize=7)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
