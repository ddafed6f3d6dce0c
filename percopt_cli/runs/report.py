"""Summaries and figures of a closed-loop run (from a RunResult or a read-back MCAP file).

``summarize(run)`` is what ``summary.json`` holds; ``trajectory_figure`` is the paper's
Fig. 2 (paths with perception and with perfect state over the map) and ``error_figure``
its Fig. 3 (``|r(t) - r*(t)|`` for both loops, jumping when the waypoint changes).
Figures use matplotlib's Agg canvas directly (no pyplot, no global backend) and are
byte-for-byte reproducible for the same run.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from percopt_cli.core.atomic import atomic_file
from percopt_cli.core.config import ExperimentConfig
from percopt_cli.runs.experiment import Experiment
from percopt_cli.runs.simulate import RunResult, Trajectory

__all__ = ["SUMMARY_FORMAT", "summarize", "obstacle_labels", "trajectory_figure", "error_figure", "diverged",
           "write_figures", "save_figure"]

#: Version of the summary.json layout.
SUMMARY_FORMAT = 1

_COLORS = {"perception": "#1f5fd6", "oracle": "#f2c200"}
_NAMES = {"perception": "with perception", "oracle": "perfect state"}


def _clean(v: Any) -> Any:
    """JSON-safe: numpy scalars to Python, non-finite floats to None."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


def obstacle_labels(config: dict | ExperimentConfig | None, n_obs: int) -> list[str]:
    """Unique names of the obstacles: their ``name`` if set and unique, else ``obstacles[j]``."""
    if isinstance(config, ExperimentConfig):
        obstacles = [o.name for o in config.scene.obstacles]
    else:
        obstacles = [str((o or {}).get("name") or "") for o in ((config or {}).get("scene") or {}).get("obstacles", [])]
    names = []
    for j in range(n_obs):
        name = obstacles[j] if j < len(obstacles) else ""
        names.append(name if name and obstacles.count(name) == 1 else f"obstacles[{j}]")
    return names


