"""The training set X_tr of the paper: sampling, the sharded writer and reader, the manifest.

Positions are drawn uniformly from ``X_tr = X_eq + B[r_tr]`` -- the drivable region
dilated by ``dataset.r_tr`` (``Scene.road_distance(p) <= r_tr``) -- inside the part of
the camera view where the whole vehicle is visible, headings uniformly in (-pi, pi].
Each sample is labelled with its state ``(a, b, theta)`` (float32) and its road-cell
class (int32; the paper's 135 road-pixel labels, see :func:`percopt_cli.world.cells.road_cells`).

Layout on disk (DESIGN.md section 5): ``manifest.json`` and shards ``images-00000.npy``
(uint8 ``(n, H, W, 3)``), ``states-00000.npy`` (float32 ``(n, 3)``), ``cells-00000.npy``
(int32 ``(n,)``), each a plain ``np.save`` file that opens with ``np.load(mmap_mode="r")``
and none over 1 GiB.

Determinism: the images are cut into chunks of ``dataset.chunk_size``; chunk ``c`` draws
its positions and its randomization from ``SeedSequence(seed).spawn(n_chunks)[c]``, so
the bytes do not depend on how many workers draw them.  A worker writes whole shards
(in order, hashing as it writes); a chunk that straddles two shards is drawn by both
(its positions again, the randomization of the images before the shard skipped).
"""

from __future__ import annotations

import hashlib
import io
import math
import multiprocessing as mp
import signal
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from percopt_cli import __version__
from percopt_cli.core import resources
from percopt_cli.core.atomic import atomic_dir, check_output_path, output_lock
from percopt_cli.core.config import ExperimentConfig, config_hash, config_to_dict
from percopt_cli.core.errors import ArgumentError, ConfigError, DataError
from percopt_cli.imaging.render import Renderer
from percopt_cli.io.dataset_footprint import dataset_footprint
from percopt_cli.io.manifest import (  # noqa: F401 - check_compatible, COMPATIBLE_SECTIONS importable from here
    COMPATIBLE_SECTIONS,
    FORMAT_VERSION,
    MANIFEST,
    DatasetManifest,
    check_compatible,
    read_manifest,
)
from percopt_cli.world.camera import Camera
from percopt_cli.world.cells import CellTable, road_cells
from percopt_cli.world.sampling import acceptance as _acceptance
from percopt_cli.world.sampling import sample_states, sampling_box

__all__ = [
    "FORMAT_VERSION",
    "DatasetManifest",
    "Dataset",
    "write_dataset",
    "open_dataset",
    "verify_dataset",
    "check_compatible",
]

MAX_SHARD_BYTES = (1 << 30) - (1 << 20)  # every shard file stays under 1 GiB
PREVIEW = "preview.png"

Progress = Callable[..., None]


# --------------------------------------------------------------------------- plan and workers


@dataclass(frozen=True)
class _Plan:
    n: int
    seed: int
    chunk_size: int
    shard_size: int
    box: tuple[float, float, float, float]
    r_tr: float
    acceptance: float

    def shards(self) -> list[tuple[int, int, int]]:
        return [(i, s, min(self.shard_size, self.n - s)) for i, s in enumerate(range(0, self.n, self.shard_size))]

    @property
    def n_chunks(self) -> int:
        return -(-self.n // self.chunk_size)


@dataclass
class _State:
    plan: _Plan
    renderer: Renderer
    cells: CellTable
    outdir: Path
    seeds: list[np.random.SeedSequence]


_STATE: _State | None = None
_COUNTER: Any = None
_CALLBACK: Progress | None = None


def _report(k: int) -> None:
    if _COUNTER is not None:
        with _COUNTER.get_lock():
            _COUNTER.value += k
    elif _CALLBACK is not None:
        _CALLBACK(k)


def _worker_init(counter: Any) -> None:
    global _COUNTER
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and terminates the pool
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _COUNTER = counter


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _npy_header(shape: tuple[int, ...], dtype: np.dtype) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": shape}
    )
    return buf.getvalue()


