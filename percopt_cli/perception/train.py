"""Training of the perception network ``p_hat`` and its held-out metrics.

:func:`train` fits a :class:`~percopt_cli.perception.model.PerceptionNet` to a dataset
(anything with the :class:`percopt_cli.io.dataset.Dataset` reading interface: ``n``,
``camera``, ``cells``, ``manifest_hash``, ``manifest``, ``read(indices)``) and writes a
model directory. Everything random comes from the config seed through
``numpy.random.SeedSequence``, so on a CPU the same config, seed and epoch count give
the same weights, and an interrupted run resumed from its checkpoint reaches the same
weights as an uninterrupted one.

Schedule (one-cycle cosine): the learning rate rises linearly from ``lr / 10`` to ``lr``
over the first 5 % of training, then follows ``lr (1 + cos(pi s)) / 2`` down to
``lr / 1000`` for the rest, ``s`` the fraction of the remaining training done. Training
progress is measured in optimizer steps with ``--epochs`` and in wall-clock time with a
``--budget`` (so a budgeted run anneals fully by its deadline).
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from percopt_cli import __version__
from percopt_cli.core.atomic import (
    PARTIAL_TAG,
    atomic_file,
    claim_output,
    partial_name,
    remove_stale_partials,
    replace_onto,
)
from percopt_cli.core.config import config_hash, config_to_dict
from percopt_cli.core.errors import ArgumentError, ConfigError, DataError
from percopt_cli.perception.metrics import conformal_bound, error_summary, position_errors
from percopt_cli.perception.model import Architecture, PerceptionNet, build_model, resolve_architecture, save_model_dir

__all__ = [
    "parse_budget",
    "make_split",
    "Split",
    "resolve_device",
    "train",
    "TrainResult",
    "predict_pixels",
    "resumable_dir",
    "CHECKPOINT_FILE",
]

CHECKPOINT_FILE = "checkpoint.pt"
MCAP_FILE = "train.mcap"
VAL_CAP = 4096  # per-epoch validation reads at most this many images (the final metrics use all)
LOG_EVERY = 10  # steps between /train/loss messages
AUGMENT = {"brightness": 0.05, "contrast": 0.05, "noise": 2.0}  # fraction, fraction, grey levels


# --------------------------------------------------------------------------- inputs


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


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when available, else ``cpu``; ``cuda`` without CUDA is an error."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise ArgumentError("--device cuda: this machine has no CUDA device (torch sees none); use --device cpu")
    if device not in ("cpu", "cuda"):
        raise ArgumentError(f"--device {device!r}: expected auto, cpu or cuda")
    return device


@dataclass(frozen=True)
class Split:
    """Disjoint index sets of a dataset: train, validation, calibration, test."""

    train: np.ndarray
    val: np.ndarray
    calibration: np.ndarray
    test: np.ndarray
    seed: int

    def to_dict(self) -> dict:
        return {
            "seed": self.seed,
            "sizes": {k: int(getattr(self, k).size) for k in ("train", "val", "calibration", "test")},
            # train is every index not in the other three
            "val": self.val.tolist(),
            "calibration": self.calibration.tolist(),
            "test": self.test.tolist(),
        }


def make_split(n: int, fractions: tuple[float, float, float], max_test: int, seed: int) -> Split:
    """A seeded random split of ``range(n)`` into train / val / calibration / test.

    ``fractions`` are the validation, calibration and test fractions; the test split is
    capped at ``max_test``; train is the rest. Each index set is sorted.

    Raises
    ------
    ConfigError
        When the fractions leave no training images or give an empty split.
    """
    fv, fc, ft = (float(f) for f in fractions)
    if min(fv, fc, ft) < 0 or fv + fc + ft >= 1:
        raise ConfigError(
            f"train.split: {[fv, fc, ft]} must be non-negative with a sum below 1 (train gets the rest)"
        )
    n_val, n_cal = max(1, round(fv * n)), max(1, round(fc * n))
    n_test = min(max(1, round(ft * n)), max_test)
    n_train = n - n_val - n_cal - n_test
    if n_train < 1:
        raise ConfigError(
            f"train.split: a dataset of {n} images leaves no training images after {n_val} validation, "
            f"{n_cal} calibration and {n_test} test; generate more images"
        )
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    perm = rng.permutation(n)
    parts = np.split(perm, np.cumsum([n_val, n_cal, n_test]))
    val, cal, test, tr = (np.sort(p).astype(np.int64) for p in parts)
    return Split(train=tr, val=val, calibration=cal, test=test, seed=int(seed))


# --------------------------------------------------------------------------- pieces


def lr_at(frac: float, peak: float) -> float:
    """One-cycle cosine learning rate at training fraction ``frac`` in [0, 1] (module docstring)."""
    warm = 0.05
    frac = min(max(frac, 0.0), 1.0)
    if frac < warm:
        return peak * (0.1 + 0.9 * frac / warm)
    s = (frac - warm) / (1 - warm)
    return peak * (1e-3 + (1 - 1e-3) * 0.5 * (1 + math.cos(math.pi * s)))


def noise_bank(seed: int, size: int = 1 << 22) -> torch.Tensor:
    """Standard normal samples that :func:`augment` slices its sensor noise from.

    Drawing fresh normals for every pixel of every batch costs as much as the network's
    forward pass; a window at a random offset of a fixed bank is as good for a light
    augmentation and costs one read.
    """
    return torch.randn(size, generator=torch.Generator().manual_seed(seed))


def prepare_batch(images: np.ndarray, mean: torch.Tensor, std: torch.Tensor, g: torch.Generator | None,
                  bank: torch.Tensor | None) -> torch.Tensor:
    """uint8 ``(N, H, W, 3)`` -> normalized float ``(N, 3, H, W)``, optionally augmented.

    The light photometric augmentation (``g`` given) is, per image, a brightness offset
    ``o ~ U(-b, b) * 255``, a contrast gain ``k ~ 1 + U(-c, c)`` about the image mean
    ``m`` and Gaussian sensor noise ``s n`` (``AUGMENT``; ``n`` a window of ``bank`` at a
    random offset): ``x' = k (x - m) + m + o + s n``. It is fused with the normalization
    ``(x' - mu) / sigma`` into one multiply-add per pixel (memory traffic, not
    arithmetic, bounds this step on a CPU). No geometric change, so the position labels
    stay exact; no clipping to [0, 255] (the shifts are a few grey levels).
    """
    # numpy's uint8 -> float32 conversion is several times faster than torch's on a CPU;
    # the permuted view is channels-last, which the convolutions take as it is.
    x = torch.from_numpy(np.asarray(images, dtype=np.float32)).permute(0, 3, 1, 2)
    n = x.shape[0]
    if g is None:
        return torch.addcmul(-mean / std, x, 1.0 / std)
    b, c, s = AUGMENT["brightness"], AUGMENT["contrast"], AUGMENT["noise"]
    off = (torch.rand(n, 1, 1, 1, generator=g) * 2 - 1) * (b * 255)
    gain = 1 + (torch.rand(n, 1, 1, 1, generator=g) * 2 - 1) * c
    m = x[:, :, ::4, ::4].mean(dim=(1, 2, 3), keepdim=True)  # a 1/16 subsample is enough for the mean
    scale = gain / std  # (N, 3, 1, 1)
    shift = (m * (1 - gain) + off - mean) / std
    out = torch.addcmul(shift, x, scale)
    k = out.numel()
    if bank is not None and k <= bank.numel():
        start = int(torch.randint(0, bank.numel() - k + 1, (1,), generator=g))
        out.addcmul_(bank[start:start + k].view(out.shape), s / std)
    else:
        out.addcmul_(torch.randn(out.shape, generator=g), s / std)
    return out


def _loss_distance(out: dict, target_px: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Huber loss (1 px) on the Euclidean pixel error: robust early, quadratic near zero."""
    d = torch.sqrt(((out["pixel"] - target_px) ** 2).sum(dim=1) + 1e-8)
    return torch.where(d < 1.0, 0.5 * d**2, d - 0.5).mean()


