"""What ``percopt train`` prints: the time estimate before training, the held-out metrics and
``eps_hat`` after it, and the ``--json`` record."""

from __future__ import annotations

import os
from pathlib import Path

from percopt_cli.cli.common import console, err_console

__all__ = ["print_estimate", "report", "train_summary", "print_metrics", "print_eps"]


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 90 else f"{seconds:.0f} s"


def print_estimate(est, sched, total_steps: int) -> None:
    """Before training: how long the steps and the measurement take here, and how to shorten them."""
    load = " ".join(f"{x:.2f}" for x in est.load)
    train_s = est.train_s(total_steps)
    err_console.print(
        f"estimate on this machine (load {load}): {total_steps:,} steps at {1 / est.step_s:.1f} steps/s = "
        f"{_minutes(train_s)}, then {_minutes(est.finish_s)} to measure {est.finish_images:,} held-out images; "
        "shorten with --steps N (fewer steps: a larger tail, docs/perception.md) or a smaller train.calibration",
        markup=False)
    if sched.budget_s is not None and train_s + est.finish_s > sched.budget_s:
        fit = max(0, int((sched.budget_s - 1.25 * est.finish_s) / est.step_s))
        err_console.print(
            f"note: {sched.budget_where} {sched.budget_text} will stop training after about {fit:,} of the "
            f"{total_steps:,} steps, before the learning rate has annealed; --steps {fit} gives a finished "
            "schedule in the same time", markup=False)


def train_summary(result, out: Path, data: Path | None, threads: int | None = None) -> dict:
    """``train --json``: what was trained, on what, for how long, and its held-out errors and eps."""
    return {"out": str(out), "architecture": result.architecture.to_dict(),
            "training_data": str(data) if data is not None else "fresh images",
            "steps": result.steps, "steps_requested": result.steps_requested, "epochs": result.epochs,
            "stopped_by": result.stopped_by, "elapsed_s": result.elapsed_s, "threads": threads,
            "load": list(os.getloadavg()), "resumed": result.resumed, "metrics": result.metrics,
            "eps_hat": result.eps_hat, "eps_levels": result.eps_levels}


def print_metrics(title: str, m: dict) -> None:
    console.print(f"[bold]{title}[/bold] ({m.get('n', 0)} images)")
    if not m.get("n"):
        return
    console.print("            mean    median    p95       p99       max")
    for unit, scale in (("px", 1.0), ("mm", 1000.0)):
        key = "px" if unit == "px" else "m"
        vals = "  ".join(f"{m[f'{s}_{key}'] * scale:8.4f}" for s in ("mean", "median", "p95", "p99", "max"))
        console.print(f"  {unit:<4}  {vals}")


_print_metrics = print_metrics  # the name cli/evaluate.py imports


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


def report(result, out: Path, data: Path | None, threads: int, con=console) -> None:
    """The held-out metrics and eps_hat, then the last line: what was trained, how it stopped, how long it took."""
    print_metrics("test split", result.metrics["test"])
    print_eps(result.eps_hat)
    conf = result.confidence or {}
    if conf.get("reject_below") is not None:
        con.print(f"confidence threshold (perception.reject_below: auto) = {conf['reject_below']:.4g}, holding "
                  f"{conf['on_calibration'].get('rejected_share', 0):.2%} of the calibration images", markup=False)
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    stop = (f"stopped by the budget cap after {result.steps:,} of {result.steps_requested:,} steps (not annealed; "
            "model.json training.stopped_by: budget)" if result.stopped_by == "budget"
            else f"{result.steps:,} steps, {result.epochs:.3g} epochs")
    con.print(f"trained {result.architecture.head} model on {'fresh images' if data is None else data} ({stop}; "
              f"{result.elapsed_s:.1f} s of training, {threads} threads, load {load}"
              f"{', resumed' if result.resumed else ''}) -> {out}", markup=False)
