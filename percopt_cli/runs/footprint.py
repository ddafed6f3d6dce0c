"""What a closed loop needs before it runs: one run (``percopt simulate``) and a sweep's points.

The recorded arrays come from :func:`recorder_arrays`, the list ``runs.simulate._Recorder``
allocates from, so the estimate cannot drift from the arrays (tests/test_resources.py
checks them against ``nbytes``, ``tracemalloc`` peaks and the files of small runs).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from percopt_cli.core.resources import FIXED, Footprint, Part, check
from percopt_cli.imaging.footprint import render_setup_bytes

DENSE_EPISODES = 32
"""The continuous-time path (``dense_x``) is kept for at most this many leading episodes."""


def plant_dims(cfg) -> tuple[int, int]:
    """``(n, m)``: state and input dimensions of the configured plant (a ``python`` plant's
    are only known once built: pass ``dims`` from it)."""
    p = cfg.plant
    if p.kind == "lti" and p.A is not None and p.B is not None:
        return len(p.A), (len(p.B[0]) if p.B else 0)
    return 3, 2


def recorder_arrays(E: int, S: int, n: int, m: int, n_obs: int, *,
                    confidence: bool = False) -> dict[str, tuple[tuple[int, ...], type, object]]:
    """``{name: (shape, dtype, fill)}`` of one loop's per-sample arrays for ``E`` episodes,
    ``S`` samples: what ``runs.simulate._Recorder`` allocates (``fill`` None: uninitialized)
    and :func:`recorder_bytes` adds up, one list for both."""
    f8, i8, b1 = np.float64, np.int64, np.bool_
    arrays = {
        "x": ((E, S, n), f8, None), "r": ((E, S, 2), f8, None), "x_hat": ((E, S, 2), f8, None),
        "u": ((E, S, m), f8, None), "u_star": ((E, S, m), f8, None),
        "x_star": ((E, S, n), f8, None), "r_star": ((E, S, 2), f8, None),
        "z": ((E, S), f8, None), "r_err": ((E, S), f8, None),
        "waypoint": ((E, S), i8, None),
        "fault": ((E, S), b1, False), "held": ((E, S), b1, False), "gated": ((E, S), b1, False),
        "predicted": ((E, S), b1, False),
        "clearance": ((E, S, n_obs), f8, None), "alive": ((E, S), b1, True),
        "halfplanes": ((E, S, n_obs, 3), f8, None), "ok": ((E, S), b1, False),
    }
    if confidence:
        arrays["confidence"] = ((E, S), f8, np.nan)
    return arrays


def recorder_bytes(E: int, S: int, n: int, m: int, n_obs: int, *, confidence: bool = False) -> int:
    """Bytes of one loop's per-sample arrays (:func:`recorder_arrays`)."""
    return sum(math.prod(shape) * np.dtype(dtype).itemsize
               for shape, dtype, _ in recorder_arrays(E, S, n, m, n_obs, confidence=confidence).values())


def dense_bytes(E: int, S: int, n: int, substeps: int) -> int:
    """Bytes of one loop's continuous-time path: ``dense_x (L, (S-1) substeps + 1, n)`` and ``dense_t``."""
    L = min(E, DENSE_EPISODES)
    steps = (S - 1) * substeps + 1
    return 8 * steps * (L * n + 1)


# Measured with tracemalloc on small runs (tests/test_resources.py checks them): the arrays
# of one sample of one episode that live while a loop runs (the optimum's problem, the free
# space, the integrator's stages), and what summarize and the log writer hold per episode
# (about 5 KB in all for both loops).
WORK_PER_EPISODE = 2_500
SUMMARY_PER_EPISODE = 1_500
IMAGES_FIX = "lower simulation.log_episodes or set simulation.log_images: false"
IMAGE_WORK = 2  # an estimator that reads images: the rendered frames and the estimator's copy
FIGURES = 192 << 20  # matplotlib drawing trajectory.png and error.png


