"""Training of the perception network ``p_hat``: set-up, step, validate, checkpoint, finish.

:func:`train` fits a :class:`~percopt_cli.perception.model.PerceptionNet` on a batch source
(:mod:`percopt_cli.perception.sources`: a fixed dataset, or fresh images rendered from the
config as training goes) and writes a model directory. :class:`Trainer` holds the run and
names its steps as PyTorch Lightning separates them: :meth:`Trainer.setup` (model,
optimizer, normalization, resume), :meth:`Trainer.training_step`, :meth:`Trainer.validate`,
:meth:`Trainer.save_checkpoint` and :meth:`Trainer.finish` (held-out metrics, the
conformal ``eps_hat`` at every level, the model directory).

Everything random comes from the config seed through ``numpy.random.SeedSequence``, so
on a CPU the same config, seed and epoch count give the same weights, and an interrupted
run resumed from its checkpoint reaches the same weights as an uninterrupted one.

Schedule (one-cycle cosine): the learning rate rises linearly from ``lr / 10`` to ``lr``
over the first 5 % of training, then follows ``lr (1 + cos(pi s)) / 2`` down to
``lr / 1000`` for the rest, ``s`` the fraction of the remaining training done. Training
progress is measured in optimizer steps with ``--epochs`` and in wall-clock time with a
``--budget`` (so a budgeted run anneals fully by its deadline).

On CUDA (``train.device: cuda`` or ``auto``) the forward and backward passes run under
``torch.autocast`` (bfloat16 where the GPU has it, else float16 with a gradient scaler)
and each batch travels to the GPU as uint8 from pinned memory; the CPU path is plain
float32 (bfloat16 autocast on a CPU without bf16 instructions is several times slower).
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
from collections.abc import Callable, Iterable, Iterator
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
from percopt_cli.core.errors import ArgumentError, ConfigError
from percopt_cli.perception.metrics import (
    EPS_LEVELS,
    calibration_needed,
    conformal_bound,
    conformal_levels,
    error_summary,
    position_errors,
)
from percopt_cli.perception.model import Architecture, PerceptionNet, build_model, resolve_architecture, save_model_dir
from percopt_cli.perception.sources import Batch, DatasetSource, FreshSource, Prefetcher, Split, make_split

__all__ = [
    "parse_budget",
    "make_split",
    "Split",
    "resolve_device",
    "train",
    "Trainer",
    "TrainResult",
    "predict",
    "predict_pixels",
    "resumable_dir",
    "check_calibration_size",
    "CHECKPOINT_FILE",
]

CHECKPOINT_FILE = "checkpoint.pt"
LOG_EVERY = 10  # steps between /train/loss messages
AUGMENT = {"brightness": 0.05, "contrast": 0.05, "noise": 2.0}  # fraction, fraction, grey levels
POOL_BATCHES = 8  # hard-example mining keeps the hardest of about this many batches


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
    """Standard normal samples that :func:`prepare_batch` slices its sensor noise from.

    Drawing fresh normals for every pixel of every batch costs as much as the network's
    forward pass; a window at a random offset of a fixed bank is as good for a light
    augmentation and costs one read.
    """
    return torch.randn(size, generator=torch.Generator().manual_seed(seed))


def _to_float(images: np.ndarray, device: str) -> torch.Tensor:
    """uint8 ``(N, H, W, 3)`` -> float ``(N, 3, H, W)`` (a channels-last view) on ``device``."""
    if device == "cpu":
        # numpy's uint8 -> float32 conversion is several times faster than torch's on a CPU
        return torch.from_numpy(np.asarray(images, dtype=np.float32)).permute(0, 3, 1, 2)
    raw = torch.from_numpy(np.ascontiguousarray(images)).pin_memory().to(device, non_blocking=True)
    return raw.permute(0, 3, 1, 2).float()  # a quarter of the bytes over the bus, converted there


def prepare_batch(images: np.ndarray, mean: torch.Tensor, std: torch.Tensor, g: torch.Generator | None,
                  bank: torch.Tensor | None, device: str = "cpu") -> torch.Tensor:
    """uint8 ``(N, H, W, 3)`` -> normalized float ``(N, 3, H, W)`` on ``device``, optionally augmented.

    The light photometric augmentation (``g`` given) is, per image, a brightness offset
    ``o ~ U(-b, b) * 255``, a contrast gain ``k ~ 1 + U(-c, c)`` about the image mean
    ``m`` and Gaussian sensor noise ``s n`` (``AUGMENT``; ``n`` a window of ``bank`` at a
    random offset): ``x' = k (x - m) + m + o + s n``. It is fused with the normalization
    ``(x' - mu) / sigma`` into one multiply-add per pixel (memory traffic, not
    arithmetic, bounds this step on a CPU). No geometric change, so the position labels
    stay exact; no clipping to [0, 255] (the shifts are a few grey levels). ``mean``,
    ``std`` and ``bank`` live on ``device``; the random draws come from ``g`` on the CPU.
    """
    x = _to_float(images, device)
    n = x.shape[0]
    if g is None:
        return torch.addcmul(-mean / std, x, 1.0 / std)
    b, c, s = AUGMENT["brightness"], AUGMENT["contrast"], AUGMENT["noise"]
    off = ((torch.rand(n, 1, 1, 1, generator=g) * 2 - 1) * (b * 255)).to(x.device)
    gain = (1 + (torch.rand(n, 1, 1, 1, generator=g) * 2 - 1) * c).to(x.device)
    m = x[:, :, ::4, ::4].mean(dim=(1, 2, 3), keepdim=True)  # a 1/16 subsample is enough for the mean
    scale = gain / std  # (N, 3, 1, 1)
    shift = (m * (1 - gain) + off - mean) / std
    out = torch.addcmul(shift, x, scale)
    k = out.numel()
    if bank is not None and k <= bank.numel():
        start = int(torch.randint(0, bank.numel() - k + 1, (1,), generator=g))
        out.addcmul_(bank[start:start + k].view(out.shape), s / std)
    else:
        out.addcmul_(torch.randn(out.shape, generator=g).to(x.device), s / std)
    return out


def _loss_distance(out: dict, target_px: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Per image: Huber loss (1 px) on the Euclidean pixel error, robust early, quadratic near zero."""
    d = torch.sqrt(((out["pixel"].float() - target_px) ** 2).sum(dim=1) + 1e-8)
    return torch.where(d < 1.0, 0.5 * d**2, d - 0.5)


