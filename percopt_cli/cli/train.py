"""``percopt train CONFIG [--data DATA_DIR] --out MODEL_DIR``: fit the perception network.

Without ``--data`` the images are rendered from the config as training goes (fresh images,
no dataset written first); with it, a dataset of ``percopt gen-data`` is read.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from percopt_cli.cli.common import (
    ConfigArg,
    ForceOpt,
    JsonOpt,
    NoSpaceCheckOpt,
    SeedOpt,
    SetOpt,
    ThreadsOpt,
    check_resources,
    claim,
    console,
    err_console,
    handle_errors,
    progress_bar,
)
from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ArgumentError

DataOpt = Annotated[
    Optional[Path],
    typer.Option("--data", metavar="DIR", help="Dataset directory (from `percopt gen-data`); without it, fresh images "
                 "are rendered from the config as training goes.", show_default=False),
]
OutOpt = Annotated[Path, typer.Option("--out", metavar="DIR", help="Model directory to write.", show_default=False)]


def train_summary(result, out: Path, data: Path | None) -> dict:
    """``train --json``: what was trained, on what, for how long, and its held-out errors and eps."""
    return {"out": str(out), "architecture": result.architecture.to_dict(),
            "training_data": str(data) if data is not None else "fresh images",
            "steps": result.steps, "epochs": result.epochs, "stopped_by": result.stopped_by,
            "elapsed_s": result.elapsed_s, "resumed": result.resumed, "metrics": result.metrics,
            "eps_hat": result.eps_hat, "eps_levels": result.eps_levels}


def _print_metrics(title: str, m: dict) -> None:
    console.print(f"[bold]{title}[/bold] ({m.get('n', 0)} images)")
    if not m.get("n"):
        return
    console.print("            mean    median    p95       p99       max")
    for unit, scale in (("px", 1.0), ("mm", 1000.0)):
        key = "px" if unit == "px" else "m"
        vals = "  ".join(f"{m[f'{s}_{key}'] * scale:8.4f}" for s in ("mean", "median", "p95", "p99", "max"))
        console.print(f"  {unit:<4}  {vals}")


def print_eps(eps: dict) -> None:
    if eps.get("eps_hat_m") is None:
        console.print(
            f"eps_hat: not available at confidence {eps['confidence']:.4g}: {eps['n_calibration']} calibration "
            f"images are too few (need >= {eps['rank']}); use more images or a larger train.delta"
        )
        return
    console.print(
        f"eps_hat = {eps['eps_hat_m']:.6g} m ({eps['eps_hat_px']:.4g} px) at confidence {eps['confidence']:.4g} "
        f"(split conformal, rank {eps['rank']} of {eps['n_calibration']} calibration residuals)"
    )


def saved_lower_bound(model_cfg, image_size: int) -> int:
    """Bytes per image that training's backward pass keeps at least, from the config alone (no
    torch): every basic block of stage ``i`` (``width 2^i`` channels at ``image_size /
    (stem_stride 2^i)``, perception/model.py) keeps four float32 maps of that size -- each
    3x3 convolution's input and its batch norm's input -- counted at the block's output size."""
    side = max(1, int(image_size) // int(model_cfg.stem_stride))
    w = int(model_cfg.width)
    return sum(16 * n * (w << i) * max(1, side >> i) ** 2 for i, n in enumerate(model_cfg.depth))


def lower_bound(cfg, ds=None):
    """A lower bound of training's memory (:func:`saved_lower_bound` per image of a mini-batch, no
    larger than the training split can fill; nothing else counted); the exact check
    (:func:`train_footprint`) follows once the network is known."""
    from percopt_cli.core import resources

    size, batch = int(cfg.camera.size), int(cfg.train.batch_size)
    if ds is not None:  # the training split holds at least n (1 - val - calibration - test) images, less rounding
        batch = max(1, min(batch, int(ds.n * (1.0 - sum(cfg.train.split))) - 3))
    part = resources.Part("the backward pass of a mini-batch (at least)", batch * saved_lower_bound(cfg.model, size),
                          "lower train.batch_size or choose a smaller model (model.preset)")
    return resources.Footprint("train", f"mini-batches of {batch:,} images", (part,))


def train_footprint(cfg, source, arch, out: Path):
    """Memory and disk of training ``arch`` on ``source`` (a dataset, or fresh images: their
    labels and held-out sets; :func:`percopt_cli.perception.footprint.train_footprint`)."""
    from percopt_cli.perception.footprint import network_footprint, train_footprint

    net = network_footprint(arch)
    size = int(source.camera.size)
    return train_footprint(n_images=sum(source.sizes().values()), image_shape=(size, size, 3),
                           batch=cfg.train.batch_size, params=net.params, train_per_image=net.train_per_image,
                           infer_per_image=net.infer_per_image, out=out)


def _schedule(cfg, budget: str | None, epochs: int | None, device: str | None):
    """``(epochs, budget seconds, device)``: the command line's, else the config's ``train`` section."""
    from percopt_cli.perception.train import parse_budget, resolve_device

    if epochs is None and budget is None:
        epochs = cfg.train.epochs
        budget_s = None if epochs is not None else parse_budget(cfg.train.budget, "train.budget")
    else:
        budget_s = parse_budget(budget) if budget is not None else None
    dev = resolve_device(device, "--device") if device else resolve_device(cfg.train.device, "train.device")
    return epochs, budget_s, dev


class _TrainBar:
    """The trainer's ``progress(**info)``: a bar in steps (``--epochs``) or seconds (a budget),
    opened at the first step (a resumed run starts part-way)."""

    def __init__(self, stack: contextlib.ExitStack, quiet: bool) -> None:
        self.stack, self.quiet = stack, quiet
        self.advance = None
        self.elapsed = 0.0
        self.workdir: Path | None = None

    def finishing(self, images: int) -> None:
        """Training is done: say that the held-out sets are being measured (the bar has ended)."""
        if not self.quiet:
            err_console.print(f"measuring the held-out sets and the confidence threshold ({images:,} images) ...",
                              markup=False)

    def __call__(self, **info) -> None:
        if self.advance is None:
            if info["total_steps"] is not None:
                self.advance = self.stack.enter_context(
                    progress_bar("train", info["total_steps"], unit="step", enabled=not self.quiet))
                self.advance(info["step"] - 1)
            else:
                self.advance = self.stack.enter_context(
                    progress_bar("train (s)", int(round(info["budget"])), unit="s", enabled=not self.quiet))
        fields = {"loss": info["loss"], "img/s": f"{info['img_s']:,.0f}"}
        if "val_px" in info:
            fields.update(val_px=info["val_px"], val_mm=info["val_m"] * 1000)
        if info["total_steps"] is not None:
            self.advance(1, **fields)
        else:
            self.advance(info["elapsed"] - self.elapsed, **fields)
            self.elapsed = info["elapsed"]


@handle_errors
def main(
    config: ConfigArg,
    out: OutOpt,
    data: DataOpt = None,
    budget: Annotated[Optional[str], typer.Option("--budget", metavar="DURATION", help="Wall-clock training budget: 90s, 5m, 1h.")] = None,
    epochs: Annotated[Optional[int], typer.Option("--epochs", metavar="N", min=1, help="Train this many epochs (deterministic).")] = None,
    device: Annotated[Optional[str], typer.Option("--device", metavar="DEVICE", help="auto, cpu or cuda (default: train.device).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its checkpoint.")] = False,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    force: ForceOpt = False,
    threads: ThreadsOpt = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
    no_space_check: NoSpaceCheckOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Train p_hat (images -> position) on fresh images or a dataset; write model.pt, model.json, train.mcap."""
    from percopt_cli.io.dataset import open_dataset

    cfg = load_config(config, set_, seed)
    if budget is not None and epochs is not None:
        raise ArgumentError("--budget and --epochs: give one of them, not both")
    claim(out, force)  # one writer of --out, before it is checked
    ds = None
    if data is not None:
        ds = open_dataset(data, verify=True)  # checksums too: training reads every image anyway
        ds.check_compatible(cfg)
    check_resources(lower_bound(cfg, ds), no_space_check)  # a job that cannot fit: refused before torch loads
    epochs, budget_s, dev = _schedule(cfg, budget, epochs, device)

    from percopt_cli.cli.common import set_threads

    n_threads = set_threads(threads or cfg.train.threads)
    from percopt_cli.perception.sources import DatasetSource, FreshSource
    from percopt_cli.perception.train import Trainer, find_partial, resumable_dir, set_torch_threads

    set_torch_threads(n_threads)
    # Every check that can fail on the input runs before the output directory exists.
    source = FreshSource(cfg) if ds is None else DatasetSource(ds, cfg)
    trainer = Trainer(cfg, source, out, epochs=epochs, budget_s=budget_s, device=dev)  # architecture, calibration size
    check_resources(train_footprint(cfg, source, trainer.arch, out), no_space_check)
    if ds is None:  # fresh images: compiling the renderer's kernels is a step of its own, before training's clock
        from percopt_cli.cli.common import prepare_kernels

        for sampler in (source.sampler, source.hard):
            if sampler is not None:
                prepare_kernels(sampler.renderer)
    if resume and find_partial(out) is None:
        err_console.print(f"note: no checkpoint of {out} found; starting from the beginning", markup=False)

    with contextlib.ExitStack() as stack:
        progress = _TrainBar(stack, quiet)
        try:
            with resumable_dir(out, force=force, resume=resume) as workdir:
                progress.workdir = workdir
                result = Trainer(cfg, source, workdir, epochs=epochs, budget_s=budget_s, device=dev,
                                 progress=progress, on_finish=progress.finishing).fit()
                from percopt_cli.io.trainlog import train_log_metadata, write_train_log

                write_train_log(workdir / "train.mcap", result.history, metadata=train_log_metadata(result, ds))
        except KeyboardInterrupt:
            stack.close()
            err_console.print(f"interrupted: checkpoint saved in {progress.workdir}; rerun the same command with "
                              "--resume to continue", markup=False)
            raise typer.Exit(130) from None
    _report(result, out, data, as_json)


def _report(result, out: Path, data: Path | None, as_json: bool) -> None:
    """What was trained, its held-out metrics and eps_hat (or ``--json``)."""
    if as_json:
        typer.echo(json.dumps(train_summary(result, out, data), indent=2, allow_nan=False))
        return
    console.print(
        f"trained {result.architecture.head} model on {'fresh images' if data is None else data} "
        f"({result.steps} steps, {result.epochs:.3g} epochs, "
        f"{result.elapsed_s:.1f} s{', resumed' if result.resumed else ''}) -> {out}"
    )
    _print_metrics("test split", result.metrics["test"])
    print_eps(result.eps_hat)
