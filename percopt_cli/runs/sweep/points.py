"""One sweep point: its task, its evaluation (simulate + Theorem 1) and its row.

:func:`evaluate_point` is a pure function of the point's resolved config and the compute
settings, so the rows do not depend on the executor, the number of workers or the
completion order. :func:`_measure` is the one place where a point's config becomes a
``simulate`` call and a ``bounds`` call.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
import traceback
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from percopt_cli.core.config import ExperimentConfig
from percopt_cli.core.errors import PercoptError

from .spec import Point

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


def task_of(p: Point, compute: dict[str, Any]) -> dict[str, Any]:
    """What an executor sends to :func:`evaluate_point`: plain data, picklable."""
    return {"index": p.index, "hash": p.hash, "values": p.values, "config": p.config, "compute": compute}


def error_row(task: dict[str, Any], message: str) -> dict[str, Any]:
    """The row of a point that failed outside :func:`evaluate_point` (a raising point
    function, a worker that died)."""
    return {"index": task["index"], "hash": task["hash"], "values": task["values"], "status": "error",
            "error": message.replace("\n", " "), "metrics": {}, "bounds": {}, "seconds": 0.0}


def checked_row(row: Any, task: dict[str, Any]) -> dict[str, Any]:
    """The row a worker returned for ``task``, or an error row when it is not one (garbage, another point's)."""
    ok = (isinstance(row, dict) and row.get("hash") == task["hash"] and row.get("index") == task["index"]
          and row.get("status") in ("ok", "error") and isinstance(row.get("metrics", {}), dict))
    if ok:
        try:
            json.dumps(row, sort_keys=True, allow_nan=False)  # what results.jsonl will hold
        except (TypeError, ValueError):
            ok = False
    return row if ok else error_row(task, f"the worker returned {type(row).__name__} {str(row)[:80]!r}, "
                                          "not this point's row")


def evaluate_point(task: dict[str, Any]) -> dict[str, Any]:
    """Evaluate one sweep point: a pure function of its resolved config and compute settings.

    Parameters
    ----------
    task : ``{"index", "hash", "values", "config", "compute"}`` as built by :func:`task_of`.

    Returns
    -------
    dict
        The point's row: ``index``, ``hash``, ``values``, ``status`` (``ok`` or
        ``error``), ``error`` (one line, or null), ``metrics`` (see
        :data:`METRIC_COLUMNS`), ``bounds`` (per variant: certified, rho(M1),
        asymptotic radius, max over samples of ``|z_k| / bound_k``) and ``seconds``.
        A failure never raises: it becomes a row with ``status: error`` (keeping the
        metrics when only the bounds failed).
    """
    t0 = time.perf_counter()
    row: dict[str, Any] = {
        "index": task["index"], "hash": task["hash"], "values": task["values"],
        "status": "ok", "error": None, "metrics": {}, "bounds": {},
    }
    try:
        _measure(task["config"], task["compute"], row)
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


def _measure(config: dict[str, Any], compute: dict[str, Any], row: dict[str, Any]) -> None:
    """The one place where a point's config becomes a simulate call and a bounds call.

    Fills ``row["metrics"]`` after the simulation and ``row["bounds"]`` after Theorem 1,
    so a point whose bounds fail keeps its metrics. With a simulation at the point, its
    ``u*`` and ``|z_k|`` feed the derivation (measured drift and ``|z_0|``, as
    ``percopt bounds --derive --log``) and the bound sequence is compared with every
    simulated sample.
    """
    from percopt_cli.runs.experiment import Experiment

    cfg = ExperimentConfig.model_validate(config)
    sim, bnd = compute.get("simulate"), compute.get("bounds")
    model = Path(sim["model"]) if sim is not None and sim.get("model") else None
    exp = Experiment.from_config(cfg, model_dir=model)
    log = None
    if sim is not None:
        from percopt_cli.runs import simulate as simulate_mod

        traj = simulate_mod.simulate(exp, episodes=sim.get("episodes"), keep_images=0, keep_dense=False)
        row["metrics"] = trajectory_metrics(traj.z_norm, traj.r_err, traj.alive, traj.fault, traj.status)
        log = {"z_norm": np.asarray(traj.z_norm, dtype=np.float64), "u_star": np.asarray(traj.u_star)}
    if bnd is not None:
        from percopt_cli.control import bounds as bounds_mod

        k = cfg.bounds.k if log is None else max(cfg.bounds.k, log["z_norm"].shape[1] - 1)
        inp = bounds_mod.resolve_inputs(exp.loop, cfg.bounds, cfg.perception, derive=bool(bnd.get("derive", True)),
                                        eps=model_eps(cfg, model), log=log)
        report = bounds_mod.compute_report(inp, variant="all", k=k)
        row["bounds"] = bound_columns(report, log)


def model_eps(cfg: ExperimentConfig, model: Path | None):
    """The model's perception bound of ``bounds.eps.kind`` (None without a model; ModelError for a bad one)."""
    if model is None or cfg.bounds.constants.eps is not None:
        return None
    import json

    from percopt_cli.control.bounds.eps import eps_from_meta
    from percopt_cli.core.errors import ModelError

    path = Path(model) / "model.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}: cannot read model metadata ({exc.__class__.__name__}: {exc})") from None
    return eps_from_meta(meta if isinstance(meta, dict) else {}, str(path), cfg.bounds.eps.kind, cfg.bounds.eps.delta)


def bound_columns(report: Any, log: dict[str, np.ndarray] | None) -> dict[str, Any]:
    """Theorem 1 for both variants: verdict, rho(M1), asymptotic radius, max simulated/bound.

    ``report`` is a ``BoundReport`` of ``variant="all"``; the ratio needs the simulation
    ``log`` (NaN without one).
    """
    from percopt_cli.control.bounds import compare_with_log

    out: dict[str, Any] = {}
    for variant in BOUND_VARIANTS:
        v = report.variants[variant]
        out[f"certified_{variant}"] = bool(v.certified)
        out[f"rho_M1_{variant}"] = math.nan if v.rho is None else float(v.rho)
        out[f"radius_{variant}"] = float(v.asymptotic) if v.certified and v.asymptotic is not None else math.inf
        ratio = math.nan
        if log is not None and v.certified and v.bound is not None:
            ratio = compare_with_log(variant, np.asarray(v.bound), log["z_norm"]).max_ratio
        out[f"ratio_{variant}"] = ratio
    return out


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
    with np.errstate(invalid="ignore"), _warnings_off():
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
def _warnings_off() -> Iterator[None]:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def _finite_or_none(v: Any) -> Any:
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if math.isfinite(v) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v