def _loss_cells(out: dict, target_px: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """The paper's training: cross-entropy of the road-cell class."""
    return nn.functional.cross_entropy(out["logits"], cells.long())


LOSSES: dict[str, Callable] = {"heatmap": _loss_distance, "regress": _loss_distance, "cells": _loss_cells}


def _seed_int(*key: int, root: int) -> int:
    """A 63-bit seed for ``key`` spawned from the root seed (SeedSequence spawn keys)."""
    ss = np.random.SeedSequence(entropy=root, spawn_key=tuple(int(k) for k in key))
    return int(ss.generate_state(1, dtype=np.uint64)[0]) >> 1


# Spawn-key roots of the independent streams (split uses SeedSequence(seed).spawn(1)[0]).
_KEY_INIT, _KEY_EPOCH, _KEY_BATCH, _KEY_NOISE = 1, 2, 3, 4


def predict_pixels(model: PerceptionNet, dataset, indices: np.ndarray, batch_size: int = 1024,
                   device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Predicted pixel coordinates ``(k, 2)`` and true states ``(k, 3)`` of dataset images."""
    model.eval()
    preds, states = [], []
    with torch.inference_mode():
        for i in range(0, len(indices), batch_size):
            images, st, _ = dataset.read(indices[i:i + batch_size])
            x = torch.from_numpy(np.ascontiguousarray(images)).to(device)
            preds.append(model(x)["pixel"].double().cpu().numpy())
            states.append(np.asarray(st, dtype=np.float64))
    if not preds:
        return np.zeros((0, 2)), np.zeros((0, 3))
    return np.concatenate(preds), np.concatenate(states)


def _normalization(dataset, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std (grey levels) of up to 1024 training images."""
    sample = indices[np.linspace(0, len(indices) - 1, min(1024, len(indices))).astype(np.int64)]
    images, _, _ = dataset.read(np.unique(sample))
    x = images.reshape(-1, 3).astype(np.float64)
    return x.mean(axis=0), np.maximum(x.std(axis=0), 1.0)


@contextlib.contextmanager
def _deferred_interrupts() -> Iterator[threading.Event]:
    """SIGINT/SIGTERM set a flag instead of raising, so a step is never cut in half."""
    flag = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):  # noqa: ARG001
        flag.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)