def loop_parts(cfg, *, episodes: int | None = None, keep_images: int = 0, confidence: bool = False,
               needs_images: bool = False, inference_per_image: int = 0,
               dims: tuple[int, int] | None = None, dense: bool = True) -> list[Part]:
    """Memory of one closed loop (``runs.simulate.simulate``): its recorded arrays, the images
    it keeps, its continuous-time path (``dense``) and the per-sample work of its episodes.

    ``dims``: the built plant's ``(n, m)`` (default: from the config, :func:`plant_dims`).
    """
    sim = cfg.simulation
    E, S = int(sim.episodes if episodes is None else episodes), int(sim.horizon) + 1
    n, m = dims or plant_dims(cfg)
    img = 3 * cfg.camera.size ** 2
    parts = [
        Part("recorded samples", recorder_bytes(E, S, n, m, len(cfg.scene.obstacles), confidence=confidence),
             "lower --episodes or simulation.horizon"),
        Part("camera images kept", min(int(keep_images), E) * S * img, IMAGES_FIX),
        Part("continuous-time path", dense_bytes(E, S, n, sim.substeps) if dense else 0, "lower simulation.substeps"),
        Part("per-sample work", E * WORK_PER_EPISODE, "lower --episodes"),
    ]
    if needs_images:
        batch = min(E, cfg.perception.batch_size)
        parts.append(Part("images per sample", E * img * IMAGE_WORK, "lower --episodes"))
        parts.append(Part("inference", batch * int(inference_per_image), "lower perception.batch_size"))
    return parts


def simulate_footprint(cfg, *, keep_images: int, confidence: bool = False, needs_images: bool = False,
                       inference_per_image: int = 0, out: Path | None = None,
                       dims: tuple[int, int] | None = None) -> Footprint:
    """Memory and disk of ``percopt simulate`` (both loops, run.mcap, summary, figures) for ``cfg``.

    ``keep_images``: episodes whose camera images are kept; ``confidence``: the estimator
    gives one (one more array); ``needs_images``: it reads images (every episode is rendered
    at every sample); ``inference_per_image``: the estimator's working bytes per image.
    """
    sim = cfg.simulation
    E, S = int(sim.episodes), int(sim.horizon) + 1
    perception = loop_parts(cfg, keep_images=keep_images, confidence=confidence, needs_images=needs_images,
                            inference_per_image=inference_per_image, dims=dims)
    oracle = loop_parts(cfg, dims=dims)
    mem = _merge(perception + oracle) + [
        Part("summary", E * SUMMARY_PER_EPISODE, "lower --episodes"),
        Part("figures", FIGURES, ""),
        Part("fixed", FIXED, ""),
    ]
    if needs_images or keep_images:
        mem.append(Part("renderer", render_setup_bytes(cfg.camera.size), "lower camera.size"))
    job = f"{E:,} episode{'s' if E != 1 else ''} x {S:,} samples"
    return Footprint("simulate", job, tuple(mem), run_disk(cfg, keep_images), out)


def _merge(parts: list[Part]) -> list[Part]:
    """Parts of the same name added up (the two loops' recorded samples are one item)."""
    out: dict[str, Part] = {}
    for p in parts:
        q = out.get(p.name)
        out[p.name] = p if q is None else Part(p.name, q.nbytes + p.nbytes, p.fix)
    return list(out.values())


