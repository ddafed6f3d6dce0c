"""What a training run is asked to do, checked before anything is written: the stopping rule,
the device, the calibration size, and the time it will take on this machine.

:func:`estimate` times a few real training steps and one chunk of the calibration
measurement (on a throwaway copy of the run), so the command can print how long the steps
will take and refuse a ``train.budget`` cap too short to finish calibration and evaluation.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass

import numpy as np
import torch

from percopt_cli.core.errors import ArgumentError, ConfigError
from percopt_cli.perception.metrics import calibration_needed

__all__ = ["parse_budget", "set_torch_threads", "resolve_device", "check_calibration_size", "Schedule",
           "schedule_from", "Estimate", "estimate", "check_cap", "TIMED_STEPS"]

TIMED_STEPS = 6  # steps timed by :func:`estimate` after two warm-up steps
_BUDGET = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*(s|sec|m|min|h)?\s*$", re.IGNORECASE)


def parse_budget(text: str, where: str = "--budget") -> float:
    """``'90s'``, ``'5m'``, ``'1.5h'``, ``'300'`` (seconds) -> seconds.

    Raises
    ------
    ArgumentError
        When the text is not a positive number with an optional unit s, m or h.
    """
    m = _BUDGET.match(str(text))
    if not m:
        raise ArgumentError(f"{where} {text!r}: not a duration; write e.g. 90s, 5m or 1h")
    value = float(m.group(1)) * {"s": 1, "sec": 1, "m": 60, "min": 60, "h": 3600, None: 1}[
        (m.group(2) or "").lower() or None
    ]
    if value <= 0:
        raise ArgumentError(f"{where} {text!r}: must be positive; write e.g. 90s, 5m or 1h")
    return value


def set_torch_threads(n: int) -> None:
    """``torch.set_num_threads(n)`` (the CLI does not import torch itself)."""
    torch.set_num_threads(int(n))


def resolve_device(device: str, where: str = "--device") -> str:
    """``auto`` -> ``cuda`` when available, else ``cpu``; ``cuda`` without CUDA is an error.

    ``where`` names the setting in the message: ``--device`` or ``train.device``.
    """
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda"):
        raise ArgumentError(f"{where} {device!r}: expected auto, cpu or cuda")
    if device == "cuda" and not torch.cuda.is_available():
        sep = " " if where.startswith("--") else ": "
        raise ArgumentError(f"{where}{sep}cuda: no CUDA device: use {where}{sep}cpu or auto")
    return device


def check_calibration_size(n: int, delta: float, where: str, what: str = "the calibration set") -> None:
    """ConfigError when ``n`` calibration images are too few for ``eps_hat`` at ``delta``.

    ``where`` names the setting (``train.delta`` or ``--delta``), ``what`` the set.
    """
    need = calibration_needed(delta)
    if n < need:
        fix = ("raise train.calibration (fresh images), or generate more images or raise train.split's calibration "
               "fraction (--data)") if where == "train.delta" else "evaluate on more images (--fresh N) or raise --delta"
        raise ConfigError(
            f"{where} {delta:g}: eps_hat at this level needs at least {need:,} calibration images, "
            f"{what} has {n:,}; {fix}"
        )


# --------------------------------------------------------------------------- the stopping rule


@dataclass(frozen=True)
class Schedule:
    """How a run stops: ``steps`` or ``epochs`` (exactly one), and an optional wall-clock cap."""

    steps: int | None
    epochs: int | None
    budget_s: float | None
    budget_text: str | None = None  # as the user wrote it, for messages
    budget_where: str = "train.budget"


def _positive_int(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ArgumentError(f"{where} {value!r}: must be a whole number of at least 1")
    return int(value)


def schedule_from(tc, *, steps=None, epochs=None, budget=None) -> Schedule:
    """The run's :class:`Schedule`: the arguments given (command line, API), else the config's ``train``.

    ``steps`` and ``epochs`` exclude each other; either replaces the config's stopping rule.
    ``budget`` (seconds or text such as ``'5m'``) replaces ``train.budget``.
    """
    if steps is not None and epochs is not None:
        raise ArgumentError("--steps and --epochs: give one of them, not both")
    if steps is not None:
        steps, epochs = _positive_int(steps, "--steps"), None
    elif epochs is not None:
        epochs = _positive_int(epochs, "--epochs")
    elif tc.epochs is not None:
        epochs = int(tc.epochs)
    elif tc.steps is not None:
        steps = int(tc.steps)
    else:
        raise ConfigError("train.steps and train.epochs are both null: set train.steps (e.g. 10000)")
    where = "--budget" if budget is not None else "train.budget"
    text = budget if budget is not None else tc.budget
    budget_s = None
    if text is not None:
        budget_s = float(text) if isinstance(text, (int, float)) and not isinstance(text, bool) else \
            parse_budget(str(text), where)
        if not budget_s > 0:
            raise ArgumentError(f"{where} {text!r}: must be positive; write e.g. 90s, 5m or 1h")
    return Schedule(steps, epochs, budget_s, None if text is None else str(text), where)


# --------------------------------------------------------------------------- the time it takes


@dataclass(frozen=True)
class Estimate:
    """Seconds per training step and for the measurement after training, timed on this machine."""

    step_s: float
    finish_s: float
    finish_images: int
    load: tuple[float, float, float]

    def train_s(self, steps: int) -> float:
        return steps * self.step_s


def _load() -> tuple[float, float, float]:
    import os

    try:
        return tuple(float(x) for x in os.getloadavg())  # type: ignore[return-value]
    except OSError:
        return (float("nan"),) * 3  # type: ignore[return-value]


def estimate(trainer) -> Estimate:
    """Time :data:`TIMED_STEPS` real steps and one calibration chunk on a throwaway copy of ``trainer``.

    The copy has its own model, optimizer and pool (set up exactly as the run's), so the run
    itself is untouched: its bytes do not depend on this measurement. The finish is scaled
    from the chunk: the test set and the validation set once, the calibration set in two
    passes (errors and masses, then the confidence with its views).
    """
    from percopt_cli.perception.sources import Prefetcher

    probe = trainer.probe()
    probe.setup()
    times = []
    with Prefetcher(probe.source) as feed:
        for b in range(TIMED_STEPS + 2):
            t0 = time.perf_counter()
            probe.training_step(feed.get(0, b))
            times.append(time.perf_counter() - t0)
    step_s = float(np.median(times[2:]))
    t0 = time.perf_counter()
    chunk = next(probe.source.held_out("calibration"))
    n = len(chunk.images)
    probe.measure_chunk(chunk)
    per_image = (time.perf_counter() - t0) / max(n, 1)
    sizes = probe.source.sizes()
    images = int(sizes["test"] + sizes["val"] + 2 * sizes["calibration"])
    return Estimate(step_s, per_image * images, images, _load())


def check_cap(schedule: Schedule, est: Estimate, total_steps: int, calibration: int) -> None:
    """ConfigError when the cap cannot even fit the measurement after training (and a few steps)."""
    if schedule.budget_s is None:
        return
    need = est.finish_s + TIMED_STEPS * est.step_s
    if schedule.budget_s < need:
        raise ConfigError(
            f"{schedule.budget_where} {schedule.budget_text}: too short: calibration and evaluation "
            f"({est.finish_images:,} images, {calibration:,} of them calibration) need about {math.ceil(est.finish_s)} s "
            f"on this machine; raise it to at least {math.ceil(need)} s, lower train.calibration, or drop the cap "
            f"(the {total_steps:,} steps alone take about {math.ceil(est.train_s(total_steps))} s)"
        )
