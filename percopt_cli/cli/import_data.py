"""``percopt import-data IMAGES_DIR LABELS.csv --out DATA_DIR``: your own images as a dataset."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from percopt_cli.cli.common import (
    ForceOpt,
    JsonOpt,
    NoSpaceCheckOpt,
    SeedOpt,
    SetOpt,
    ThreadsOpt,
    check_resources,
    claim,
    handle_errors,
    lazy_progress,
    set_threads,
)


def _footprint(cfg, n: int, out: Path):
    """The dataset's files for ``n`` images of the config's camera (the shards' exact size)."""
    import dataclasses

    from percopt_cli.io.dataset_footprint import dataset_footprint

    size = int(cfg.camera.size)
    fp = dataset_footprint(n, (size, size, 3), shard_size=cfg.dataset.shard_size, chunk_size=1, workers=1,
                           acceptance=1.0, out=out)
    return dataclasses.replace(fp, command="import-data", memory=fp.memory[-1:])


@handle_errors
def main(
    images: Annotated[Path, typer.Argument(help="Folder of .png/.jpg/.jpeg images.", show_default=False,
                                           metavar="IMAGES_DIR")],
    labels: Annotated[Path, typer.Argument(help="CSV with a header: image, a, b, theta (metres, radians).",
                                           show_default=False, metavar="LABELS.csv")],
    out: Annotated[Path, typer.Option("--out", metavar="DIR", help="Dataset directory to create.", show_default=False)],
    config: Annotated[
        Optional[Path], typer.Option("--config", metavar="CONFIG", help="Experiment YAML: the camera and scene the images come from "
                                                      "(default: the built-in roundabout).")
    ] = None,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    force: ForceOpt = False,
    no_space_check: NoSpaceCheckOpt = False,
    threads: ThreadsOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Turn a folder of images and a CSV of their states into a dataset that train and evaluate read."""
    from percopt_cli.core.config import load_config
    from percopt_cli.io.import_images import import_images, read_labels

    cfg = load_config(config, set_, seed)
    claim(out, force)  # one writer of --out, before it is checked
    set_threads(threads)  # OpenCV's image decoding
    total = len(read_labels(labels).names)  # bad labels are reported before a bar is drawn
    check_resources(_footprint(cfg, total, out), no_space_check)
    t0 = time.perf_counter()
    with lazy_progress("importing", total, "images") as advance:
        manifest = import_images(cfg, images, labels, out, force=force, progress=advance)
    dt = time.perf_counter() - t0
    h, w, _ = manifest.image_shape
    if as_json:
        typer.echo(json.dumps({"out": str(out), "n": manifest.n, "image_shape": list(manifest.image_shape),
                               "shards": len(manifest.shards), "n_classes": manifest.n_classes,
                               "seconds": round(dt, 3)}, indent=2))
        return
    typer.echo(f"wrote {out}")
    typer.echo(f"{manifest.n} images {h}x{w} in {len(manifest.shards)} shard(s), {manifest.n_classes} road-cell "
               f"classes: {dt:.2f} s ({manifest.n / max(dt, 1e-9):,.0f} images/s)")