# --------------------------------------------------------------------------- output directory


def find_partial(target: Path) -> Path | None:
    """The newest partial output of ``target`` holding a checkpoint, or None."""
    target = Path(target)
    parent = target.parent if str(target.parent) else Path(".")
    prefix = f".{target.name}{PARTIAL_TAG}"
    found = [p for p in parent.glob(f"{prefix}*") if p.is_dir() and (p / CHECKPOINT_FILE).is_file()]
    return max(found, key=lambda p: (p.stat().st_mtime, p.name)) if found else None


@contextlib.contextmanager
def resumable_dir(target: Path, force: bool = False, resume: bool = False) -> Iterator[Path]:
    """Yield the partial directory a training run writes into; rename it onto ``target`` at the end.

    With ``resume`` the newest partial directory of ``target`` that holds a checkpoint is
    reused (a fresh one when none exists). On an error or interruption a partial
    directory that holds a checkpoint stays, under its ``.partial-`` name, so it never
    looks complete and ``--resume`` can continue from it; one without is removed.
    """
    target = Path(target)
    with claim_output(target, force):
        remove_stale_partials(target, keep=lambda p: (p / CHECKPOINT_FILE).is_file())
        tmp = find_partial(target) if resume else None
        if tmp is None:
            tmp = partial_name(target)
            tmp.mkdir()
        try:
            yield tmp
        except BaseException:
            if not (tmp / CHECKPOINT_FILE).is_file():  # nothing to resume: leave nothing behind
                shutil.rmtree(tmp, ignore_errors=True)
            raise
        (tmp / CHECKPOINT_FILE).unlink(missing_ok=True)
        replace_onto(tmp, target)
        remove_stale_partials(target)  # killed runs' checkpoints: the finished model supersedes them


# --------------------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainResult:
    """What a training run produced (also stored in ``model.json``)."""

    directory: Path
    architecture: Architecture
    epochs: float
    steps: int
    stopped_by: str
    metrics: dict
    eps_hat: dict
    history: dict
    elapsed_s: float
    resumed: bool


