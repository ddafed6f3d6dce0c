"""``percopt evaluate MODEL_DIR [--data DATA_DIR] [--fresh N] [--out DIR]``: a model's error tail, calibration
and confidence on held-out and on fresh images (:func:`percopt_cli.perception.evaluate.evaluate`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from percopt_cli.cli.common import (
    ForceOpt,
    NoSpaceCheckOpt,
    ThreadsOpt,
    choices,
    claim,
    console,
    handle_errors,
    prepare_kernels,
    progress_bar,
    set_threads,
)
from percopt_cli.cli.train import _print_metrics, print_eps
from percopt_cli.perception.evaluate import FRESH_DEFAULT


def _backends(incomplete: str) -> list[str]:
    """Completion of --backend: perception.backend's values (the schema's; torch stays unloaded)."""
    from percopt_cli.cli.common import complete_set

    return [v.split("=", 1)[1] for v in complete_set(f"perception.backend={incomplete}")]


@handle_errors
def main(
    model_dir: Annotated[Path, typer.Argument(help="Model directory (from `percopt train`).", show_default=False,
                                              metavar="MODEL_DIR")],
    data: Annotated[
        Optional[Path], typer.Option("--data", metavar="DIR", help="Dataset directory to evaluate on (the held-out "
                                     "split of the model's own dataset, else every image).", show_default=False)
    ] = None,
    fresh: Annotated[int, typer.Option("--fresh", metavar="N", min=0, help="Also evaluate on this many fresh images "
                                       "rendered from the model's scene (0: none).")] = FRESH_DEFAULT,
    seed: Annotated[int, typer.Option("--seed", metavar="SEED", help="Seed of the fresh images (a stream no training "
                                      "uses).")] = 0,
    out: Annotated[
        Optional[Path], typer.Option("--out", metavar="DIR", help="Write evaluation.json and the figures into this "
                                     "directory.")
    ] = None,
    delta: Annotated[
        Optional[float], typer.Option("--delta", metavar="DELTA", min=1e-9, max=0.999999, help="Miscoverage of eps_hat (default: the model's).")
    ] = None,
    reject_below: Annotated[
        Optional[str], typer.Option("--reject-below", metavar="C", help="Confidence threshold to report, a number "
                                    "in [0, 1] or auto (the model's own, from its calibration images; default: "
                                    "perception.reject_below's default).")
    ] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", metavar="N", min=1, help="Inference batch size.")] = 1024,
    device: Annotated[Optional[str], typer.Option("--device", metavar="DEVICE", autocompletion=choices("auto", "cpu", "cuda"),
                                                  help="auto, cpu or cuda (default cpu).")] = None,
    backend: Annotated[str, typer.Option("--backend", metavar="NAME", autocompletion=_backends, help="Inference backend to evaluate (eager: the "
                                         "fp32 reference; int8 shows quantization's cost on the tail; "
                                         "docs/perception.md).")] = "eager",
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    force: ForceOpt = False,
    threads: ThreadsOpt = None,
    no_space_check: NoSpaceCheckOpt = False,
) -> None:
    """Error tail (mean, p50, p99, p99.9, max, share > 1 and > 2 px), eps_hat per level and the confidence."""
    from percopt_cli.perception.modelfile import precheck

    if out is not None:
        claim(out, force)  # one writer of --out, before it is checked
    precheck(model_dir)  # model.json, the architecture's memory, model.pt's sizes: before torch is imported

    from percopt_cli.core.errors import ArgumentError
    from percopt_cli.io.dataset import open_dataset
    from percopt_cli.perception.backends import CHOICES
    from percopt_cli.perception.estimators import NetworkEstimator
    from percopt_cli.perception.evaluate import evaluate, parse_reject_below
    from percopt_cli.perception.train import resolve_device, set_torch_threads

    if data is None and fresh == 0:
        raise ArgumentError("--fresh 0 without --data: nothing to evaluate; give --data DIR or --fresh N")
    thr = parse_reject_below(reject_below, "--reject-below")
    set_torch_threads(set_threads(threads))
    if backend not in CHOICES:
        raise ArgumentError(f"--backend {backend!r}: expected one of {', '.join(CHOICES)}")
    est = NetworkEstimator.load(model_dir, device=resolve_device(device or "cpu", "--device"), batch_size=batch_size,
                                backend=backend)
    ds = open_dataset(data, verify=True) if data is not None else None
    ev = evaluate(est, model_dir, dataset=ds, data=data, fresh=fresh, seed=seed, delta=delta, reject_below=thr,
                  out=out, force=force, space_check=not no_space_check, prepare=prepare_kernels,
                  progress=lambda what, n: progress_bar(what, n, unit="img", enabled=not as_json))
    if as_json:
        typer.echo(json.dumps(ev.record, indent=1))
        return
    _print(ev.record, ev.sets, model_dir, out, ev.written)


def _print(record: dict, sets, model_dir, out, written: list[str]) -> None:
    from percopt_cli.perception.compare import format_table

    for s in sets:
        t = s.summary["tail"]
        console.print(f"[bold]{model_dir}: {s.name}[/bold]")
        console.print(f"  mean {t['mean_px']:.4f} px, p50 {t['p50_px']:.4f}, p99 {t['p99_px']:.4f}, "
                      f"p99.9 {t['p99.9_px']:.4f}, max {t['max_px']:.4f} px; > 1 px {t['share_over_1px']:.2%}, "
                      f"> 2 px {t['share_over_2px']:.2%} ({t['n']:,} images)", highlight=False)
        print_eps(s.summary["eps_hat"])
        lv = s.summary["eps_hat_levels"]
        console.print("  eps_hat per level: " + "; ".join(
            f"delta {k}: " + (f"{v['eps_hat_px']:.3f} px" if v["eps_hat_m"] is not None else f"needs {v['needed']:,} images")
            for k, v in lv.items()), highlight=False)
        cov = s.summary["model_eps_hat_coverage"]
        if cov:
            console.print("  the model's eps_hat covers: " + "; ".join(
                f"delta {k}: {v:.4%}" for k, v in cov.items() if v is not None), highlight=False)
        at = s.summary["confidence"]["at_reject_below"]
        kept = (f"accepted max {at['max_px']:.3f} px, p99.9 {at['p99.9_px']:.3f} px, "
                f"{at['accepted_over_2px']} accepted > 2 px" if at["accepted"] else "none accepted")
        console.print(f"  confidence >= {s.summary['confidence']['reject_below']:g}: {at['rejected_share']:.2%} held; "
                      + kept, highlight=False)
    if "comparison" in record:
        _print_metrics("errors", record["metrics"])
        for line in format_table(record["comparison"]):
            console.print(line, highlight=False)
    if out is not None:
        console.print(f"wrote {', '.join(f'{out}/{n}' for n in written)}")
