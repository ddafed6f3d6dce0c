"""What an environment's ``config=`` may be: a shipped name, a YAML path, a config or a built experiment."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from percopt_cli.core.config import ExperimentConfig, load_config
from percopt_cli.core.shipped import resolve
from percopt_cli.runs.experiment import Experiment

__all__ = ["experiment_of"]


def experiment_of(config: Any, *, overrides: list[str] | None = None, seed: int | None = None,
                  model_dir: str | Path | None = None) -> Experiment:
    """The :class:`Experiment` an environment runs, built once (``Experiment.from_config``).

    ``config``: an :class:`Experiment` (used as it is), an :class:`ExperimentConfig`, or a
    name of a shipped config (``"roundabout"``) or a YAML path, loaded with ``overrides``
    and ``seed`` (:func:`percopt_cli.load_config`).
    """
    if isinstance(config, Experiment):
        return config
    if not isinstance(config, ExperimentConfig):
        config = load_config(resolve(config), overrides, seed)
    elif overrides or seed is not None:
        raise ValueError("overrides and seed apply to a config file or name, not to a loaded ExperimentConfig")
    return Experiment.from_config(config, model_dir=Path(model_dir) if model_dir is not None else None)