def _run_key(cfg, dataset, arch: Architecture, epochs: int | None, budget_s: float | None) -> str:
    """Hash of everything a checkpoint must agree with to be resumed."""
    return config_hash({
        "model": config_to_dict(cfg.model), "train": config_to_dict(cfg.train), "seed": cfg.seed,
        "arch": arch.to_dict(), "dataset": dataset.manifest_hash, "epochs": epochs, "budget": budget_s,
    })


def train(
    cfg,
    dataset,
    workdir: Path,
    *,
    epochs: int | None = None,
    budget_s: float | None = None,
    device: str = "cpu",
    progress: Callable[..., None] | None = None,
) -> TrainResult:
    """Train ``p_hat`` on ``dataset`` and write the model directory contents into ``workdir``.

    Minimizes the head's loss (:data:`LOSSES`: Huber on the pixel error for ``heatmap``
    and ``regress``, the paper's cell cross-entropy for ``cells``) plus, with
    ``model.heading``, ``|h_hat - (cos theta, sin theta)|^2``; AdamW (no decay on
    biases and norms), one-cycle cosine schedule (module docstring).

    Parameters
    ----------
    cfg : ExperimentConfig (sections ``model``, ``train``, ``seed``).
    dataset : an opened dataset (``percopt_cli.io.dataset.open_dataset``).
    workdir : the partial output directory; a ``checkpoint.pt`` in it is resumed from.
    epochs, budget_s : stop after this many epochs, or this many seconds of training
        (exactly one is given).
    device : ``cpu`` or ``cuda`` (resolved already).
    progress : called after every step with keyword fields ``step``, ``total_steps``
        (None with a budget), ``elapsed``, ``budget``, ``epoch``, ``loss``, ``lr``,
        ``img_s`` and, after a validation, ``val_px``, ``val_m``. May raise
        KeyboardInterrupt (it is then treated as Ctrl-C).

    Raises
    ------
    KeyboardInterrupt
        On Ctrl-C / SIGTERM, after saving a checkpoint in ``workdir``.
    ConfigError, DataError, ArgumentError
        Bad split, dataset without cells for a cells head, a checkpoint from another run.
    """
    if (epochs is None) == (budget_s is None):
        raise ArgumentError("give exactly one of --epochs and --budget")
    workdir = Path(workdir)
    tc = cfg.train
    camera = dataset.camera
    cells = dataset.cells
    n_classes = int(cells.n_classes) if cells is not None else 0
    arch = resolve_architecture(cfg.model, camera.size, n_classes)
    if tuple(dataset.image_shape) != (camera.size, camera.size, 3):
        raise DataError(f"{dataset.path}: images are {list(dataset.image_shape)}, the camera says {camera.size}x{camera.size}x3")
    split = make_split(dataset.n, tc.split, tc.max_test, cfg.seed)
    root = int(cfg.seed)
    run_key = _run_key(cfg, dataset, arch, epochs, budget_s)

    model = build_model(arch, seed=_seed_int(_KEY_INIT, root=root))
    mean, std = _normalization(dataset, split.train)
    model.set_normalization(mean, std)
    if arch.head == "cells":
        model.set_cells(camera.world_to_pixel(cells.centres))
    model.to(device)
    decay, no_decay = [], []
    for _name, p in model.named_parameters():
        (no_decay if p.ndim <= 1 else decay).append(p)
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": tc.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=tc.lr,
    )
    bs = min(tc.batch_size, split.train.size)
    steps_per_epoch = max(1, split.train.size // bs)  # drop the last partial batch: stable BN statistics
    total_steps = epochs * steps_per_epoch if epochs is not None else None
    loss_fn = LOSSES[arch.head]
    bank = noise_bank(_seed_int(_KEY_NOISE, root=root)) if tc.augment else None
    mean_t, std_t = model.mean.detach().cpu().clone(), model.std.detach().cpu().clone()

    epoch, batch, step, elapsed = 0, 0, 0, 0.0
    history: dict[str, list] = {"loss": [], "val": []}
    ckpt_path = workdir / CHECKPOINT_FILE
    resumed = False
    if ckpt_path.is_file():
        try:
            ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001
            raise ArgumentError(f"{ckpt_path}: unreadable checkpoint ({exc.__class__.__name__}); drop --resume") from None
        if ck.get("run_key") != run_key:
            raise ArgumentError(
                f"{ckpt_path}: this checkpoint was made with another config, seed, dataset or --epochs/--budget; "
                "rerun with the same ones or drop --resume"
            )
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        epoch, batch, step, elapsed = int(ck["epoch"]), int(ck["batch"]), int(ck["step"]), float(ck["elapsed"])
        history = json.loads(ck["history"])
        resumed = True

    def save_checkpoint() -> None:
        state = {
            "run_key": run_key, "model": model.state_dict(), "optimizer": opt.state_dict(),
            "epoch": epoch, "batch": batch, "step": step, "elapsed": elapsed, "history": json.dumps(history),
        }
        with atomic_file(ckpt_path) as tmp:
            torch.save(state, tmp)

    def frac_done() -> float:
        return step / total_steps if total_steps is not None else elapsed / budget_s

    def finished() -> bool:
        return (epoch >= epochs) if epochs is not None else elapsed >= budget_s

    def validate() -> dict:
        val_idx = split.val[np.linspace(0, split.val.size - 1, min(VAL_CAP, split.val.size)).astype(np.int64)]
        pred, st = predict_pixels(model, dataset, np.unique(val_idx), device=device)
        model.train()
        s = error_summary(position_errors(camera.pixel_to_world(pred), st), camera.metres_per_pixel)
        return {"epoch": epoch, "step": step, **s}

    last_val: dict = history["val"][-1] if history["val"] else {}
    t_mark = time.perf_counter()
    model.train()
    with _deferred_interrupts() as interrupted:
        try:
            while not finished():
                perm = np.random.default_rng(
                    np.random.SeedSequence(entropy=root, spawn_key=(_KEY_EPOCH, epoch))
                ).permutation(split.train)
                while batch < steps_per_epoch and not finished():
                    t0 = time.perf_counter()
                    idx = np.sort(perm[batch * bs:(batch + 1) * bs])
                    images, states, labels = dataset.read(idx)
                    g = None
                    if tc.augment:
                        g = torch.Generator().manual_seed(_seed_int(_KEY_BATCH, epoch, batch, root=root))
                    x = prepare_batch(images, mean_t, std_t, g, bank).to(device)
                    st = np.asarray(states, dtype=np.float64)
                    target = torch.as_tensor(camera.world_to_pixel(st[:, :2]), dtype=torch.float32, device=device)
                    lab = torch.as_tensor(np.asarray(labels), device=device)
                    lr = lr_at(frac_done(), tc.lr)
                    for group in opt.param_groups:
                        group["lr"] = lr
                    out = model.forward_float(x)
                    loss = loss_fn(out, target, lab)
                    if "heading" in out:
                        th = torch.as_tensor(st[:, 2], dtype=torch.float32, device=device)
                        loss = loss + ((out["heading"] - torch.stack([th.cos(), th.sin()], 1)) ** 2).sum(1).mean()
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                    # The step is complete: advance the position a checkpoint records.
                    step += 1
                    batch += 1
                    now = time.perf_counter()
                    elapsed += now - t_mark
                    t_mark = now
                    lv = float(loss.detach())
                    if not math.isfinite(lv):
                        raise ConfigError(
                            f"train.lr: the loss became {lv} at step {step}; lower train.lr (now {tc.lr})"
                        )
                    if step % LOG_EVERY == 0 or step == 1:
                        history["loss"].append({"epoch": epoch, "step": step, "loss": lv, "lr": lr})
                    if interrupted.is_set():
                        raise KeyboardInterrupt
                    if progress is not None:
                        info = {"step": step, "total_steps": total_steps, "elapsed": elapsed, "budget": budget_s,
                                "epoch": epoch, "loss": lv, "lr": lr, "img_s": len(idx) / max(now - t0, 1e-9)}
                        if last_val:
                            info.update(val_px=last_val["mean_px"], val_m=last_val["mean_m"])
                        progress(**info)
                if batch >= steps_per_epoch:
                    last_val = validate()
                    history["val"].append(last_val)
                    epoch += 1
                    batch = 0
                    t_mark = time.perf_counter()  # validation time is not training time
                    save_checkpoint()
                    if interrupted.is_set():
                        raise KeyboardInterrupt
        except KeyboardInterrupt:
            save_checkpoint()
            raise
    if batch > 0:  # a budgeted run stopped inside an epoch: validate where it stopped
        last_val = validate()
        history["val"].append(last_val)
        save_checkpoint()

    # Held-out metrics and the conformal bound (Theorem 1's perception error).
    pred_t, st_t = predict_pixels(model, dataset, split.test, device=device)
    err_t = position_errors(camera.pixel_to_world(pred_t), st_t)
    pred_c, st_c = predict_pixels(model, dataset, split.calibration, device=device)
    err_c = position_errors(camera.pixel_to_world(pred_c), st_c)
    metrics = {
        "test": error_summary(err_t, camera.metres_per_pixel),
        "calibration": error_summary(err_c, camera.metres_per_pixel),
    }
    eps = conformal_bound(err_c, tc.delta)
    eps["eps_hat_px"] = eps["eps_hat_m"] / camera.metres_per_pixel if eps["eps_hat_m"] is not None else None
    eps["test_coverage"] = float(np.mean(err_t <= eps["eps_hat_m"])) if eps["eps_hat_m"] is not None else None
    epochs_done = epoch + batch / steps_per_epoch
    stopped_by = "epochs" if epochs is not None else "budget"
    manifest = dataset.manifest
    mcfg = manifest.config if isinstance(getattr(manifest, "config", None), dict) else {}
    meta = {
        "percopt_version": __version__,
        "head": arch.head,
        "camera": camera.to_dict(),
        "scene": mcfg.get("scene"),
        "normalization": {"mean": [float(v) for v in mean], "std": [float(v) for v in std], "units": "grey levels"},
        "output": "pixel coordinates (u, v) of the camera; metres via camera.pixel_to_world",
        "dataset": {"manifest_hash": dataset.manifest_hash, "n": int(dataset.n), "name": Path(dataset.path).name},
        "training": {
            "model": config_to_dict(cfg.model), "train": config_to_dict(cfg.train), "seed": int(cfg.seed),
            "device": device, "stopped_by": stopped_by, "epochs_requested": epochs, "budget_s": budget_s,
            "epochs": epochs_done, "steps": step, "batch_size": bs, "steps_per_epoch": steps_per_epoch,
            "augment": dict(AUGMENT) if tc.augment else None,
        },
        "split": split.to_dict(),
        "metrics": metrics,
        "eps_hat": eps,
    }
    save_model_dir(workdir, model.cpu(), meta)
    write_train_mcap(workdir / MCAP_FILE, history, meta)
    return TrainResult(
        directory=workdir, architecture=arch, epochs=epochs_done, steps=step, stopped_by=stopped_by,
        metrics=metrics, eps_hat=eps, history=history, elapsed_s=elapsed, resumed=resumed,
    )


# --------------------------------------------------------------------------- training curves


def _flat_schema(title: str, fields: dict[str, str]) -> bytes:
    return json.dumps({
        "title": title, "type": "object",
        "properties": {k: {"type": v} for k, v in fields.items()},
    }).encode()


def write_train_mcap(path: Path, history: dict, meta: dict) -> None:
    """Training curves as MCAP: ``/train/loss`` and ``/val/error`` (JSON messages).

    Timestamps are fixed: step ``s`` is logged at ``s`` seconds after the Unix epoch, so
    the same training gives the same bytes.
    """
    from mcap.writer import Writer

    with atomic_file(path) as tmp, open(tmp, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library=f"percopt {__version__}")
        loss_schema = w.register_schema(
            "percopt.TrainLoss", "jsonschema",
            _flat_schema("percopt.TrainLoss", {"epoch": "integer", "step": "integer", "loss": "number", "lr": "number"}),
        )
        val_fields = {"epoch": "integer", "step": "integer", "n": "integer"}
        val_fields.update({f"{s}_{u}": "number" for u in ("m", "px") for s in ("mean", "median", "p95", "p99", "max")})
        val_schema = w.register_schema("percopt.ValError", "jsonschema", _flat_schema("percopt.ValError", val_fields))
        loss_ch = w.register_channel("/train/loss", "json", loss_schema)
        val_ch = w.register_channel("/val/error", "json", val_schema)
        w.add_metadata("percopt", {
            "version": __version__, "architecture": json.dumps(meta.get("architecture", {})),
            "dataset_manifest_hash": str(meta.get("dataset", {}).get("manifest_hash", "")),
        })
        records = [(r["step"], 0, loss_ch, r) for r in history["loss"]]
        records += [(r["step"], 1, val_ch, r) for r in history["val"]]
        for seq, (s, _, ch, rec) in enumerate(sorted(records, key=lambda t: (t[0], t[1]))):
            t = int(s) * 1_000_000_000
            w.add_message(ch, log_time=t, publish_time=t, sequence=seq,
                          data=json.dumps(rec, sort_keys=True).encode())
        w.finish()


# --------------------------------------------------------------------------- evaluation


@dataclass(frozen=True)
class Evaluation:
    """Errors of a model on a dataset (``percopt evaluate``)."""

    subset: str
    metrics: dict
    eps_hat: dict
    model_eps_hat_m: float | None
    model_eps_coverage: float | None
    positions: np.ndarray
    errors_m: np.ndarray

    def to_dict(self) -> dict:
        return {
            "subset": self.subset,
            "metrics": self.metrics,
            "eps_hat": self.eps_hat,
            "model_eps_hat_m": self.model_eps_hat_m,
            "model_eps_hat_coverage": self.model_eps_coverage,
        }


def evaluate(model: PerceptionNet, meta: dict, dataset, delta: float | None = None, batch_size: int = 1024,
             device: str = "cpu", progress: Callable[[int], None] | None = None) -> Evaluation:
    """Held-out errors and a fresh conformal bound of a trained model on ``dataset``.

    On the model's own training dataset (same manifest hash) the stored split is used:
    metrics on the test split, ``eps_hat`` on the calibration split. On any other
    dataset every image counts: metrics and ``eps_hat`` over all of them, and the
    fraction covered by the model's stored ``eps_hat`` (which should be at least
    ``1 - delta`` when the new data come from the training distribution).
    """
    camera = dataset.camera
    delta = float(delta if delta is not None else meta.get("eps_hat", {}).get("delta", 0.01))
    same = meta.get("dataset", {}).get("manifest_hash") == dataset.manifest_hash and "split" in meta
    if same:
        test_idx = np.asarray(meta["split"]["test"], dtype=np.int64)
        cal_idx = np.asarray(meta["split"]["calibration"], dtype=np.int64)
        subset = "test split (the model's training dataset)"
    else:
        test_idx = cal_idx = np.arange(dataset.n, dtype=np.int64)
        subset = "all images"
    preds, states = [], []
    for i in range(0, test_idx.size, batch_size):
        p, s = predict_pixels(model, dataset, test_idx[i:i + batch_size], batch_size, device)
        preds.append(p)
        states.append(s)
        if progress is not None:
            progress(p.shape[0])
    pred = np.concatenate(preds) if preds else np.zeros((0, 2))
    st = np.concatenate(states) if states else np.zeros((0, 3))
    err = position_errors(camera.pixel_to_world(pred), st)
    if same:
        pc, sc = predict_pixels(model, dataset, cal_idx, batch_size, device)
        err_cal = position_errors(camera.pixel_to_world(pc), sc)
    else:
        err_cal = err
    eps = conformal_bound(err_cal, delta)
    eps["eps_hat_px"] = eps["eps_hat_m"] / camera.metres_per_pixel if eps["eps_hat_m"] is not None else None
    stored = meta.get("eps_hat", {}).get("eps_hat_m")
    coverage = float(np.mean(err <= stored)) if stored is not None and err.size else None
    return Evaluation(
        subset=subset, metrics=error_summary(err, camera.metres_per_pixel), eps_hat=eps,
        model_eps_hat_m=stored, model_eps_coverage=coverage, positions=st[:, :2], errors_m=err,
    )