def _nanstat(a: np.ndarray, fn) -> float:
    a = np.asarray(a, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(fn(a)) if a.size else float("nan")


def _episode(tr: Trajectory, e: int, names: Sequence[str]) -> dict:
    alive = tr.alive[e]
    idx = np.flatnonzero(alive)
    last = int(idx[-1]) if idx.size else 0
    z = tr.z_norm[e, alive]
    err = tr.r_err[e, alive]
    held = tr.held[e] if tr.held is not None else np.zeros(alive.shape, dtype=bool)
    gated = tr.gated[e] if tr.gated is not None else np.zeros(alive.shape, dtype=bool)
    perr_all = np.linalg.norm(tr.x_hat[e] - tr.r[e], axis=-1)
    perr = perr_all[alive]
    acted = perr_all[alive & ~tr.fault[e] & ~held]
    clear = tr.clearance[e, alive]
    min_clear = {name: _nanstat(clear[:, j], np.min) for j, name in enumerate(names)}
    switches = np.flatnonzero(np.diff(tr.waypoint[e][alive]) != 0) + 1
    return {
        "episode": e,
        "status": tr.status[e],
        "samples": int(alive.sum()),
        "final_time": float(tr.t[last]),
        "final_z": float(tr.z_norm[e, last]),
        "max_z": _nanstat(z, np.max),
        "r_err": {
            "final": float(tr.r_err[e, last]),
            "mean": _nanstat(err, np.mean),
            "rms": _nanstat(err, lambda a: np.sqrt(np.mean(a * a))),
            "max": _nanstat(err, np.max),
        },
        "perception_error": {"mean": _nanstat(perr, np.mean), "max": _nanstat(perr, np.max),
                             "acted_max": _nanstat(acted, np.max)},
        "min_clearance": min_clear,
        "min_clearance_any": _nanstat(clear, np.min) if clear.size else float("nan"),
        "faults": int(tr.fault[e, alive].sum()),
        "held": int(held[alive].sum()),
        "gated": int(gated[alive].sum()),
        "waypoint_switches": [float(tr.t[idx[s]]) for s in switches],
        "final_waypoint": int(tr.waypoint[e, last]),
    }


#: Statuses that are not a negative verdict ('truncated': alive when a salvaged log stops).
OK_STATUSES = ("ok", "truncated")


def _aggregate(eps: list[dict], names: Sequence[str]) -> dict:
    def col(key, sub=None):
        return np.array([np.nan if (v := (ep[key] if sub is None else ep[key][sub])) is None else v for ep in eps],
                        dtype=np.float64)

    def stats(a):
        return {"mean": _nanstat(a, np.mean), "min": _nanstat(a, np.min), "max": _nanstat(a, np.max)}

    statuses: dict[str, int] = {}
    for ep in eps:
        statuses[ep["status"]] = statuses.get(ep["status"], 0) + 1
    return {
        "episodes": len(eps),
        "ok": sum(1 for ep in eps if ep["status"] == "ok"),
        "diverged": sum(1 for ep in eps if ep["status"] not in OK_STATUSES),
        "statuses": statuses,
        "final_z": stats(col("final_z")),
        "max_z": stats(col("max_z")),
        "r_err_final": stats(col("r_err", "final")),
        "r_err_mean": stats(col("r_err", "mean")),
        "r_err_rms": stats(col("r_err", "rms")),
        "r_err_max": stats(col("r_err", "max")),
        "perception_error_max": stats(col("perception_error", "max")),
        "perception_error_acted_max": stats(col("perception_error", "acted_max")),
        "min_clearance": {n: _nanstat(col("min_clearance", n), np.min) for n in names},
        "faults": int(sum(ep["faults"] for ep in eps)),
        "held": int(sum(ep["held"] for ep in eps)),
        "gated": int(sum(ep.get("gated", 0) for ep in eps)),
    }


def summarize(run: RunResult) -> dict:
    """Per-episode and aggregated figures of merit of both loops (``summary.json``).

    For each loop (``perception``, ``oracle``) and episode ``e`` over its alive samples:
    the final and maximum ``|z_k| = |(x_k - x*_k, u_k - u*_k)|``; the tracking error
    ``|r_k - r*_k|`` (final, mean, RMS, max); the perception error ``|x_hat_k - r_k|``;
    the minimum signed clearance to each obstacle (negative: the vehicle entered it);
    the number of skipped steps (faults: the estimate lay where the barrier is undefined)
    and of held steps (the estimate's confidence was below ``perception.reject_below``, or
    the motion gate rejected it; ``gated`` counts the latter alone),
    the largest perception error of a step that was taken (``acted_max``); the waypoint
    switch times; the status. The
    aggregate takes the mean, min and max over episodes; ``timings`` is seconds per phase
    (:func:`timings`: with the loop's share of time in inference and the inference backend).
    Non-finite values are ``null``.
    """
    n_obs = run.perception.clearance.shape[-1]
    names = obstacle_labels(run.config, n_obs)
    out: dict[str, Any] = {
        "format": SUMMARY_FORMAT,
        "seed": int(run.seed),
        "episodes": run.perception.episodes,
        "samples": run.perception.samples,
        "horizon_s": float(run.perception.t[-1]) if run.perception.samples else 0.0,
        "obstacles": list(names),
        "loops": {},
    }
    for label, tr in (("perception", run.perception), ("oracle", run.oracle)):
        eps = [_episode(tr, e, names) for e in range(tr.episodes)]
        out["loops"][label] = {
            "aggregate": _aggregate(eps, names),
            "timings": timings(tr),
            "episodes": eps,
        }
    bad = sum(out["loops"][label]["aggregate"]["diverged"] for label in out["loops"])
    out["verdict"] = {"diverged_episodes": bad, "ok": bad == 0}
    return _clean(out)


def timings(tr) -> dict:
    """Seconds per phase; ``inference_share`` (inference over all timed phases) and ``inference_backend``.

    Wall-clock facts of the run, so summary.json has them and run.mcap does not (an empty
    dict for a loop rebuilt from run.mcap).
    """
    out: dict[str, Any] = {k: float(v) for k, v in sorted(tr.timings.items())}
    total = sum(out.values())
    if "inference" in out and total > 0:
        out["inference_share"] = out["inference"] / total
    if getattr(tr, "backend", None) and out:
        out["inference_backend"] = str(tr.backend)
    return out


def diverged(summary: dict) -> int:
    """Number of episodes (over both loops) whose status is a failure (not 'ok' or 'truncated')."""
    return int(summary["verdict"]["diverged_episodes"])


# --------------------------------------------------------------------------- figures


if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    path = Path(path)
    with atomic_file(path) as tmp:
        # Without a Software key the PNG holds no version string; matplotlib writes no time.
        fig.savefig(tmp, format="png", metadata={"Software": None})
    return path


def background(exp: Experiment) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """RGB image ``(H, W, 3)`` of the map (the renderer's background) and its extent (a_min, a_max, b_min, b_max)."""
    return np.asarray(exp.renderer.background)[..., :3].astype(np.uint8), exp.camera.bounds


def _path(tr: Trajectory, e: int) -> np.ndarray:
    """Positions of episode ``e`` while alive: the dense path when present, else the samples."""
    if tr.dense_x is not None and tr.dense_t is not None:
        dx = np.asarray(tr.dense_x)
        if dx.ndim == 3 and e < dx.shape[0]:  # kept for the leading episodes only
            idx = np.flatnonzero(tr.alive[e])
            t_end = tr.t[idx[-1]] if idx.size else tr.t[0]
            keep = np.asarray(tr.dense_t) <= t_end + 1e-12
            return dx[e, keep, :2]
    return tr.r[e, tr.alive[e]]


def trajectory_figure(run: RunResult, exp: Experiment, max_episodes: int = 50) -> Figure:
    """The paper's Fig. 2: the map, the waypoints (red stars), the obstacles and the paths
    of the loop with perception (blue) and with perfect state (yellow), every episode up
    to ``max_episodes`` (episode 0 drawn boldest). Returns the matplotlib ``Figure``."""
    from matplotlib.patches import Circle, Polygon

    fig = _figure(6.0, 6.0)
    ax = fig.add_subplot(1, 1, 1)
    img, (a0, a1, b0, b1) = background(exp)
    ax.imshow(img, extent=(a0, a1, b0, b1), origin="upper", interpolation="nearest")
    scene = exp.loop.scene
    for obs in scene.obstacle_arrays(0.0):
        if obs["kind"] == "disc":
            ax.add_patch(Circle(tuple(obs["center"]), obs["radius"], facecolor="#2d6a2d", edgecolor="black",
                                alpha=0.55, lw=0.8))
        elif obs["kind"] == "polygon":
            ax.add_patch(Polygon(obs["vertices"], closed=True, facecolor="#2d6a2d", edgecolor="black", alpha=0.55))
        else:
            ax.add_patch(Polygon(obs["vertices"], closed=True, fill=False, edgecolor="black", ls="--", lw=1.0))
    n = min(run.perception.episodes, max_episodes)
    for label, tr in (("oracle", run.oracle), ("perception", run.perception)):
        for e in range(n):
            p = _path(tr, e)
            # The perfect-state path is drawn wider and below, so it shows where the two coincide.
            width = (3.6 if e == 0 else 1.6) if label == "oracle" else (1.6 if e == 0 else 0.7)
            ax.plot(p[:, 0], p[:, 1], color=_COLORS[label], lw=width,
                    alpha=1.0 if e == 0 else 0.45, label=_NAMES[label] if e == 0 else None, zorder=3)
            if tr.status[e] not in OK_STATUSES and len(p):
                ax.plot(p[-1, 0], p[-1, 1], marker="x", color="black", ms=8, zorder=4)
    start = run.perception.r[:n, 0]
    ax.plot(start[:, 0], start[:, 1], "o", color="white", mec="black", ms=5, label="start", zorder=4)
    wp = scene.waypoints
    ax.plot(wp[:, 0], wp[:, 1], "*", color="red", mec="darkred", ms=14, label="waypoints $r_{d,k}$", zorder=5)
    for i, w in enumerate(wp):
        ax.annotate(str(i), (w[0], w[1]), textcoords="offset points", xytext=(6, 6), color="white", fontsize=8)
    ws = scene.config.workspace
    ax.set_xlim(*ws.a)
    ax.set_ylim(*ws.b)
    ax.set_aspect("equal")
    ax.set_xlabel("a [m]")
    ax.set_ylabel("b [m]")
    ax.set_title(f"Closed loop: {run.perception.episodes} episode(s), {run.perception.samples - 1} samples")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.85)
    fig.tight_layout()
    return fig