def run_disk(cfg, keep_images: int) -> tuple[Part, ...]:
    """The files of a run directory (run.mcap before compression, summary.json, figures)."""
    sim = cfg.simulation
    E, S = int(sim.episodes), int(sim.horizon) + 1
    n, m = plant_dims(cfg)
    o = len(cfg.scene.obstacles)
    full = min(sim.log_episodes or E, E)
    # /episodes: base64 of the packed arrays (4/3 of their bytes) per loop and sample
    packed = 8 * (2 * n + 2 * m + 8 + o) + 4 + 3
    compact = 2 * S * (E * packed * 4 // 3 + 400)
    # per-episode topics: poses, control and metrics as JSON, half-planes
    per_episode = 2 * S * full * (900 + 120 * (n + 2 * m) + 200 * o)
    images = S * min(keep_images, E) * (3 * cfg.camera.size ** 2 + 80) if sim.log_images else 0
    dense = 2 * dense_bytes(E, S, n, sim.substeps)
    size_fix = "lower --episodes or simulation.horizon"
    return (
        Part("run.mcap: every episode", compact, size_fix),
        Part("run.mcap: episodes logged in full", per_episode, "lower simulation.log_episodes"),
        Part("run.mcap: camera images", images, IMAGES_FIX),
        Part("run.mcap: continuous-time path", dense, "lower simulation.substeps"),
        Part("summary.json", E * 2 * 1200 + 4096, "lower --episodes"),
        Part("figures", 1 << 20, ""),
    )


# --------------------------------------------------------------------------- sweep


WORKER_PROCESS = 256 << 20  # a pool worker's interpreter with percopt, numpy and numba imported


def _attrs(data: dict):
    """A resolved config (plain data) with attribute access, for :func:`loop_parts` (no validation)."""
    import json
    from types import SimpleNamespace

    return json.loads(json.dumps(data), object_hook=lambda o: SimpleNamespace(**o))


def sweep_point_bytes(config: dict, episodes: int | None) -> int:
    """Memory of one sweep point's simulation (one loop, no continuous-time path)."""
    cfg = _attrs(config)
    images = cfg.perception.kind in ("network", "centroid")
    return sum(p.nbytes for p in loop_parts(cfg, episodes=episodes, needs_images=images, dense=False))


def sweep_footprint(configs: list[dict], episodes: int | None, workers: int, labels: list[str]) -> Footprint:
    """Memory of a sweep run ``workers`` points at a time: the largest points together, and
    the worker processes. ``labels`` name the points (the largest is named in the job)."""
    sizes = [sweep_point_bytes(c, episodes) for c in configs]
    order = sorted(range(len(sizes)), key=lambda i: -sizes[i])
    workers = max(1, min(workers, len(sizes)))
    big = order[0] if order else 0
    cfg = _attrs(configs[big]) if configs else None
    E = episodes or (cfg.simulation.episodes if cfg else 0)
    S = (cfg.simulation.horizon + 1) if cfg else 0
    job = (f"{len(sizes):,} points {workers} at a time (the largest, {labels[big] if labels else ''}: {E:,} episodes "
           f"x {S:,} samples)")
    mem = (
        Part("points running at once", sum(sizes[i] for i in order[:workers]),
             "lower compute.simulate.episodes or simulation.horizon"),
        Part("worker processes", (workers if workers > 1 else 0) * WORKER_PROCESS, "use fewer --workers"),
        Part("fixed", FIXED, ""),
    )
    return Footprint("sweep", job, mem)


def _simulated(plan) -> tuple[list[dict], int | None, list[str]] | None:
    """``(point configs, episodes, labels)`` of a sweep that simulates, else None."""
    from percopt_cli.runs.sweep.spec import label

    sim = plan.compute.get("simulate")
    if sim is None:
        return None
    return [p.config for p in plan.points], sim.get("episodes"), [label(p.values) for p in plan.points]


def check_points_fit(plan, spec) -> None:
    """Refuse a sweep whose points, as many at a time as the pool runs, do not fit in memory
    (before any output exists; each point's simulate() checks itself again on its worker)."""
    got = _simulated(plan)
    if got is None or spec.kind == "dask":
        return  # a remote cluster: per worker, once connected
    at_once = {"sequential": 1, "local": spec.workers or os.cpu_count() or 1, "dask-local": spec.workers}[spec.kind]
    check(sweep_footprint(*got[:2], at_once, got[2]))


def check_points_fit_workers(plan, executor) -> None:
    """On a Dask cluster: the largest point must fit the smallest worker's memory limit."""
    got = _simulated(plan)
    client = getattr(executor, "client", None)
    if got is None or client is None or executor.spec.kind != "dask":
        return
    try:
        limits = [int(w.get("memory_limit") or 0) for w in client.scheduler_info()["workers"].values()]
    except Exception:  # noqa: BLE001 - a scheduler that does not say: nothing to check against
        return
    limits = [m for m in limits if m > 0]
    if limits:
        check(sweep_footprint(*got[:2], 1, got[2]), memory=min(limits),
                        memory_is="on the smallest Dask worker")
