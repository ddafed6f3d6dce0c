"""``percopt train CONFIG [--data DATA_DIR] --out MODEL_DIR``: fit the perception network.

Parses, calls :func:`percopt_cli.io.train_job.train_model` (the API's ``train``
too) and prints: the time estimate, a progress bar in steps, the held-out metrics.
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
    prepare_kernels,
    progress_bar,
    set_threads,
)
from percopt_cli.cli.train_report import _print_metrics, print_eps, print_estimate, report  # noqa: F401 (evaluate's)
from percopt_cli.core.config import load_config
from percopt_cli.io.train_job import saved_lower_bound  # noqa: F401 (the name tests use)

DataOpt = Annotated[Optional[Path], typer.Option(
    "--data", metavar="DIR", show_default=False,
    help="Dataset directory (from `percopt gen-data`); without it, fresh images are rendered as training goes.")]
OutOpt = Annotated[Path, typer.Option("--out", metavar="DIR", help="Model directory to write.", show_default=False)]
StepsOpt = Annotated[Optional[int], typer.Option("--steps", metavar="N", help="Optimizer steps (default train.steps).")]
EpochsOpt = Annotated[Optional[int], typer.Option("--epochs", metavar="N", help="Epochs instead of steps.")]
BudgetOpt = Annotated[Optional[str], typer.Option(
    "--budget", metavar="DURATION", help="Wall-clock cap on the whole run, measurement included: 90s, 5m, 1h.")]


class _TrainBar:
    """The trainer's ``progress(**info)``: a bar in steps with steps/s and ETA, opened at the first step."""

    def __init__(self, quiet: bool) -> None:
        self.stack, self.quiet, self.advance, self.workdir = contextlib.ExitStack(), quiet, None, None

    def finishing(self, images: int) -> None:
        self.stack.close()  # the bar ends before the measurement's line
        if not self.quiet:
            err_console.print(f"measuring the held-out sets and the confidence threshold ({images:,} images) ...",
                              markup=False)

    def __call__(self, **info) -> None:
        if self.advance is None:
            self.advance = self.stack.enter_context(
                progress_bar("train", info["total_steps"], unit="step", enabled=not self.quiet))
            self.advance(info["step"] - 1)
        fields = {"loss": info["loss"], "img/s": f"{info['img_s']:,.0f}"}
        if "val_px" in info:
            fields.update(val_px=info["val_px"], val_mm=info["val_m"] * 1000)
        self.advance(1, **fields)


@handle_errors
def main(
    config: ConfigArg, out: OutOpt, data: DataOpt = None, steps: StepsOpt = None, epochs: EpochsOpt = None,
    budget: BudgetOpt = None,
    device: Annotated[Optional[str], typer.Option("--device", metavar="DEVICE", help="auto, cpu or cuda (default: train.device).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its checkpoint.")] = False,
    set_: SetOpt = None, seed: SeedOpt = None, force: ForceOpt = False, threads: ThreadsOpt = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
    no_space_check: NoSpaceCheckOpt = False, as_json: JsonOpt = False,
    live: Annotated[Optional[int], typer.Option("--live", metavar="PORT", help="Serve train.mcap over the Foxglove "
                                                "WebSocket protocol on 127.0.0.1:PORT when written (percopt[live]).")] = None,
) -> None:
    """Train p_hat (images -> position) on fresh images or a dataset; write model.pt, model.json, train.mcap."""
    cfg = load_config(config, set_, seed)
    claim(out, force)  # one writer of --out, before it is checked
    server = _live_server(live)  # a port in use is bad input before anything runs
    n_threads = set_threads(threads or cfg.train.threads)
    from percopt_cli.io.train_job import Hooks, train_model
    from percopt_cli.perception.run_dir import find_partial

    if resume and find_partial(out) is None:
        err_console.print(f"note: no checkpoint of {out} found; starting from the beginning", markup=False)
    bar = _TrainBar(quiet)
    with bar.stack:
        hooks = Hooks(check_resources=lambda fp: check_resources(fp, no_space_check), prepare_kernels=prepare_kernels,
                      on_estimate=None if quiet else print_estimate, progress=bar, on_finish=bar.finishing,
                      on_workdir=lambda d: setattr(bar, "workdir", d))
        try:
            result = train_model(cfg, out, data=data, steps=steps, epochs=epochs, budget=budget, device=device,
                                 force=force, resume=resume, hooks=hooks, threads=n_threads)
        except KeyboardInterrupt:
            bar.stack.close()
            err_console.print("interrupted before training started: nothing was written" if bar.workdir is None else
                              f"interrupted: checkpoint saved in {bar.workdir}; rerun the same command with "
                              "--resume to continue", markup=False)
            raise typer.Exit(130) from None
    if server is not None:
        with server:
            server.serve(out / "train.mcap", longest=10.0, announce=lambda line: err_console.print(line, markup=False))
    if as_json:
        from percopt_cli.cli.train_report import train_summary

        typer.echo(json.dumps(train_summary(result, out, data, n_threads), indent=2, allow_nan=False))
    else:
        report(result, out, data, n_threads, console)


def _live_server(port: int | None):
    """The ``--live`` server (listening from now on), or None (io/live.py)."""
    if port is None:
        return None
    from percopt_cli.io.live import LiveServer

    return LiveServer(port)
