"""percopt: perception-based sampled-data optimization of dynamical systems -- the Python API.

The pipeline of the command line, as functions (docs/api.md)::

    import percopt_cli as pc

    cfg = pc.load_config("configs/roundabout.yaml", overrides=["simulation.episodes=4"])
    run = pc.simulate(cfg)                          # RunResult: the loop with perception and its twin
    fig = pc.trajectory_figure(run, cfg)            # matplotlib Figure (the paper's Fig. 2)
    report = pc.bounds(cfg, derive=True, log=run)   # Theorem 1, checked against the run

Nothing heavy is imported until it is used: configs, the loop and the bounds load neither
numba nor torch; rendering loads numba, a network loads torch.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "load_config",
    "experiment",
    "render",
    "write_dataset",
    "open_dataset",
    "train",
    "evaluate",
    "NetworkEstimator",
    "simulate",
    "bounds",
    "read_run",
    "write_run",
    "summarize",
    "sweep",
    "trajectory_figure",
    "error_figure",
    "save_figure",
]

if TYPE_CHECKING:  # pragma: no cover - for readers and type checkers only
    import numpy as np
    from matplotlib.figure import Figure

    from percopt_cli.control.bounds import BoundReport
    from percopt_cli.control.uncertified import UncertifiedReport
    from percopt_cli.core.config import ExperimentConfig
    from percopt_cli.io.dataset import Dataset, DatasetManifest
    from percopt_cli.io.runread import RunLog
    from percopt_cli.perception.evaluate import Evaluation
    from percopt_cli.perception.train import TrainResult
    from percopt_cli.runs.experiment import Experiment
    from percopt_cli.runs.simulate import RunResult
    from percopt_cli.runs.sweep.run import SweepOutcome


def load_config(path: str | Path | None = None, overrides: list[str] | None = None,
                seed: int | None = None) -> ExperimentConfig:
    """The validated experiment of a YAML file or a shipped config's name (``"paper"``; None: the built-in
    defaults), with ``--set``-style overrides (names: ``percopt_cli.core.shipped.shipped_names()``).

    Raises :class:`~percopt_cli.core.errors.ConfigError` with one line per problem.
    """
    from percopt_cli.core.config import load_config as _load
    from percopt_cli.core.shipped import resolve

    path = resolve(path)
    return _load(path, overrides, seed)


def experiment(cfg: ExperimentConfig, *, model_dir: str | Path | None = None, estimator: Any = None) -> Experiment:
    """Every part of a run built once (plant, cost, ``U_c``, schedule, scene, camera, estimator, renderer)."""
    from percopt_cli.runs.experiment import Experiment

    return Experiment.from_config(cfg, model_dir=Path(model_dir) if model_dir is not None else None,
                                  estimator=estimator)


def _as_experiment(cfg: Any, **kw: Any) -> Experiment:
    """A built experiment from an Experiment, a config, or a YAML path / shipped name (loaded here)."""
    from percopt_cli.runs.experiment import Experiment

    if isinstance(cfg, (str, Path)):
        cfg = load_config(cfg)
    return cfg if isinstance(cfg, Experiment) else experiment(cfg, **kw)


def render(cfg: ExperimentConfig, states: np.ndarray, *, seed: int | None = None) -> np.ndarray:
    """Camera images ``q(x)`` ``(N, H, W, 3)`` uint8 of states ``(N, 3)`` (a, b, theta).

    ``seed`` draws the preset's randomization (noise, distractors, ...); None draws clean images.
    """
    import numpy as np

    rng = None if seed is None else np.random.default_rng(seed)
    return _as_experiment(cfg).renderer.render(np.asarray(states, dtype=np.float64), rng)


def write_dataset(cfg: ExperimentConfig, out: str | Path, *, n: int | None = None, workers: int | None = None,
                  force: bool = False, preview: bool = False, progress: Any = None) -> DatasetManifest:
    """Render the training set into a dataset directory (as ``percopt gen-data``); returns its manifest."""
    from percopt_cli.io.dataset import write_dataset as _write

    return _write(cfg, Path(out), n=n, workers=workers, force=force, preview=preview, progress=progress)


def open_dataset(path: str | Path, verify: bool = False) -> Dataset:
    """A dataset directory written by ``percopt gen-data`` (or ``import-data``), opened for reading."""
    from percopt_cli.io.dataset import open_dataset as _open

    return _open(Path(path), verify=verify)


def train(cfg: ExperimentConfig, *, out: str | Path, data: str | Path | None = None, steps: int | None = None,
          epochs: int | None = None, budget: str | float | None = None, device: str | None = None,
          force: bool = False, resume: bool = False, progress: Any = None) -> TrainResult:
    """Train the perception network and write the model directory ``out`` (what ``percopt train`` runs).

    ``data``: a dataset directory; None trains on fresh images rendered from ``cfg`` as it
    trains. ``steps`` or ``epochs`` replace the config's ``train.steps`` / ``train.epochs``;
    ``budget`` (seconds, or text such as ``'5m'``) is an optional cap on the whole run.
    Returns the :class:`~percopt_cli.perception.train.TrainResult`.
    """
    from percopt_cli.io.train_job import Hooks, train_model

    return train_model(cfg, out, data=data, steps=steps, epochs=epochs, budget=budget, device=device, force=force,
                       resume=resume, hooks=Hooks(progress=progress))


def evaluate(model_dir: str | Path, *, data: str | Path | None = None, fresh: int = 20_000, seed: int = 0,
             delta: float | None = None, reject_below: float | str | None = None, out: str | Path | None = None,
             batch_size: int = 1024, device: str | None = None, backend: str = "eager", force: bool = False,
             progress: Any = None) -> Evaluation:
    """A trained model's error tail, eps_hat per level and confidence trade-off (as ``percopt evaluate``).

    ``data``: a dataset directory (its held-out split if it is the model's own, else every
    image); ``fresh``: also that many images rendered from the model's scene with ``seed``.
    ``reject_below``: a number in [0, 1] or ``'auto'``. ``out``: write evaluation.json and
    the figures there. Returns an :class:`~percopt_cli.perception.evaluate.Evaluation`
    (``.record`` is evaluation.json's content, ``.sets`` the per-set results).
    """
    from percopt_cli.perception.estimators import NetworkEstimator
    from percopt_cli.perception.evaluate import evaluate as _evaluate
    from percopt_cli.perception.train import resolve_device

    est = NetworkEstimator.load(Path(model_dir), device=resolve_device(device or "cpu", "device"), batch_size=batch_size,
                                backend=backend)
    ds = open_dataset(data, verify=True) if data is not None else None
    return _evaluate(est, model_dir, dataset=ds, data=data, fresh=fresh, seed=seed, delta=delta,
                     reject_below=reject_below, out=out, force=force, progress=progress)


def simulate(cfg: ExperimentConfig | Experiment | str | Path, estimator: Any = None, *, model_dir: str | Path | None = None,
             episodes: int | None = None, keep_images: int = 0, progress: Any = None) -> RunResult:
    """The closed loop with perception and its perfect-state twin from the same initial conditions.

    ``cfg``: a config, a built experiment, or a YAML path or shipped name (loaded with no overrides).
    ``estimator`` replaces the one ``perception.kind`` names; ``model_dir`` is the network's
    model directory (``perception.kind: network``). Returns a
    :class:`~percopt_cli.runs.simulate.RunResult` (``.perception``, ``.oracle``: Trajectory).
    """
    from percopt_cli.runs.simulate import run_experiment

    exp = _as_experiment(cfg, model_dir=model_dir)
    if estimator is not None:
        exp = exp.with_estimator(estimator)
    return run_experiment(exp, episodes=episodes, progress=progress, keep_images=keep_images)


def _log_arrays(log: Any) -> dict | None:
    """``{'z_norm', 'u_star'}`` of the perception loop of a RunResult, a RunLog or a run.mcap path."""
    if log is None:
        return None
    if isinstance(log, (str, Path)):
        from percopt_cli.io.boundslog import read_log

        log = read_log(Path(log))
    run = getattr(log, "run", log)
    traj = run.perception
    return {"z_norm": traj.z_norm, "u_star": traj.u_star}


def bounds(cfg: ExperimentConfig | Experiment | str | Path, *, derive: bool = True,
           model_dir: str | Path | None = None, log: Any = None, variant: str = "all",
           k: int | None = None) -> BoundReport | UncertifiedReport:
    """Theorem 1 for an experiment: constants (given, or derived with ``derive``), conditions, the bound.

    ``log`` (a RunResult, a RunLog or a run.mcap path) supplies the measured drift and
    ``|z_0|``; the bound sequence then covers the run. Returns a
    :class:`~percopt_cli.control.bounds.BoundReport` (``.variants[name].certified``, ``.bound`` ...); where
    constants are missing (a python plant without ``constants()``), an
    :class:`~percopt_cli.control.uncertified.UncertifiedReport` that names them (``.missing``).
    ``cfg`` may be a YAML path or a shipped name.
    """
    from percopt_cli.control.bounds import compute_report, resolve_inputs

    exp = _as_experiment(cfg, model_dir=model_dir)
    arrays = _log_arrays(log)
    c = exp.config
    eps = None
    if model_dir is not None and c.bounds.constants.eps is None:
        from percopt_cli.io.modelmeta import eps_from_model

        eps = eps_from_model(Path(model_dir), c.bounds.eps.kind, c.bounds.eps.delta)
    from percopt_cli.control.uncertified import from_problems
    from percopt_cli.core.errors import ConfigError

    try:
        inputs = resolve_inputs(exp.loop, c.bounds, c.perception, derive=derive, eps=eps, log=arrays)
    except ConfigError as err:
        uncertified = from_problems(err.problems, variant)
        if uncertified is None:
            raise
        return uncertified
    k_seq = c.bounds.k if k is None else k
    if arrays is not None:
        k_seq = max(k_seq, arrays["z_norm"].shape[1] - 1)
    return compute_report(inputs, variant=variant, k=k_seq)


def read_run(path: str | Path, *, salvage: bool = False) -> RunLog:
    """A ``run.mcap`` read back: ``.run`` (RunResult), ``.config()``, ``.complete`` (docs/simulate.md)."""
    from percopt_cli.io.runlog import read_run as _read

    return _read(Path(path), salvage=salvage)


def write_run(run: RunResult, cfg: ExperimentConfig | Experiment, path: str | Path, *,
              force: bool = False) -> Path:
    """Write a run as ``run.mcap`` at ``path`` (as ``percopt simulate`` does; :func:`read_run` reads it back).

    ``cfg`` is the config the run came from (kept in the log for ``report`` and ``bounds``).
    An existing file is refused (FileExistsError) unless ``force``; the file appears whole or not at all.
    """
    from percopt_cli.io.runlog import write_run as _write

    path = Path(path)
    if path.exists() and not force:
        raise FileExistsError(f"{path}: exists; pass force=True to replace it")
    return _write(path, run, cfg.config if hasattr(cfg, "loop") else cfg)


def summarize(run: RunResult) -> dict[str, Any]:
    """The figures of merit of both loops, per episode and aggregated: ``summary.json`` of ``percopt simulate``
    (:func:`percopt_cli.runs.report.summarize` says what each key holds)."""
    from percopt_cli.runs.report import summarize as _summarize

    return _summarize(run)


def sweep(sweep_file: str | Path, out: str | Path, *, scheduler: str = "local", workers: int | None = None,
          overrides: list[str] | None = None, seed: int | None = None, resume: bool = False, force: bool = False,
          figures: bool = True, progress: Any = None) -> SweepOutcome:
    """Run a parameter study (as ``percopt sweep``) into ``out``; returns its ``SweepOutcome``.

    ``scheduler``: ``sequential``, ``local`` (a process pool), ``local:N`` (a Dask LocalCluster)
    or ``tcp://HOST:PORT``. The rows are in ``out/results.csv`` and ``out/results.jsonl``
    (``percopt_cli.runs.sweep.read_results``).
    """
    from percopt_cli.runs import sweep as sw

    spec = sw.parse_scheduler(scheduler, workers)
    plan = sw.load_sweep(Path(sweep_file), overrides, seed)
    out = Path(out)
    sw.check_target(plan, out, resume=resume, force=force)
    with sw.open_executor(spec) as executor:
        prepared = sw.prepare_output(plan, out, resume=resume, force=force)
        return sw.run_sweep(plan, prepared, executor, progress=progress, figures=figures)


def trajectory_figure(run: RunResult, cfg: ExperimentConfig | Experiment) -> Figure:
    """The paper's Fig. 2 for a run: a matplotlib ``Figure`` (save it with :func:`save_figure` or ``fig.savefig``)."""
    from percopt_cli.perception.estimators import ExactEstimator
    from percopt_cli.runs.report import trajectory_figure as _fig

    return _fig(run, _as_experiment(cfg, estimator=ExactEstimator()))


def error_figure(run: RunResult) -> Figure:
    """The paper's Fig. 3 for a run, ``|r(t) - r*(t)|``: a matplotlib ``Figure``."""
    from percopt_cli.runs.report import error_figure as _fig

    return _fig(run)


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write a figure as PNG (atomically; the same figure gives the same bytes)."""
    from percopt_cli.runs.report import save_figure as _save

    return _save(fig, Path(path))


def __getattr__(name: str) -> Any:
    if name == "NetworkEstimator":  # imports torch on first use only
        from percopt_cli.perception.estimators import NetworkEstimator

        return NetworkEstimator
    raise AttributeError(f"module 'percopt_cli' has no attribute {name!r}")
