"""``percopt import-data IMAGES_DIR LABELS.csv --out DATA_DIR``: your own images as a dataset."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from percopt_cli.cli.common import ForceOpt, SeedOpt, SetOpt, handle_errors, progress_bar


@handle_errors
def main(
    images: Annotated[Path, typer.Argument(help="Folder of .png/.jpg/.jpeg images.", show_default=False,
                                           metavar="IMAGES_DIR")],
    labels: Annotated[Path, typer.Argument(help="CSV with a header: image, a, b, theta (metres, radians).",
                                           show_default=False, metavar="LABELS.csv")],
    out: Annotated[Path, typer.Option("--out", help="Dataset directory to create.", show_default=False)],
    config: Annotated[
        Optional[Path], typer.Option("--config", help="Experiment YAML: the camera and scene the images come from "
                                                      "(default: the built-in roundabout).")
    ] = None,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    force: ForceOpt = False,
) -> None:
    """Turn a folder of images and a CSV of their states into a dataset that train and evaluate read."""
    from percopt_cli.core.config import load_config
    from percopt_cli.io.import_images import import_images, read_labels

    cfg = load_config(config, set_, seed)
    total = len(read_labels(labels).names)  # bad labels are reported before a bar is drawn
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        bar: list = []

        def advance(k: int) -> None:
            if not bar:
                bar.append(stack.enter_context(progress_bar("importing", total=total, unit="images")))
            bar[0](k)

        manifest = import_images(cfg, images, labels, out, force=force, progress=advance)
    dt = time.perf_counter() - t0
    h, w, _ = manifest.image_shape
    typer.echo(f"wrote {out}")
    typer.echo(f"{manifest.n} images {h}x{w} in {len(manifest.shards)} shard(s), {manifest.n_classes} road-cell "
               f"classes: {dt:.2f} s ({manifest.n / max(dt, 1e-9):,.0f} images/s)")
