"""``percopt simulate CONFIG [--model MODEL_DIR] --out RUN_DIR``: Algorithm 1 in closed loop."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich import box
from rich.table import Table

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
from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ArgumentError
from percopt_cli.io.rundir import model_hash  # noqa: F401 - importable from here as before

ModelOpt = Annotated[
    Optional[Path],
    typer.Option("--model", metavar="DIR", help="Model directory written by percopt train; given alone (no --set perception.kind=...) it sets perception.kind: network and says so."),
]
OutOpt = Annotated[Path, typer.Option("--out", metavar="DIR", help="Run directory to write (must not exist unless --force).")]
LiveOpt = Annotated[
    Optional[int],
    typer.Option("--live", metavar="PORT", help="Serve the run over the Foxglove WebSocket protocol on "
                 "127.0.0.1:PORT once it is written (needs percopt[live]; io/live.py)."),
]
EpisodesOpt = Annotated[
    Optional[int],
    typer.Option("--episodes", metavar="N", help="Episodes simulated as one batch (replaces simulation.episodes)."),
]


def _live_server(port: int | None):
    """The ``--live`` server (listening from now on), or None."""
    if port is None:
        return None
    from percopt_cli.io.live import LiveServer

    return LiveServer(port)


def summary_table(summary: dict, title: str) -> Table:
    """A rich table of the aggregated summary: one row per loop.

    Columns: episodes ``E``, how many ended ok, the largest final ``|z_k|`` and ``max |z_k|``
    over episodes, the mean RMS ``|r - r*|``, the smallest clearance, the faults, the held steps and
    how many of those the motion gate held."""
    table = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False,
                  collapse_padding=True, show_edge=False)
    table.add_column("loop", no_wrap=True, min_width=10)
    for col in ("E", "ok", "|z| end", "|z| max", "rms err", "min clear", "faults", "held", "gated"):
        table.add_column(col, justify="right", no_wrap=True)

    def f(v):
        return "-" if v is None else f"{v:.3g}"

    for label, loop in summary["loops"].items():
        agg = loop["aggregate"]
        clear = [v for v in agg["min_clearance"].values() if v is not None]
        table.add_row(label, str(agg["episodes"]), str(agg["ok"]), f(agg["final_z"]["max"]), f(agg["max_z"]["max"]),
                      f(agg["r_err_rms"]["mean"]), f(min(clear) if clear else None), str(agg["faults"]),
                      str(agg.get("held", 0)), str(agg.get("gated", 0)))
    return table


def print_statuses(summary: dict) -> None:
    """One line per episode that did not end 'ok' (first 10 per loop)."""
    from percopt_cli.runs.report import OK_STATUSES

    for label, loop in summary["loops"].items():
        bad = [ep for ep in loop["episodes"] if ep["status"] not in OK_STATUSES]
        for ep in bad[:10]:
            err_console.print(f"{label} episode {ep['episode']}: {ep['status']} at t = {ep['final_time']:.3g} s",
                              markup=False)
        if len(bad) > 10:
            err_console.print(f"{label}: {len(bad) - 10} more episodes did not end ok", markup=False)


def finish(summary: dict, title: str, wrote: str, as_json: bool = False, out: Path | None = None) -> None:
    """Print the summary table (or, with ``as_json``, the summary as JSON) and what was written;
    exit 1 when an episode did not end ok."""
    from percopt_cli.runs.report import diverged

    if as_json:
        typer.echo(json.dumps({"out": str(out) if out is not None else None, **summary}, indent=2, allow_nan=False))
    else:
        console.print(summary_table(summary, title))
        typer.echo(wrote)
    bad = diverged(summary)
    if bad:
        print_statuses(summary)
        err_console.print(f"verdict: {bad} episode(s) did not end ok (see summary.json)", markup=False)
        raise typer.Exit(1)


def _overrides(config: Path, set_, seed, episodes: int | None, model: Path | None) -> list[str]:
    """``--set`` items with ``--episodes``, and ``perception.kind=network`` for ``--model`` given alone (said on stderr)."""
    overrides = list(set_ or [])
    if episodes is not None:
        if episodes < 1:
            raise ArgumentError(f"--episodes {episodes}: must be at least 1")
        overrides.append(f"simulation.episodes={episodes}")
    if model is not None and not any(s.replace(" ", "").startswith("perception.kind=") for s in overrides):
        kind = load_config(config, overrides, seed).perception.kind
        if kind != "network":  # --model alone means: perceive with this network
            overrides.append("perception.kind=network")
            err_console.print(f"note: --model: perception.kind is network (the config says {kind})", markup=False)
    return overrides


def _load_estimator(exp) -> None:
    """Build the estimator before any progress bar (bad input first); say which backend auto chose and
    what ``reject_below: auto`` resolved to."""
    with err_console.status("loading the estimator"):
        est = exp.estimator
    if getattr(est, "choice", None) is not None:
        err_console.print(est.choice.line(), markup=False)
    if exp.config.perception.reject_below == "auto" and hasattr(est, "estimate_with_confidence"):
        from percopt_cli.perception.estimators import resolve_reject_below

        rec = est.meta.get("confidence") if isinstance(getattr(est, "meta", None), dict) else None
        share = rec.get("reject_share") if isinstance(rec, dict) else None
        at = f" at {share:.2%} rejected" if isinstance(share, float) else ""
        err_console.print(f"perception.reject_below: auto = {resolve_reject_below('auto', est):.4g} (the model's "
                          f"own: its calibration images' confidence{at})", markup=False)


@handle_errors
def main(
    config: ConfigArg,
    out: OutOpt,
    model: ModelOpt = None,
    episodes: EpisodesOpt = None,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    force: ForceOpt = False,
    threads: ThreadsOpt = None,
    as_json: JsonOpt = False,
    no_space_check: NoSpaceCheckOpt = False,
    live: LiveOpt = None,
) -> None:
    """Run the closed loop with perception and its perfect-state twin; write run.mcap,
    summary.json, trajectory.png and error.png into RUN_DIR.

    Exit code 0 when every episode ended ok, 1 when one diverged or left the
    workspace (the outputs are still written), 2 for bad input (nothing written).
    """
    from percopt_cli.io.rundir import write_run_dir
    from percopt_cli.runs import simulate as sim
    from percopt_cli.runs.experiment import Experiment

    overrides = _overrides(config, set_, seed, episodes, model)
    cfg = load_config(config, overrides, seed)
    claim(out, force)
    if cfg.perception.kind == "network":
        if model is None:
            raise ArgumentError("perception.kind is network: pass --model MODEL_DIR (a directory from percopt train)"
                                " or choose --set perception.kind=exact")
    if model is not None and not model.is_dir():
        raise ArgumentError(f"--model {model}: no such directory")
    if model is not None and cfg.perception.kind == "network":
        from percopt_cli.perception.modelfile import precheck

        precheck(model)  # model.json, the architecture's memory, model.pt's sizes: before torch is imported
    server = _live_server(live)  # a port in use is bad input before anything runs
    n_threads = set_threads(threads)
    if cfg.perception.kind == "network":  # torch is not loaded yet, so set_threads could not reach it
        from percopt_cli.perception.train import set_torch_threads

        set_torch_threads(n_threads)
    exp = Experiment.from_config(cfg, model_dir=model)
    _load_estimator(exp)
    exp.controller  # noqa: B018 - and a bad controller.factory (controller.kind: python)
    keep = cfg.simulation.log_episodes or cfg.simulation.episodes
    keep_images = min(keep, cfg.simulation.episodes) if cfg.simulation.log_images else 0
    sim.check_integrator(exp)
    # A job that cannot fit is refused from the config alone, before the renderer is built (a second).
    check_resources(sim.footprint(exp, keep_images=keep_images, out=out), no_space_check)
    exp.renderer  # noqa: B018 - and render.effects (the figures draw its background, whatever the estimator)
    if getattr(exp.estimator, "needs_images", False) or keep_images:  # the loop renders: compile first, apart
        prepare_kernels(exp.renderer)
    # run_experiment advances once per sample of each loop: 2 (K + 1) in all.
    with progress_bar("simulate", total=2 * (cfg.simulation.horizon + 1), unit="samples") as advance:
        run = sim.run_experiment(exp, progress=advance, keep_images=keep_images)
    summary = write_run_dir(out, run, exp, force=force, model_dir=model,
                            log_progress=lambda what, n: progress_bar(what, total=n, unit="samples"))
    if server is not None:
        with server:
            server.serve(out / "run.mcap", announce=lambda line: err_console.print(line, markup=False))
    finish(summary, f"{cfg.name}: {run.perception.episodes} episode(s), "
                    f"{run.perception.samples - 1} samples of tau = {cfg.simulation.tau} s",
           f"wrote {out}/run.mcap, summary.json, trajectory.png, error.png", as_json=as_json, out=out)
