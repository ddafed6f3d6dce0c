"""What a job needs (memory, disk) before it starts, and what the machine has.

Every command whose memory or output grows with its config (``simulate``, ``sweep``,
``gen-data``, ``train``, ``evaluate``) adds up its needs here, from the config, before
it allocates or writes, and :func:`check` refuses a job that cannot fit with one line
per resource::

    error: simulate needs about 2.2 TiB of memory for 100,000 episodes x 1,000,001 samples
    (21 GiB available); lower --episodes or simulation.horizon

A :class:`Footprint` is a list of :class:`Part` s, each with the setting that shrinks it,
so the message names the settings of the parts that dominate. The estimates follow the
allocations they stand for (``tests/test_resources.py`` checks them against the arrays'
``nbytes``, ``tracemalloc`` peaks and the files of small runs, with the tolerances stated
there). Memory is a hard limit (what the kernel reports available, within a cgroup's
limit); disk is soft (a shared volume's free space changes), so it can be skipped with
``--no-space-check``.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from percopt_cli.core.errors import ResourceError

__all__ = [
    "Part",
    "Footprint",
    "available_memory",
    "free_disk",
    "format_bytes",
    "check",
    "simulate_footprint",
    "recorder_bytes",
    "dataset_footprint",
    "train_footprint",
    "evaluate_footprint",
    "DENSE_EPISODES",
]

DENSE_EPISODES = 32
"""The continuous-time path (``dense_x``) is kept for at most this many leading episodes."""

SPACE_HINT = "or pass --no-space-check if that space will be free by then (disk on a shared volume is a soft limit)"


@dataclass(frozen=True)
class Part:
    """One item of a job's footprint: what it is, its size in bytes, and what shrinks it."""

    name: str
    nbytes: int
    fix: str


@dataclass(frozen=True)
class Footprint:
    """What a job needs: ``memory`` and ``disk`` parts, the job in words, where it writes."""

    command: str
    job: str
    memory: tuple[Part, ...]
    disk: tuple[Part, ...] = ()
    disk_at: Path | None = None

    @property
    def memory_bytes(self) -> int:
        return sum(p.nbytes for p in self.memory)

    @property
    def disk_bytes(self) -> int:
        return sum(p.nbytes for p in self.disk)


# --------------------------------------------------------------------------- the machine


def _cgroup_room() -> int | None:
    """Bytes the cgroup (v2 or v1) of this process may still allocate, or None without a limit."""
    for limit_f, usage_f in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                             ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                              "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            limit = open(limit_f).read().strip()
            usage = int(open(usage_f).read().strip())
        except (OSError, ValueError):
            continue
        if limit.isdigit() and int(limit) < (1 << 60):
            return max(0, int(limit) - usage)
    return None


def available_memory() -> int:
    """Bytes of memory a new allocation can get without swapping: the kernel's
    ``MemAvailable`` (psutil), within the cgroup's limit where there is one."""
    try:
        import psutil

        room = int(psutil.virtual_memory().available)
    except Exception:  # noqa: BLE001 - psutil missing or unsupported here: ask POSIX
        room = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    cg = _cgroup_room()
    return room if cg is None else min(room, cg)


def free_disk(path: str | Path) -> int:
    """Free bytes on the volume that holds ``path`` (or its nearest existing parent)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return int(shutil.disk_usage(p).free)


def format_bytes(n: float) -> str:
    """``2.2 TiB``, ``21 GiB``, ``512 MiB``, ``3.0 KiB``, ``12 B``: binary units, two significant figures."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB", "ZiB"):
        if abs(n) < 1024 or unit == "ZiB":
            if unit == "B":
                return f"{int(n)} B"
            return f"{n:.1f} {unit}" if abs(n) < 9.95 else f"{n:,.0f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")  # pragma: no cover