def shard_names(i: int) -> dict[str, str]:
    return {"images": f"images-{i:05d}.npy", "states": f"states-{i:05d}.npy", "cells": f"cells-{i:05d}.npy"}


def _chunk_rngs(seed: np.random.SeedSequence) -> tuple[np.random.Generator, np.random.Generator]:
    """The chunk's two streams (positions, randomization): its children 0 and 1.

    Built from the spawn key, not with ``seed.spawn`` (which is stateful: a chunk drawn
    by two shards must get the same streams both times).
    """
    s_pos, s_img = (
        np.random.SeedSequence(seed.entropy, spawn_key=tuple(seed.spawn_key) + (k,), pool_size=seed.pool_size)
        for k in (0, 1)
    )
    return np.random.Generator(np.random.PCG64(s_pos)), np.random.Generator(np.random.PCG64(s_img))


_BUFFERS: dict[tuple[int, ...], list[np.ndarray]] = {}


def _buffers(shape: tuple[int, ...]) -> list[np.ndarray]:
    """This process's two render buffers of ``shape`` (uint8), made once."""
    if shape not in _BUFFERS:
        _BUFFERS.clear()
        _BUFFERS[shape] = [np.empty(shape, np.uint8) for _ in range(2)]
    return _BUFFERS[shape]


def _write_shard(job: tuple[int, int, int]) -> dict[str, Any]:
    """Draw and write shard ``i`` (images ``start .. start+count``); returns its manifest entry."""
    st = _STATE
    assert st is not None
    i, start, count = job
    plan, r = st.plan, st.renderer
    names = shard_names(i)
    states = np.empty((count, 3), np.float32)
    cells = np.empty(count, np.int32)
    h_img = hashlib.sha256()
    # Two buffers: one thread writes and hashes one (both release the GIL) while this one
    # renders into the other; a buffer is reused only once its write has finished. They are
    # kept for the process's next shard: a fresh 64 MB array costs the kernel ~1 us per
    # image to zero its pages on first touch.
    bufs = _buffers((4 * r.block,) + r.image_shape)
    pending: list[Future[None] | None] = [None, None]
    turn = 0

    def put(data: memoryview) -> None:
        f.write(data)
        h_img.update(data)

    with open(st.outdir / names["images"], "wb") as f, ThreadPoolExecutor(1) as io_thread:
        header = _npy_header((count,) + r.image_shape, np.uint8)
        put(memoryview(header))
        c0 = start // plan.chunk_size
        c1 = (start + count - 1) // plan.chunk_size
        for c in range(c0, c1 + 1):
            cs, ce = c * plan.chunk_size, min(plan.n, (c + 1) * plan.chunk_size)
            pos_rng, img_rng = _chunk_rngs(st.seeds[c])
            chunk = sample_states(r.scene, plan.box, plan.r_tr, ce - cs, pos_rng, plan.acceptance)
            chunk = chunk.astype(np.float32)
            lo, hi = max(start, cs), min(start + count, ce)
            r.skip(img_rng, lo - cs)
            part = chunk[lo - cs:hi - cs]
            states[lo - start:hi - start] = part
            step = bufs[0].shape[0]
            for s in range(0, part.shape[0], step):
                e = min(part.shape[0], s + step)
                done = pending[turn]
                if done is not None:
                    done.result()
                view = bufs[turn][: e - s]
                r.render(part[s:e].astype(np.float64), img_rng, out=view)
                pending[turn] = io_thread.submit(put, view.data)
                turn = 1 - turn
                # labels while the thread writes and hashes (row by row: the same as all at once)
                cells[lo - start + s:lo - start + e] = st.cells.label(part[s:e].astype(np.float64)[:, :2])
                _report(e - s)
        for done in pending:
            if done is not None:
                done.result()  # in submission order: the thread runs them one after another
    digests = {"images": h_img.hexdigest()}
    for key, arr in (("states", states), ("cells", cells)):
        data = _npy_bytes(arr)
        (st.outdir / names[key]).write_bytes(data)
        digests[key] = hashlib.sha256(data).hexdigest()
    return {"index": i, "start": start, "n": count, **names, "sha256": digests}


