"""What ``percopt gen-data`` needs before it starts: each worker's buffers, the renderer, the files.

Beside :mod:`percopt_cli.io.dataset`, whose buffers and shards it sizes (tests/test_resources.py
checks it against the files and the ``tracemalloc`` peak of a small dataset).
"""

from __future__ import annotations

import math
from pathlib import Path

from percopt_cli.core.resources import FIXED, Footprint, Part
from percopt_cli.imaging.footprint import render_setup_bytes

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