def _fixes(parts: Iterable[Part]) -> str:
    """The fixes of the parts that make at least a tenth of the total, largest first, once each."""
    parts = sorted(parts, key=lambda p: -p.nbytes)
    total = sum(p.nbytes for p in parts) or 1
    out: list[str] = []
    for p in parts:
        if p.fix and p.nbytes >= total / 10 and not any(p.fix in f for f in out):
            out.append(p.fix)
    return "; or ".join(out) if out else "make the job smaller"


def check(fp: Footprint, *, space_check: bool = True, memory: int | None = None, disk: int | None = None,
          memory_is: str = "available") -> None:
    """Refuse ``fp`` when it needs more memory than is available, or more disk than is free.

    ``memory`` and ``disk`` replace what the machine reports (a worker's memory limit, a
    test; ``memory_is`` then says what it is). Raises :class:`ResourceError` with one line
    per resource that does not fit.
    """
    problems = []
    have = available_memory() if memory is None else int(memory)
    need = fp.memory_bytes
    if need > have:
        problems.append(f"{fp.command} needs about {format_bytes(need)} of memory for {fp.job} "
                        f"({format_bytes(have)} {memory_is}); {_fixes(fp.memory)}")
    if space_check and fp.disk and fp.disk_at is not None:
        free = free_disk(fp.disk_at) if disk is None else int(disk)
        need = fp.disk_bytes
        if need > free:
            where = Path(fp.disk_at).absolute().parent
            problems.append(f"{fp.command} needs about {format_bytes(need)} of disk in {where} for {fp.job} "
                            f"({format_bytes(free)} free there); {_fixes(fp.disk)}, {SPACE_HINT}")
    if problems:
        raise ResourceError(*problems)


# --------------------------------------------------------------------------- simulate


def plant_dims(cfg) -> tuple[int, int]:
    """``(n, m)``: state and input dimensions of the configured plant (a ``python`` plant's
    are only known once built: pass ``dims`` from it)."""
    p = cfg.plant
    if p.kind == "lti" and p.A is not None and p.B is not None:
        return len(p.A), (len(p.B[0]) if p.B else 0)
    return 3, 2


def recorder_bytes(E: int, S: int, n: int, m: int, n_obs: int, *, confidence: bool = False) -> int:
    """Bytes of one loop's per-sample arrays (``runs.simulate._Recorder``) for ``E`` episodes, ``S`` samples.

    float64 ``x, x_star (n)``, ``u, u_star (m)``, ``r, x_hat, r_star (2)``, ``z, r_err (1)``,
    ``clearance (n_obs)``, ``halfplanes (3 n_obs)`` [, ``confidence``]; int64 ``waypoint``;
    bool ``fault, held, alive, ok``.
    """
    f8 = 2 * n + 2 * m + 8 + 4 * n_obs + (1 if confidence else 0)
    return E * S * (8 * f8 + 8 + 4)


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
RENDER_SETUP_PER_PIXEL = 8_000  # the renderer draws its background 4x4-supersampled: ~7 KB per pixel at peak
RENDER_SETUP_FIXED = 40_000_000  # ... plus its noise banks and coverage tables (39 MiB in all at 64 px)
FIGURES = 192 << 20  # matplotlib drawing trajectory.png and error.png
FIXED = 16 << 20  # the scene, the log writer's chunk and buffers


def render_setup_bytes(camera_size: int) -> int:
    """Peak bytes of building the renderer (its background, drawn once, supersampled; its banks and tables)."""
    return RENDER_SETUP_FIXED + RENDER_SETUP_PER_PIXEL * camera_size * camera_size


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


# --------------------------------------------------------------------------- gen-data


RENDER_BUFFERS = 64 << 20  # two (4 x render block) uint8 buffers per process (io.dataset._buffers)
CANDIDATE_BYTES = 160  # per candidate position of the rejection sampler (positions, distances, masks)