def _run_jobs(jobs: list[tuple[int, int, int]], workers: int, progress: Progress | None) -> list[dict[str, Any]]:
    global _CALLBACK, _COUNTER
    workers = max(1, min(workers, len(jobs)))
    if workers == 1:
        _CALLBACK, _COUNTER = progress, None
        try:
            return [_write_shard(j) for j in jobs]
        finally:
            _CALLBACK = None
    method = "fork" if "fork" in mp.get_all_start_methods() else None
    if method is None:  # pragma: no cover - Linux and macOS have fork
        _CALLBACK, _COUNTER = progress, None
        try:
            return [_write_shard(j) for j in jobs]
        finally:
            _CALLBACK = None
    ctx = mp.get_context(method)
    counter = ctx.Value("q", 0)
    pool = ctx.Pool(workers, initializer=_worker_init, initargs=(counter,))
    try:
        pending = pool.map_async(_write_shard, jobs, chunksize=1)
        seen = 0
        while True:
            pending.wait(0.1)
            now = counter.value
            if progress is not None and now > seen:
                progress(now - seen)
                seen = now
            if pending.ready():
                break
        results = pending.get()
        pool.close()
        pool.join()
        return results
    except BaseException:
        pool.terminate()
        pool.join()
        raise


# --------------------------------------------------------------------------- writer


def _write_preview(path: Path, ds: "Dataset", count: int = 16) -> None:
    """A grid of the first samples, x4, with the labelled position marked by a cyan cross."""
    import cv2

    k = min(count, ds.n)
    images, states, _ = ds.read(np.arange(k))
    cols = int(math.ceil(math.sqrt(k)))
    rows = int(math.ceil(k / cols))
    h, w = ds.image_shape[:2]
    z = max(1, 256 // max(h, w))
    grid = np.full((rows * (h * z + 4) + 4, cols * (w * z + 4) + 4, 3), 255, np.uint8)
    px = ds.camera.world_to_pixel(states[:, :2].astype(np.float64))
    for j in range(k):
        tile = cv2.resize(images[j], (w * z, h * z), interpolation=cv2.INTER_NEAREST)
        cu = (px[j, 0] + 0.5) * z - 0.5
        cv_ = (px[j, 1] + 0.5) * z - 0.5
        cv2.drawMarker(tile, (int(round(cu)), int(round(cv_))), (0, 255, 255), cv2.MARKER_CROSS, 3 * z, 1)
        r0, c0 = 4 + (j // cols) * (h * z + 4), 4 + (j % cols) * (w * z + 4)
        grid[r0:r0 + h * z, c0:c0 + w * z] = tile
    if not cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)):
        raise DataError(f"{path}: could not write the preview image")


def write_dataset(
    cfg: ExperimentConfig,
    out: Path,
    *,
    n: int | None = None,
    workers: int | None = None,
    force: bool = False,
    preview: bool = False,
    progress: Progress | None = None,
    space_check: bool = True,
) -> DatasetManifest:
    """Draw the dataset of ``cfg`` into the directory ``out`` (atomically) and return its manifest.

    Parameters
    ----------
    cfg : the experiment (scene, camera, render, dataset sections; ``seed``).
    out : the dataset directory to create; built under a temporary sibling and renamed
        when complete.
    n : number of images (default ``dataset.n``); workers : processes (default
        ``dataset.workers``; the bytes do not depend on it).
    force : replace an existing ``out``.  preview : also write ``preview.png``.
    progress : called with the number of images finished since the last call.
    space_check : refuse a dataset larger than the free space of ``out``'s volume.

    Raises
    ------
    ArgumentError, ConfigError, ResourceError
        Before anything is written (another writer of ``out``, a dataset that does not fit).
    """
    with output_lock(out):  # one writer: held from the first check of ``out`` to its rename
        return _write_dataset(cfg, Path(out), n=n, workers=workers, force=force, preview=preview,
                              progress=progress, space_check=space_check)


