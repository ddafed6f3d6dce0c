"""``percopt evaluate MODEL_DIR --data DATA_DIR [--out DIR]``: a model's errors on any dataset."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from percopt_cli.cli.common import (
    ForceOpt,
    NoSpaceCheckOpt,
    ThreadsOpt,
    check_resources,
    claim,
    console,
    handle_errors,
    progress_bar,
)
from percopt_cli.cli.train import _print_metrics, print_eps


@handle_errors
def main(
    model_dir: Annotated[Path, typer.Argument(help="Model directory (from `percopt train`).", show_default=False, metavar="MODEL_DIR")],
    data: Annotated[Path, typer.Option("--data", metavar="DIR", help="Dataset directory to evaluate on.", show_default=False)],
    out: Annotated[
        Optional[Path], typer.Option("--out", metavar="DIR", help="Write evaluation.json and error_map.png into this directory.")
    ] = None,
    delta: Annotated[
        Optional[float], typer.Option("--delta", metavar="DELTA", min=1e-9, max=0.999999, help="Miscoverage of eps_hat (default: the model's).")
    ] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", metavar="N", min=1, help="Inference batch size.")] = 1024,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    force: ForceOpt = False,
    threads: ThreadsOpt = None,
    no_space_check: NoSpaceCheckOpt = False,
) -> None:
    """Position errors (mean, median, p95, p99, max; m and px) and a conformal eps_hat on a dataset."""
    from percopt_cli.cli.common import set_threads
    from percopt_cli.core.atomic import atomic_dir
    from percopt_cli.core.errors import ModelError
    from percopt_cli.io.dataset import open_dataset
    from percopt_cli.perception.estimators import _first_difference, json_short
    from percopt_cli.perception.model import META_FILE, load_model_dir

    if out is not None:
        claim(out, force)
    n_threads = set_threads(threads)
    from percopt_cli.perception.train import set_torch_threads

    set_torch_threads(n_threads)
    model, meta = load_model_dir(model_dir)
    ds = open_dataset(data, verify=True)
    where = Path(model_dir) / META_FILE
    cam = ds.camera.to_dict()
    for key in ("size", "center", "extent"):
        if _first_difference(meta["camera"].get(key), cam[key]) is not None:
            raise ModelError(
                f"{where}: camera.{key} is {json_short(meta['camera'].get(key))} but the dataset {data} has "
                f"{json_short(cam[key])}; evaluate on data rendered with the model's camera"
            )

    from percopt_cli.core import resources
    from percopt_cli.perception.footprint import model_footprint

    net = model_footprint(model)
    check_resources(resources.evaluate_footprint(n_images=ds.n, image_shape=ds.image_shape, batch=batch_size,
                                                 infer_per_image=net.infer_per_image, out=out), no_space_check)

    from percopt_cli.perception.metrics import error_map_figure
    from percopt_cli.perception.train import evaluate

    same = meta.get("dataset", {}).get("manifest_hash") == ds.manifest_hash
    total = len(meta["split"]["test"]) if same and "split" in meta else ds.n
    import time

    from percopt_cli.perception.compare import comparison_rows, evaluate_centroid, evaluation_indices, format_table

    t_net = time.perf_counter()
    with progress_bar("evaluate", total, unit="img", enabled=not as_json) as advance:
        ev = evaluate(model, meta, ds, delta=delta, batch_size=batch_size, progress=advance)
    t_net = time.perf_counter() - t_net
    # the classical baseline on the same images (docs/perception-difficulty.md)
    test_idx, cal_idx = evaluation_indices(meta, ds)
    n_net = test_idx.size + (0 if cal_idx is test_idx else cal_idx.size)
    with progress_bar("centroid baseline", test_idx.size, unit="img", enabled=not as_json) as advance:
        base = evaluate_centroid(ds, test_idx, cal_idx, ev.eps_hat["delta"], progress=advance)
    comparison = comparison_rows(ev.metrics, ev.eps_hat, n_net / t_net if t_net > 0 else None, base)
    record = {"model": str(model_dir), "data": str(data), "dataset_manifest_hash": ds.manifest_hash, **ev.to_dict()}
    record["baseline"] = base.to_dict()
    record["comparison"] = comparison
    if out is not None:
        with atomic_dir(out, force=force) as tmp:
            (tmp / "evaluation.json").write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
            error_map_figure(tmp / "error_map.png", ev.positions, ev.errors_m, ds.camera,
                             title=f"{Path(model_dir).name} on {Path(data).name}: error over the road")
            error_map_figure(tmp / "error_map_centroid.png", base.positions, base.errors_m, ds.camera,
                             title=f"centroid baseline on {Path(data).name}: error over the road")
    if as_json:
        typer.echo(json.dumps(record, indent=1))
        return
    console.print(f"{model_dir} on {data}: {ev.subset}")
    _print_metrics("errors", ev.metrics)
    print_eps(ev.eps_hat)
    for line in format_table(comparison):
        console.print(line, highlight=False)
    if ev.model_eps_hat_m is not None and ev.model_eps_coverage is not None:
        console.print(
            f"the model's stored eps_hat {ev.model_eps_hat_m:.6g} m covers {ev.model_eps_coverage:.2%} of these images"
        )
    if out is not None:
        console.print(f"wrote {out}/evaluation.json, {out}/error_map.png and {out}/error_map_centroid.png")