def error_figure(run: RunResult, max_episodes: int = 50) -> Figure:
    """The paper's Fig. 3: ``|r(t) - r*(t)|`` at the samples for both loops (episode 0
    bold, others thin), with the waypoint switches of episode 0 as dotted lines. Returns the ``Figure``."""
    fig = _figure(7.0, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    n = min(run.perception.episodes, max_episodes)
    for label, tr in (("oracle", run.oracle), ("perception", run.perception)):
        for e in range(n):
            alive = tr.alive[e]
            width = (3.0 if e == 0 else 1.2) if label == "oracle" else (1.4 if e == 0 else 0.6)
            ax.plot(tr.t[alive], tr.r_err[e, alive], color=_COLORS[label], lw=width,
                    alpha=1.0 if e == 0 else 0.4, label=_NAMES[label] if e == 0 else None)
    tr = run.perception
    alive = tr.alive[0]
    sw = np.flatnonzero(np.diff(tr.waypoint[0][alive]) != 0) + 1
    for j, s in enumerate(sw):
        ax.axvline(tr.t[np.flatnonzero(alive)[s]], color="red", ls=":", lw=1.0,
                   label="waypoint switch" if j == 0 else None)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"$|r(t) - r^*(t)|$ [m]")
    ax.set_title("Tracking error of the optimal trajectory")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write a figure as PNG, atomically; the same figure gives the same bytes."""
    return _save(fig, path)


def write_figures(run: RunResult, exp: Experiment, out_dir: str | Path) -> list[Path]:
    """``trajectory.png`` and ``error.png`` of the run into ``out_dir``."""
    out = Path(out_dir)
    return [_save(trajectory_figure(run, exp), out / "trajectory.png"), _save(error_figure(run), out / "error.png")]