def check_fits(cfg: ExperimentConfig, out: Path, n: int, workers: int, *, preview: bool = False,
               space_check: bool = True, shard_size: int | None = None, acceptance: float = 1.0) -> None:
    """Refuse (ResourceError) a dataset of ``n`` images whose memory or disk does not fit; with the
    default ``acceptance`` a lower bound from the config alone (no renderer built)."""
    resources.check(dataset_footprint(
        n, (cfg.camera.size, cfg.camera.size, 3), shard_size=shard_size or cfg.dataset.shard_size,
        chunk_size=cfg.dataset.chunk_size, workers=workers, acceptance=acceptance, out=out, preview=preview),
        space_check=space_check)


def _write_dataset(cfg: ExperimentConfig, out: Path, *, n: int | None, workers: int | None, force: bool,
                   preview: bool, progress: Progress | None, space_check: bool) -> DatasetManifest:
    n = cfg.dataset.n if n is None else n
    workers = cfg.dataset.workers if workers is None else workers
    if not isinstance(n, int) or n < 1:
        raise ArgumentError(f"--n: must be a positive number of images (got {n})")
    if not isinstance(workers, int) or workers < 1:
        raise ArgumentError(f"--workers: must be at least 1 (got {workers})")
    out = Path(out)
    check_output_path(out, force, "output directory")

    def fits(shard_size: int, acceptance: float) -> None:
        check_fits(cfg, out, n, workers, preview=preview, space_check=space_check, shard_size=shard_size,
                   acceptance=acceptance)

    fits(cfg.dataset.shard_size, 1.0)  # a lower bound, from the config alone: before the renderer is built
    renderer = Renderer.from_config(cfg)
    scene, camera = renderer.scene, renderer.camera
    cells = road_cells(scene, camera, cfg.dataset.cells)
    if cells.n_classes == 0:
        raise ConfigError(
            "dataset.cells: no grid cell of the camera view is drivable enough to be a class; "
            "lower dataset.cells.min_road_fraction or check the camera and roads"
        )
    box = sampling_box(scene, camera, renderer.vehicle_margin())
    if not (box[0] < box[1] and box[2] < box[3]):
        raise ConfigError("camera: no part of the workspace shows the whole vehicle; check camera.center/extent")
    acc = _acceptance(scene, box, cfg.dataset.r_tr)
    if acc <= 0:
        raise ConfigError(
            f"dataset.r_tr: no position within {cfg.dataset.r_tr} m of the road lies inside the camera view "
            f"a in [{box[0]:.3g}, {box[1]:.3g}], b in [{box[2]:.3g}, {box[3]:.3g}]; enlarge r_tr or move the camera"
        )
    per_shard = max(1, MAX_SHARD_BYTES // renderer.image_bytes)
    shard_size = min(cfg.dataset.shard_size, per_shard)
    fits(shard_size, acc)
    plan = _Plan(n=n, seed=cfg.seed, chunk_size=cfg.dataset.chunk_size, shard_size=shard_size, box=box,
                 r_tr=cfg.dataset.r_tr, acceptance=acc)
    seeds = np.random.SeedSequence(cfg.seed).spawn(plan.n_chunks)
    resolved = config_to_dict(cfg)
    resolved["dataset"]["n"] = n
    resolved["dataset"].pop("workers", None)  # how many processes drew the data is not part of it

    # Load the compiled drawing kernels here, once: forked workers inherit them instead of
    # each loading them from numba's cache (a throwaway generator: the data do not change).
    renderer.render(np.array([[0.5 * (box[0] + box[1]), 0.5 * (box[2] + box[3]), 0.0]]), np.random.default_rng(0))

    global _STATE
    with atomic_dir(out, force=force) as tmp:
        _STATE = _State(plan=plan, renderer=renderer, cells=cells, outdir=tmp, seeds=seeds)
        try:
            shards = _run_jobs(plan.shards(), workers, progress)
        finally:
            _STATE = None
            _BUFFERS.clear()  # (drawn in this process when workers == 1)
        shards.sort(key=lambda s: s["index"])
        manifest = DatasetManifest(
            format_version=FORMAT_VERSION,
            percopt_version=__version__,
            config=resolved,
            config_hash=config_hash(resolved),
            seed=cfg.seed,
            n=n,
            image_shape=renderer.image_shape,
            camera=camera.to_dict(),
            cells=cells.to_dict(),
            n_classes=cells.n_classes,
            shards=tuple(shards),
            chunk_size=plan.chunk_size,
            shard_size=shard_size,
            r_tr=plan.r_tr,
            sampling_box=box,
            render=renderer.describe(),
        )
        if preview:
            _write_preview(tmp / PREVIEW, Dataset(tmp, manifest, "", *_open_shards(tmp, manifest, str(tmp))))
        (tmp / MANIFEST).write_bytes(manifest.to_json())  # last: its presence marks completion
    return manifest


# --------------------------------------------------------------------------- reader


def _open_shards(path: Path, manifest: DatasetManifest, source: str) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    images, states, cells = [], [], []
    problems = []
    h, w, c = manifest.image_shape
    total = 0
    for s in manifest.shards:
        k = int(s["n"])
        total += k
        for key, dtype, shape in (
            ("images", np.uint8, (k, h, w, c)),
            ("states", np.float32, (k, 3)),
            ("cells", np.int32, (k,)),
        ):
            f = path / str(s.get(key, ""))
            if not f.is_file():
                problems.append(f"{source}/{s.get(key)}: shard file is missing; regenerate the dataset")
                continue
            try:
                arr = np.load(f, mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError, EOFError) as exc:
                problems.append(f"{source}/{f.name}: not a readable .npy file ({exc}); regenerate the dataset")
                continue
            if arr.dtype != dtype or arr.shape != shape:
                problems.append(
                    f"{source}/{f.name}: holds {arr.dtype}{list(arr.shape)} but the manifest says "
                    f"{np.dtype(dtype)}{list(shape)}; regenerate the dataset"
                )
                continue
            {"images": images, "states": states, "cells": cells}[key].append(arr)
    if total != manifest.n and not problems:
        problems.append(f"{source}/{MANIFEST}: the shards hold {total} images but n is {manifest.n}")
    if problems:
        raise DataError(*problems)
    st = np.concatenate([np.asarray(a) for a in states]) if states else np.zeros((0, 3), np.float32)
    cl = np.concatenate([np.asarray(a) for a in cells]) if cells else np.zeros(0, np.int32)
    return images, st, cl


class Dataset:
    """A dataset directory opened for reading (shards memory-mapped).

    Attributes
    ----------
    path, manifest, n, image_shape, camera (:class:`Camera`), cells (:class:`CellTable`),
    manifest_hash (SHA-256 of ``manifest.json``), images (list of shard memmaps).
    """

    def __repr__(self) -> str:
        return f"<Dataset {str(self.path)!r}: {self.n:,} images {list(self.image_shape)}>"

    def __init__(self, path: Path, manifest: DatasetManifest, manifest_hash: str,
                 images: list[np.ndarray], states: np.ndarray, cells: np.ndarray) -> None:
        self.path = Path(path)
        self.manifest = manifest
        self.manifest_hash = manifest_hash
        self.n = manifest.n
        self.image_shape = tuple(manifest.image_shape)
        cam = manifest.camera
        self.camera = Camera(size=int(cam["size"]), center=tuple(cam["center"]), extent=float(cam["extent"]))
        self.cells = CellTable.from_dict(manifest.cells)
        self.images = images
        self._states = states
        self._cells = cells
        sizes = [a.shape[0] for a in images]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

    def __len__(self) -> int:
        return self.n

    def states(self) -> np.ndarray:
        """All states ``(N, 3)`` float32: a, b, theta."""
        return self._states

    def cell_labels(self) -> np.ndarray:
        """All road-cell classes ``(N,)`` int32."""
        return self._cells

    def read(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Images ``(k, H, W, 3)`` uint8, states ``(k, 3)`` float32, cells ``(k,)`` int32 of ``indices``.

        Reads each shard once, in increasing index order (sorted or random indices alike).
        """
        idx = np.asarray(indices, dtype=np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= self.n):
            raise IndexError(f"dataset index out of range [0, {self.n}): {idx.min()}..{idx.max()}")
        out = np.empty((idx.size,) + self.image_shape, np.uint8)
        if idx.size:
            order = np.argsort(idx, kind="stable")
            sidx = idx[order]
            shard = np.searchsorted(self.offsets, sidx, side="right") - 1
            cuts = np.flatnonzero(np.diff(shard)) + 1
            for seg_lo, seg_hi in zip(np.r_[0, cuts], np.r_[cuts, sidx.size], strict=True):
                s = int(shard[seg_lo])
                local = sidx[seg_lo:seg_hi] - self.offsets[s]
                dst = order[seg_lo:seg_hi]
                mm = self.images[s]
                contiguous_src = local[-1] - local[0] + 1 == local.size
                contiguous_dst = dst[-1] - dst[0] + 1 == dst.size and (dst.size < 2 or np.all(np.diff(dst) == 1))
                if contiguous_dst:
                    target = out[dst[0]:dst[-1] + 1]
                    if contiguous_src:
                        target[...] = mm[local[0]:local[-1] + 1]
                    else:
                        np.take(mm, local, axis=0, out=target, mode="clip")
                else:
                    out[dst] = mm[local[0]:local[-1] + 1] if contiguous_src else mm[local]
        return out, self._states[idx], self._cells[idx]

    def check_compatible(self, cfg: ExperimentConfig) -> None:
        """:func:`check_compatible` naming this dataset's manifest."""
        check_compatible(self.manifest, cfg, source=f"{self.path}/{MANIFEST}")


def open_dataset(path: Path, verify: bool = False) -> Dataset:
    """Open a dataset directory: manifest read, shard shapes checked, shards memory-mapped.

    ``verify`` also re-checks every SHA-256 (reads every byte).  Raises :class:`DataError`.
    """
    path = Path(path)
    if verify:
        verify_dataset(path)
    manifest, raw = read_manifest(path)
    images, states, cells = _open_shards(path, manifest, str(path))
    return Dataset(path, manifest, hashlib.sha256(raw).hexdigest(), images, states, cells)


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(1 << 24)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def verify_dataset(path: Path) -> DatasetManifest:
    """Re-check what ``train`` reads: the manifest's schema, every shard's shape, SHA-256,
    finite states and labels among the ``n_classes`` cells; returns the manifest or raises DataError."""
    path = Path(path)
    manifest, _ = read_manifest(path)
    _, states, labels = _open_shards(path, manifest, str(path))  # shapes and dtypes
    problems = []
    if states.size and not np.isfinite(states).all():
        problems.append(f"{path}: {int((~np.isfinite(states)).any(axis=1).sum())} states are not finite; regenerate it")
    if labels.size and (labels.min() < 0 or labels.max() >= max(manifest.n_classes, 1)):
        problems.append(f"{path}: road-cell labels span {labels.min()}..{labels.max()}, outside the manifest's "
                        f"{manifest.n_classes} cells; regenerate the dataset")
    for s in manifest.shards:
        for key in ("images", "states", "cells"):
            f = path / s[key]
            want = s.get("sha256", {}).get(key)
            got = _file_sha256(f)
            if got != want:
                problems.append(f"{f}: SHA-256 is {got[:16]}... but the manifest says {str(want)[:16]}...; the file is corrupt, regenerate the dataset")
    if problems:
        raise DataError(*problems)
    return manifest
