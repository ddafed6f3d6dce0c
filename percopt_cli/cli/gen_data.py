"""``percopt gen-data CONFIG --out DATA_DIR`` and ``percopt gen-data --verify DATA_DIR``."""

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
    claim,
    console,
    handle_errors,
    lazy_progress,
    prepare_kernels,
    set_threads,
)
from percopt_cli.core.atomic import check_output_path
from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ArgumentError


def _verify(verify: Path, config: Path | None, set_, seed, as_json: bool) -> None:
    """``gen-data --verify DIR``: every SHA-256 and shape of an existing dataset (and its config, if given)."""
    from percopt_cli.io.dataset import check_compatible, verify_dataset

    manifest = verify_dataset(verify)
    if config is not None:
        check_compatible(manifest, load_config(config, set_, seed), source=f"{verify}/manifest.json")
    files = 3 * len(manifest.shards)
    h, w, _ = manifest.image_shape
    if as_json:
        typer.echo(json.dumps({"verified": str(verify), "ok": True, "n": manifest.n,
                               "image_shape": list(manifest.image_shape), "files": files}, indent=2))
        return
    typer.echo(f"ok: {verify}: {manifest.n} images {h}x{w}, {files} shard files match their SHA-256 and shapes")


@handle_errors
def main(
    config: Annotated[
        Optional[Path], typer.Argument(help="Experiment YAML file (optional with --verify).", show_default=False, metavar="CONFIG")
    ] = None,
    out: Annotated[Optional[Path], typer.Option("--out", metavar="DIR", help="Dataset directory to create.")] = None,
    n: Annotated[Optional[int], typer.Option("--n", metavar="N", help="Number of images (default: dataset.n).")] = None,
    seed: SeedOpt = None,
    workers: Annotated[
        Optional[int], typer.Option("--workers", metavar="N", help="Worker processes (default: dataset.workers); bytes do not depend on it.")
    ] = None,
    preview: Annotated[bool, typer.Option("--preview", help="Also write preview.png, a grid of labelled samples.")] = False,
    force: ForceOpt = False,
    set_: SetOpt = None,
    threads: ThreadsOpt = None,
    verify: Annotated[
        Optional[Path], typer.Option("--verify", metavar="DIR", help="Re-check every SHA-256 and shape of DATA_DIR instead.")
    ] = None,
    as_json: JsonOpt = False,
    no_space_check: NoSpaceCheckOpt = False,
) -> None:
    """Render the training set X_tr: images of the vehicle near the road, labelled with state and road cell."""
    from percopt_cli.io.dataset import check_fits, write_dataset

    if verify is not None:
        if out is not None:
            raise ArgumentError("--verify: checks an existing dataset; do not pass --out with it")
        return _verify(verify, config, set_, seed, as_json)
    if config is None:
        raise ArgumentError("CONFIG: missing; usage: percopt gen-data CONFIG --out DATA_DIR (or --verify DATA_DIR)")
    if out is None:
        raise ArgumentError("--out: missing; name the dataset directory to create")
    if n is not None and n < 1:
        raise ArgumentError(f"--n: must be a positive number of images (got {n})")
    if workers is not None and workers < 1:
        raise ArgumentError(f"--workers: must be at least 1 (got {workers})")
    cfg = load_config(config, set_, seed)
    claim(out, force)
    set_threads(threads)
    check_output_path(out, force, "output directory")
    total = cfg.dataset.n if n is None else n
    # a job that cannot fit is refused from the config alone, before numba and the renderer load
    check_fits(cfg, out, total, workers or cfg.dataset.workers, preview=preview, space_check=not no_space_check)
    from percopt_cli.imaging.render import Renderer

    prepare_kernels(Renderer.from_config(cfg))  # compiling is a step of its own: not in the rate below
    t0 = time.perf_counter()
    with lazy_progress("rendering", total, "images") as advance:
        manifest = write_dataset(cfg, out, n=n, workers=workers, force=force, preview=preview, progress=advance,
                                 space_check=not no_space_check)
    dt = time.perf_counter() - t0
    h, w, _ = manifest.image_shape
    if as_json:
        typer.echo(json.dumps({"out": str(out), "n": manifest.n, "image_shape": list(manifest.image_shape),
                               "shards": len(manifest.shards), "n_classes": manifest.n_classes, "seed": manifest.seed,
                               "seconds": round(dt, 3), "preview": str(out / "preview.png") if preview else None},
                              indent=2))
        return
    typer.echo(f"wrote {out}")
    extra = f", preview {out / 'preview.png'}" if preview else ""
    typer.echo(
        f"{manifest.n} images {h}x{w} in {len(manifest.shards)} shard(s), {manifest.n_classes} road-cell classes, "
        f"seed {manifest.seed}: {dt:.2f} s ({manifest.n / max(dt, 1e-9):,.0f} images/s){extra}"
    )


_ = console
