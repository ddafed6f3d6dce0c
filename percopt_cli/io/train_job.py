"""The whole training job, as ``percopt train`` and ``percopt_cli.train`` both run it.

:func:`train_model` checks every input before anything is written (dataset, resources,
stopping rule, device, calibration size), times a few steps on this machine
(:func:`~percopt_cli.perception.train_plan.estimate`) and refuses a ``train.budget`` cap
too short for calibration, then trains into a partial directory that becomes ``out`` only
when the model is complete, and writes ``train.mcap``. What the caller shows (progress,
the estimate, resource checks, kernel compilation) comes in through :class:`Hooks`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from percopt_cli.perception.train_plan import Estimate, Schedule

__all__ = ["Hooks", "train_model", "saved_lower_bound", "lower_bound", "train_footprint", "RESERVE_FACTOR"]

RESERVE_FACTOR = 1.25  # a cap keeps this multiple of the estimated measurement time for it


@dataclass
class Hooks:
    """What :func:`train_model` reports to its caller; every hook is optional."""

    check_resources: Callable[[Any], None] | None = None  # a Footprint: raise when it does not fit
    prepare_kernels: Callable[[Any], None] | None = None  # a renderer: compile or load its kernels
    on_estimate: Callable[[Estimate, Schedule, int], None] | None = None  # estimate, schedule, total steps
    progress: Callable[..., None] | None = None  # Trainer's progress(**info)
    on_finish: Callable[[int], None] | None = None  # the held-out measurement starts (images)
    on_workdir: Callable[[Path], None] | None = None  # the partial directory (for an interruption message)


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
    from percopt_cli.perception.footprint import network_footprint
    from percopt_cli.perception.footprint import train_footprint as footprint

    net = network_footprint(arch)
    size = int(source.camera.size)
    return footprint(n_images=sum(source.sizes().values()), image_shape=(size, size, 3),
                     batch=cfg.train.batch_size, params=net.params, train_per_image=net.train_per_image,
                     infer_per_image=net.infer_per_image, out=out)


def train_model(cfg, out: str | Path, *, data: str | Path | None = None, steps: int | None = None,
                epochs: int | None = None, budget: str | float | None = None, device: str | None = None,
                force: bool = False, resume: bool = False, hooks: Hooks | None = None, threads: int | None = None):
    """Train ``p_hat`` and write the model directory ``out`` (``model.pt``, ``model.json``, ``train.mcap``).

    ``data``: a dataset directory; None trains on fresh images rendered from ``cfg``.
    ``steps`` / ``epochs`` / ``budget`` replace the config's ``train.steps`` / ``train.epochs``
    / ``train.budget`` (a cap, seconds or text such as ``'5m'``); ``threads``: torch's thread
    count, set once the inputs are checked (None: as it is). Returns the
    :class:`~percopt_cli.perception.train.TrainResult`.
    """
    from percopt_cli.core.safepaths import check_overlap
    from percopt_cli.io.dataset import open_dataset

    hooks = hooks or Hooks()
    out = Path(out)
    check_overlap(out, [("dataset", data)])  # pc.train too: --out never replaces or lies inside its dataset
    ds = None
    if data is not None:
        ds = open_dataset(data, verify=True)  # checksums too: training reads every image anyway
        ds.check_compatible(cfg)
    if hooks.check_resources:
        hooks.check_resources(lower_bound(cfg, ds))  # a job that cannot fit: refused before the network is built
    # torch is imported only now: a bad dataset or a job that cannot fit is refused in well under a second
    from percopt_cli.io.trainlog import train_log_metadata, write_train_log
    from percopt_cli.perception.sources import DatasetSource, FreshSource
    from percopt_cli.perception.train import Trainer, resumable_dir
    from percopt_cli.perception.train_plan import check_cap, estimate, resolve_device, schedule_from, set_torch_threads

    if threads is not None:
        set_torch_threads(threads)
    sched = schedule_from(cfg.train, steps=steps, epochs=epochs, budget=budget)
    dev = resolve_device(device, "--device") if device else resolve_device(cfg.train.device, "train.device")
    # Every check that can fail on the input runs before the output directory exists.
    source = FreshSource(cfg) if ds is None else DatasetSource(ds, cfg)
    kw = dict(steps=sched.steps, epochs=sched.epochs, device=dev)
    trainer = Trainer(cfg, source, out, **kw)  # architecture, calibration size
    if hooks.check_resources:
        hooks.check_resources(train_footprint(cfg, source, trainer.arch, out))
    if ds is None and hooks.prepare_kernels:  # compiling the renderer's kernels is a step of its own
        for sampler in (source.sampler, source.hard):
            if sampler is not None:
                hooks.prepare_kernels(sampler.renderer)
    est = estimate(trainer)
    check_cap(sched, est, trainer.total_steps, source.sizes()["calibration"])
    if hooks.on_estimate:
        hooks.on_estimate(est, sched, trainer.total_steps)
    with resumable_dir(out, force=force, resume=resume) as workdir:
        if hooks.on_workdir:
            hooks.on_workdir(workdir)
        result = Trainer(cfg, source, workdir, **kw, budget_s=sched.budget_s, reserve_s=RESERVE_FACTOR * est.finish_s,
                         snapshots=cfg.train.snapshots, progress=hooks.progress, on_finish=hooks.on_finish).fit()
        write_train_log(workdir / "train.mcap", result.history, metadata=train_log_metadata(result, ds))
    return result