def dataset_footprint(n: int, image_shape: tuple[int, int, int], *, shard_size: int, chunk_size: int,
                      workers: int, acceptance: float, out: Path | None = None, preview: bool = False) -> Footprint:
    """Memory and disk of ``percopt gen-data`` for ``n`` images of ``image_shape``.

    Each worker process holds two render buffers, one shard's labels and one chunk's
    candidate positions (``1.25 / acceptance`` per image).
    """
    img = int(math.prod(image_shape))
    shards = max(1, math.ceil(n / shard_size))
    workers = max(1, min(workers, shards))
    shard = min(shard_size, n)
    chunk = min(chunk_size, n)
    per_worker = RENDER_BUFFERS + shard * 16 + int(chunk * 1.25 / max(acceptance, 1e-3) * CANDIDATE_BYTES)
    job = f"{n:,} images of {image_shape[0]}x{image_shape[1]}"
    mem = (
        Part("render buffers", workers * RENDER_BUFFERS, "use fewer --workers"),
        Part("labels and candidates", workers * (per_worker - RENDER_BUFFERS),
             "lower dataset.chunk_size or dataset.shard_size"),
        Part("renderer", render_setup_bytes(image_shape[0]), "lower camera.size"),
        Part("fixed", FIXED, ""),
    )
    disk = (
        Part("images", n * img + shards * 128, "lower --n (dataset.n) or camera.size"),
        Part("labels", n * 16 + shards * 256, "lower --n (dataset.n)"),
        Part("manifest and preview", 8192 + shards * 512 + ((1 << 20) if preview else 0), ""),
    )
    return Footprint("gen-data", job, mem, disk, out)


# --------------------------------------------------------------------------- train / evaluate


def train_footprint(*, n_images: int, image_shape: tuple[int, int, int], batch: int, params: int,
                    train_per_image: int, infer_per_image: int, infer_batch: int = 1024,
                    out: Path | None = None) -> Footprint:
    """Memory and disk of ``percopt train``: a mini-batch through the network and back,
    the weights with their gradients and AdamW's two moments, the dataset's labels, and
    model.pt plus the checkpoint (weights and moments) on disk.

    ``train_per_image`` / ``infer_per_image``: the network's working bytes per image
    (activations kept for the backward pass, or one forward pass), from the perception
    package.
    """
    img = int(math.prod(image_shape))
    batch = max(1, min(batch, n_images))
    ib = max(1, min(infer_batch, n_images))
    job = f"{n_images:,} images, batches of {batch:,}"
    mem = (
        Part("mini-batch", batch * (img * 9 + train_per_image), "lower train.batch_size"),
        Part("inference batch", ib * (img * 5 + infer_per_image), ""),
        Part("weights, gradients, AdamW moments", 16 * params, "choose a smaller model (model.preset)"),
        Part("labels and split", n_images * 64, ""),
        Part("fixed", 256 << 20, ""),
    )
    disk = (
        Part("model.pt", 4 * params + (64 << 10), "choose a smaller model (model.preset)"),
        Part("checkpoint.pt", 12 * params + (64 << 10), "choose a smaller model (model.preset)"),
        Part("train.mcap and model.json", 1 << 20, ""),
    )
    return Footprint("train", job, mem, disk, out)


def evaluate_footprint(*, n_images: int, image_shape: tuple[int, int, int], batch: int, infer_per_image: int,
                       out: Path | None = None) -> Footprint:
    """Memory and disk of ``percopt evaluate``: one inference batch (images, their float copy,
    the network's working memory), per-image errors, evaluation.json and two figures."""
    img = int(math.prod(image_shape))
    batch = max(1, min(batch, n_images))
    job = f"{n_images:,} images, batches of {batch:,}"
    mem = (
        Part("inference batch", batch * (img * 5 + infer_per_image), "lower --batch-size"),
        Part("errors per image", n_images * 256, ""),
        Part("fixed", 256 << 20, ""),
    )
    disk = (Part("evaluation.json and figures", (2 << 20) + n_images * 8, ""),) if out is not None else ()
    return Footprint("evaluate", job, mem, disk, out)