def _loss_cells(out: dict, target_px: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Per image: the paper's training, cross-entropy of the road-cell class."""
    return nn.functional.cross_entropy(out["logits"].float(), cells.long(), reduction="none")


LOSSES: dict[str, Callable] = {"heatmap": _loss_distance, "regress": _loss_distance, "cells": _loss_cells}


def heatmap_target(target_px: torch.Tensor, centres: torch.Tensor, stride: float) -> torch.Tensor:
    """``(N, K)``: the true position's bilinear weights on the heatmap's ``K`` locations (a peaked target).

    The locations form a regular ``n x n`` grid with spacing ``stride`` from ``centres[0]``;
    a position between four locations gives each the bilinear weight of its distance, so
    the target's mean is the position itself (clamped to the grid at the border).
    """
    n = int(round(math.sqrt(centres.shape[0])))
    g = ((target_px - centres[0]) / stride).clamp(0, n - 1)  # (N, 2) fractional (column, row)
    lo = g.floor().clamp(max=n - 2 if n > 1 else 0)
    f = g - lo
    t = torch.zeros(target_px.shape[0], n * n, device=target_px.device, dtype=torch.float32)
    for dc, dr in ((0, 0), (1, 0), (0, 1), (1, 1)):
        col, row = (lo[:, 0] + dc).clamp(max=n - 1), (lo[:, 1] + dr).clamp(max=n - 1)
        wgt = (f[:, 0] if dc else 1 - f[:, 0]) * (f[:, 1] if dr else 1 - f[:, 1])
        t.scatter_add_(1, (row * n + col).long().unsqueeze(1), wgt.unsqueeze(1).float())
    return t


def _loss_heatmap_ce(out: dict, target_px: torch.Tensor, head) -> torch.Tensor:
    """Per image: cross-entropy of the heatmap's softmax against :func:`heatmap_target`."""
    t = heatmap_target(target_px, head.centres, head.stride)
    return -(t * torch.log_softmax(out["logits"].float(), dim=-1)).sum(-1)


def _seed_int(*key: int, root: int) -> int:
    """A 63-bit seed for ``key`` spawned from the root seed (SeedSequence spawn keys)."""
    ss = np.random.SeedSequence(entropy=root, spawn_key=tuple(int(k) for k in key))
    return int(ss.generate_state(1, dtype=np.uint64)[0]) >> 1


# Spawn-key roots of the independent streams (split uses SeedSequence(seed).spawn(1)[0];
# the epoch permutation is key 2 in sources.py; the fresh source uses 5 and 6).
_KEY_INIT, _KEY_EPOCH, _KEY_BATCH, _KEY_NOISE = 1, 2, 3, 4


def predict(model: PerceptionNet, batches: Iterable[Batch], device: str = "cpu",
            progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel estimates ``(k, 2)``, true states ``(k, 3)`` and the images' ``(k,)`` indices in ``batches``' order.

    (The third array is ``arange(k)``; it keeps the signature open for callers that keep
    the images of the worst errors: :func:`percopt_cli.perception.evaluate.evaluate`.)
    """
    model.eval()
    preds, states = [], []
    with torch.inference_mode():
        for b in batches:
            x = torch.from_numpy(np.ascontiguousarray(b.images)).to(device)
            preds.append(model(x)["pixel"].double().cpu().numpy())
            states.append(np.asarray(b.states, dtype=np.float64))
            if progress is not None:
                progress(len(b.images))
    if not preds:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64)
    pred = np.concatenate(preds)
    return pred, np.concatenate(states), np.arange(pred.shape[0])


def predict_pixels(model: PerceptionNet, dataset, indices: np.ndarray, batch_size: int = 1024,
                   device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Predicted pixel coordinates ``(k, 2)`` and true states ``(k, 3)`` of dataset images."""
    def chunks() -> Iterator[Batch]:
        for i in range(0, len(indices), batch_size):
            images, st, lab = dataset.read(indices[i:i + batch_size])
            yield Batch(images, np.asarray(st, dtype=np.float64), np.asarray(lab))

    pred, st, _ = predict(model, chunks(), device)
    return pred, st


def _normalization(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std (grey levels) of a sample of training images."""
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


# --------------------------------------------------------------------------- hard examples


class HardPool:
    """The highest-loss training images seen so far (hard-example mining, ``train.fresh.mine_share``).

    After every step the batch's images join the pool with their loss and only the
    ``capacity`` highest stay (ties: the earlier first); before a step the last ``k``
    images of the batch are replaced by the ``k`` hardest of the pool, which leave it and
    come back with their new loss. Deterministic, and saved in the checkpoint.
    """

    def __init__(self, k: int, capacity: int) -> None:
        self.k, self.capacity = int(k), int(capacity)
        self.images = self.states = self.labels = self.loss = None

    def __len__(self) -> int:
        return 0 if self.loss is None else int(self.loss.size)

    def mix(self, batch: Batch) -> Batch:
        if self.k == 0 or len(self) < self.k:
            return batch
        take = np.argsort(-self.loss, kind="stable")[:self.k]
        keep = np.setdiff1d(np.arange(len(self)), take)
        images = np.concatenate([batch.images[:-self.k], self.images[take]])
        states = np.concatenate([batch.states[:-self.k], self.states[take]])
        labels = np.concatenate([batch.labels[:-self.k], self.labels[take]])
        self.images, self.states, self.labels, self.loss = (a[keep] for a in (self.images, self.states,
                                                                              self.labels, self.loss))
        return Batch(images, states, labels)

    def add(self, batch: Batch, loss: np.ndarray) -> None:
        if self.k == 0:
            return
        parts = [(batch.images, batch.states, batch.labels, np.asarray(loss, dtype=np.float64))]
        if len(self):
            parts.insert(0, (self.images, self.states, self.labels, self.loss))
        images, states, labels, lv = (np.concatenate(a) for a in zip(*parts, strict=True))
        best = np.sort(np.argsort(-lv, kind="stable")[:self.capacity])
        self.images, self.states, self.labels, self.loss = images[best], states[best], labels[best], lv[best]

    def state_dict(self) -> dict:
        if not len(self):
            return {}
        return {"images": torch.from_numpy(self.images.copy()), "states": torch.from_numpy(self.states.copy()),
                "labels": torch.from_numpy(self.labels.copy()), "loss": torch.from_numpy(self.loss.copy())}

    def load_state_dict(self, d: dict) -> None:
        if d:
            self.images, self.states, self.labels, self.loss = (d[k].numpy() for k in ("images", "states", "labels",
                                                                                         "loss"))


# --------------------------------------------------------------------------- the run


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
    eps_levels: dict | None = None


class Trainer:
    """One training run: :meth:`setup`, then :meth:`fit` (steps, validations, checkpoints), then :meth:`finish`.

    Parameters are those of :func:`train`; ``source`` is a
    :class:`~percopt_cli.perception.sources.DatasetSource` or
    :class:`~percopt_cli.perception.sources.FreshSource`.
    """

    def __init__(self, cfg, source, workdir: Path, *, epochs: int | None, budget_s: float | None,
                 device: str = "cpu", progress: Callable[..., None] | None = None,
                 on_finish: Callable[[int], None] | None = None) -> None:
        """``on_finish(images)``: called when training is done and the held-out sets (``images`` in all,
        the calibration set twice: errors, then confidences) are being measured."""
        if (epochs is None) == (budget_s is None):
            raise ArgumentError("give exactly one of --epochs and --budget")
        self.cfg, self.source, self.workdir = cfg, source, Path(workdir)
        self.epochs, self.budget_s, self.device, self.progress = epochs, budget_s, device, progress
        self.on_finish = on_finish
        self.root = int(cfg.seed)
        n_classes = int(source.cells.n_classes) if source.cells is not None else 0
        self.arch = resolve_architecture(cfg.model, source.camera.size, n_classes)
        check_calibration_size(source.sizes()["calibration"], cfg.train.delta, "train.delta")
        self.steps_per_epoch = source.steps_per_epoch
        self.total_steps = epochs * self.steps_per_epoch if epochs is not None else None
        self.epoch = self.batch = self.step = 0
        self.elapsed = 0.0
        self.history: dict[str, list] = {"loss": [], "val": []}
        self.resumed = False
        self.ckpt_path = self.workdir / CHECKPOINT_FILE

    # ----------------------------------------------------------------- set-up

    def setup(self) -> None:
        """Model (seeded), normalization, optimizer, augmentation bank, mixed precision; resume."""
        tc, arch = self.cfg.train, self.arch
        model = build_model(arch, seed=_seed_int(_KEY_INIT, root=self.root))
        self.mean, self.std = _normalization(self.source.normalization_images())
        model.set_normalization(self.mean, self.std)
        if arch.head == "cells":
            model.set_cells(self.source.camera.world_to_pixel(self.source.cells.centres))
        self.model = model.to(self.device)
        decay, no_decay = [], []
        for _name, p in model.named_parameters():
            (no_decay if p.ndim <= 1 else decay).append(p)
        self.opt = torch.optim.AdamW(
            [{"params": decay, "weight_decay": tc.weight_decay}, {"params": no_decay, "weight_decay": 0.0}], lr=tc.lr)
        self.loss_fn = LOSSES[arch.head]
        bank = noise_bank(_seed_int(_KEY_NOISE, root=self.root)) if tc.augment else None
        self.bank = bank.to(self.device) if bank is not None else None
        self.mean_t, self.std_t = model.mean.detach().clone(), model.std.detach().clone()
        k = int(round(tc.fresh.mine_share * self.source.batch_size))
        self.pool = HardPool(k, POOL_BATCHES * self.source.batch_size)
        self.amp_dtype, self.scaler = _mixed_precision(self.device)
        self._resume()

    def _run_key(self) -> str:
        """Hash of everything a checkpoint must agree with to be resumed."""
        cfg = self.cfg
        return config_hash({
            "model": config_to_dict(cfg.model), "train": config_to_dict(cfg.train), "seed": cfg.seed,
            "arch": self.arch.to_dict(), **self.source.key(), "epochs": self.epochs, "budget": self.budget_s,
        })

    def _resume(self) -> None:
        if not self.ckpt_path.is_file():
            return
        try:
            ck = torch.load(self.ckpt_path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001
            raise ArgumentError(f"{self.ckpt_path}: unreadable checkpoint ({exc.__class__.__name__}); "
                                "drop --resume") from None
        if ck.get("run_key") != self._run_key():
            raise ArgumentError(
                f"{self.ckpt_path}: this checkpoint was made with another config, seed, dataset or "
                "--epochs/--budget; rerun with the same ones or drop --resume"
            )
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.pool.load_state_dict(ck.get("pool") or {})
        self.epoch, self.batch, self.step = int(ck["epoch"]), int(ck["batch"]), int(ck["step"])
        self.elapsed = float(ck["elapsed"])
        self.history = json.loads(ck["history"])
        self.resumed = True

    # ----------------------------------------------------------------- one step

    def frac_done(self) -> float:
        return self.step / self.total_steps if self.total_steps is not None else self.elapsed / self.budget_s

    def finished(self) -> bool:
        return (self.epoch >= self.epochs) if self.epochs is not None else self.elapsed >= self.budget_s

    def training_step(self, batch: Batch) -> float:
        """One optimizer step on ``batch`` (hard examples mixed in); returns the mean loss."""
        batch = self.pool.mix(batch)
        dev = self.device
        g = None
        if self.cfg.train.augment:
            g = torch.Generator().manual_seed(_seed_int(_KEY_BATCH, self.epoch, self.batch, root=self.root))
        x = prepare_batch(batch.images, self.mean_t, self.std_t, g, self.bank, dev)
        target = torch.as_tensor(self.source.camera.world_to_pixel(batch.states[:, :2]), dtype=torch.float32,
                                 device=dev)
        lab = torch.as_tensor(batch.labels, device=dev)
        lr = lr_at(self.frac_done(), self.cfg.train.lr)
        for group in self.opt.param_groups:
            group["lr"] = lr
        with _autocast(dev, self.amp_dtype):
            out = self.model.forward_float(x)
            per = self.loss_fn(out, target, lab)
            if self.cfg.train.heatmap_loss > 0 and self.arch.head == "heatmap":
                per = per + self.cfg.train.heatmap_loss * _loss_heatmap_ce(out, target, self.model.head)
            if "heading" in out:
                th = torch.as_tensor(batch.states[:, 2], dtype=torch.float32, device=dev)
                per = per + ((out["heading"].float() - torch.stack([th.cos(), th.sin()], 1)) ** 2).sum(1)
        loss = per.mean()
        self.opt.zero_grad(set_to_none=True)
        if self.scaler is not None:
            self.scaler.scale(loss).backward()
            self.scaler.step(self.opt)
            self.scaler.update()
        else:
            loss.backward()
            self.opt.step()
        self.pool.add(batch, per.detach().float().cpu().numpy())
        self.last_lr = lr
        return float(loss.detach())

    # ----------------------------------------------------------------- validation and checkpoints

    def held_out_errors(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Errors (metres) and true states of the held-out set ``name``."""
        pred, st, _ = predict(self.model, self.source.held_out(name), self.device)
        self.model.train()
        return position_errors(self.source.camera.pixel_to_world(pred), st), st

    def calibrated_threshold(self, err_px: np.ndarray) -> dict:
        """The model's ``confidence`` record: its views' cut and ``perception.reject_below: auto``'s threshold.

        On the calibration images, in the order of ``err_px`` (their errors, px), with the
        eager network (the estimator's reference): first the masses, whose
        :data:`~percopt_cli.perception.confidence.VIEW_SHARE` quantile is the cut below
        which the views run (``view_below``, :func:`~percopt_cli.perception.confidence.view_cut`);
        then the confidence the closed loop reads with that cut, whose
        :data:`~percopt_cli.perception.confidence.AUTO_REJECT_SHARE` quantile is the
        threshold; with it the accepted tail there.
        """
        from percopt_cli.perception.confidence import AUTO_REJECT_SHARE, VIEW_SHARE, confidence, mass, view_cut
        from percopt_cli.perception.evalset import tradeoff

        def forward(images: np.ndarray) -> dict:
            return self.model(torch.from_numpy(np.ascontiguousarray(images)).to(self.device))

        self.model.eval()
        with torch.inference_mode():
            masses = [mass(forward(b.images)).double().cpu().numpy() for b in self.source.held_out("calibration")]
            cut = view_cut(np.concatenate(masses)) if masses else None
            conf = [confidence(forward(b.images), b.images, forward, self.arch, cut).cpu().numpy()
                    for b in self.source.held_out("calibration")] if masses else []
        self.model.train()
        conf = np.concatenate(conf) if conf else np.zeros(0)
        row = tradeoff(err_px, conf, (AUTO_REJECT_SHARE,))[0] if conf.size else {"threshold": None}
        return {"view_share": VIEW_SHARE, "view_below": cut, "reject_share": AUTO_REJECT_SHARE,
                "reject_below": row["threshold"], "images": int(conf.size),
                "on_calibration": {k: v for k, v in row.items() if k not in ("threshold", "target_share")}}

    def validate(self) -> dict:
        err, _ = self.held_out_errors("val")
        return {"epoch": self.epoch, "step": self.step,
                **error_summary(err, self.source.camera.metres_per_pixel)}

    def save_checkpoint(self) -> None:
        state = {
            "run_key": self._run_key(), "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
            "epoch": self.epoch, "batch": self.batch, "step": self.step, "elapsed": self.elapsed,
            "history": json.dumps(self.history), "pool": self.pool.state_dict(),
        }
        with atomic_file(self.ckpt_path) as tmp:
            torch.save(state, tmp)

    # ----------------------------------------------------------------- the loop

    def fit(self) -> TrainResult:
        """Steps until the epochs or the budget are done; validate and checkpoint after each epoch."""
        self.setup()
        self.model.train()
        with _deferred_interrupts() as interrupted, Prefetcher(self.source) as feed:
            try:
                while not self.finished():
                    self._run_epoch(feed, interrupted)
            except KeyboardInterrupt:
                self.save_checkpoint()
                raise
        if self.batch > 0:  # a budgeted run stopped inside an epoch: validate where it stopped
            self.history["val"].append(self.validate())
            self.save_checkpoint()
        return self.finish()

    def _run_epoch(self, feed: Prefetcher, interrupted: threading.Event) -> None:
        last_val = self.history["val"][-1] if self.history["val"] else {}
        t_mark = time.perf_counter()
        while self.batch < self.steps_per_epoch and not self.finished():
            t0 = time.perf_counter()
            batch = feed.get(self.epoch, self.batch)
            lv = self.training_step(batch)
            self.step += 1  # the step is complete: advance the position a checkpoint records
            self.batch += 1
            now = time.perf_counter()
            self.elapsed += now - t_mark
            t_mark = now
            if not math.isfinite(lv):
                raise ConfigError(f"train.lr: the loss became {lv} at step {self.step}; lower train.lr "
                                  f"(now {self.cfg.train.lr})")
            if self.step % LOG_EVERY == 0 or self.step == 1:
                self.history["loss"].append({"epoch": self.epoch, "step": self.step, "loss": lv, "lr": self.last_lr})
            if interrupted.is_set():
                raise KeyboardInterrupt
            self._report(lv, len(batch.images) / max(now - t0, 1e-9), last_val)
        if self.batch >= self.steps_per_epoch:
            self.history["val"].append(self.validate())
            self.epoch += 1
            self.batch = 0
            self.save_checkpoint()  # validation time is not training time: t_mark restarts next epoch
            if interrupted.is_set():
                raise KeyboardInterrupt

    def _report(self, lv: float, img_s: float, last_val: dict) -> None:
        if self.progress is None:
            return
        info = {"step": self.step, "total_steps": self.total_steps, "elapsed": self.elapsed,
                "budget": self.budget_s, "epoch": self.epoch, "loss": lv, "lr": self.last_lr, "img_s": img_s}
        if last_val:
            info.update(val_px=last_val["mean_px"], val_m=last_val["mean_m"])
        self.progress(**info)

    # ----------------------------------------------------------------- finish

    def finish(self) -> TrainResult:
        """Held-out metrics, ``eps_hat`` at ``train.delta`` and at every level, the model directory."""
        cam, tc = self.source.camera, self.cfg.train
        if self.on_finish is not None:
            sizes = self.source.sizes()
            self.on_finish(int(sizes["test"] + 2 * sizes["calibration"]))
        err_t, _ = self.held_out_errors("test")
        err_c, _ = self.held_out_errors("calibration")
        mpp = cam.metres_per_pixel
        metrics = {"test": error_summary(err_t, mpp), "calibration": error_summary(err_c, mpp)}
        eps = _eps_record(err_c, tc.delta, mpp)
        eps["test_coverage"] = float(np.mean(err_t <= eps["eps_hat_m"])) if eps["eps_hat_m"] is not None else None
        levels = conformal_levels(err_c, sorted({*EPS_LEVELS, float(tc.delta)}, reverse=True), mpp)
        epochs_done = self.epoch + self.batch / self.steps_per_epoch
        stopped_by = "epochs" if self.epochs is not None else "budget"
        meta = self._meta(metrics, eps, levels, epochs_done, stopped_by)
        meta["confidence"] = self.calibrated_threshold(err_c / mpp)
        save_model_dir(self.workdir, self.model.cpu(), meta)
        return TrainResult(
            directory=self.workdir, architecture=self.arch, epochs=epochs_done, steps=self.step,
            stopped_by=stopped_by, metrics=metrics, eps_hat=eps, history=self.history, elapsed_s=self.elapsed,
            resumed=self.resumed, eps_levels=levels,
        )

    def _meta(self, metrics: dict, eps: dict, levels: dict, epochs_done: float, stopped_by: str) -> dict:
        cfg, tc, src = self.cfg, self.cfg.train, self.source
        described = src.describe()
        return {
            "percopt_version": __version__,
            "head": self.arch.head,
            "camera": src.camera.to_dict(),
            "scene": described["scene"],
            "normalization": {"mean": [float(v) for v in self.mean], "std": [float(v) for v in self.std],
                              "units": "grey levels"},
            "output": "pixel coordinates (u, v) of the camera; metres via camera.pixel_to_world",
            "dataset": described["dataset"],
            "data_config": described["data_config"],
            "training": {
                "model": config_to_dict(cfg.model), "train": config_to_dict(tc), "seed": int(cfg.seed),
                "mode": src.mode, "device": self.device, "mixed_precision": str(self.amp_dtype).replace("torch.", "")
                if self.amp_dtype is not None else None, "stopped_by": stopped_by,
                "epochs_requested": self.epochs, "budget_s": self.budget_s, "epochs": epochs_done, "steps": self.step,
                "batch_size": src.batch_size, "steps_per_epoch": self.steps_per_epoch,
                "augment": dict(AUGMENT) if tc.augment else None,
            },
            "split": described["split"],
            "calibration": described["calibration"],
            "metrics": metrics,
            "eps_hat": eps,
            "eps_hat_levels": levels,
        }


def _eps_record(err_c: np.ndarray, delta: float, mpp: float) -> dict:
    eps = conformal_bound(err_c, delta)
    eps["eps_hat_px"] = eps["eps_hat_m"] / mpp if eps["eps_hat_m"] is not None else None
    return eps


def _mixed_precision(device: str):
    """``(autocast dtype or None, GradScaler or None)``: bf16 on a CUDA GPU that has it, else fp16 + scaler."""
    if device != "cuda":
        return None, None
    if torch.cuda.is_bf16_supported():
        return torch.bfloat16, None
    return torch.float16, torch.amp.GradScaler("cuda")


def _autocast(device: str, dtype):
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device, dtype=dtype)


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
    """Train ``p_hat`` and write the model directory contents into ``workdir``.

    Minimizes the head's loss (:data:`LOSSES`: Huber on the pixel error for ``heatmap``
    and ``regress``, the paper's cell cross-entropy for ``cells``) plus, with
    ``model.heading``, ``|h_hat - (cos theta, sin theta)|^2``; AdamW (no decay on
    biases and norms), one-cycle cosine schedule (module docstring).

    Parameters
    ----------
    cfg : ExperimentConfig (sections ``model``, ``train``, ``seed``; for fresh images also
        ``scene``, ``camera``, ``render`` and ``dataset``).
    dataset : an opened dataset (``percopt_cli.io.dataset.open_dataset``), or None to
        train on fresh images rendered from ``cfg`` (:class:`~.sources.FreshSource`).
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
        Bad split, dataset without cells for a cells head, a calibration set too small for
        ``train.delta``, a checkpoint from another run.
    """
    source = FreshSource(cfg) if dataset is None else DatasetSource(dataset, cfg)
    return Trainer(cfg, source, workdir, epochs=epochs, budget_s=budget_s, device=device, progress=progress).fit()
