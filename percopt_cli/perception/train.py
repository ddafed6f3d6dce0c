"""Training of the perception network ``p_hat``: set-up, step, validate, checkpoint, finish.

:class:`Trainer` fits a :class:`~percopt_cli.perception.model.PerceptionNet` on a batch
source (:mod:`percopt_cli.perception.sources`: a fixed dataset, or fresh images rendered
from the config as training goes) for a fixed number of optimizer steps, and writes a model
directory. Its steps are named as PyTorch Lightning separates them: :meth:`Trainer.setup`,
:meth:`Trainer.training_step`, :meth:`Trainer.validate`, :meth:`Trainer.save_checkpoint`
and :meth:`Trainer.finish` (held-out metrics, the conformal ``eps_hat`` at every level, the
confidence threshold, the model directory).

Training stops by work (``train.steps``, or ``train.epochs``), never by the clock, and
everything random comes from the config seed through ``numpy.random.SeedSequence``: on a
CPU the same config, seed and thread count give the same ``model.pt`` and ``model.json``
bytes however busy the machine is, and a run resumed from its checkpoint reaches the bytes
of an uninterrupted one. An optional wall-clock cap (``train.budget``) may cut the steps
short; the model then says so (``training.stopped_by: budget``).

On CUDA the forward and backward passes run under ``torch.autocast`` (bfloat16 where the
GPU has it, else float16 with a gradient scaler); the CPU path is plain float32.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from percopt_cli import __version__
from percopt_cli.core.atomic import atomic_file
from percopt_cli.core.config import config_hash, config_to_dict
from percopt_cli.core.errors import ArgumentError, ConfigError
from percopt_cli.core.reprs import short_repr
from percopt_cli.perception.batches import (
    AUGMENT,
    POOL_BATCHES,
    HardPool,
    lr_at,
    noise_bank,
    normalization,
    prepare_batch,
)
from percopt_cli.perception.losses import LOSSES, heatmap_ce, heatmap_target
from percopt_cli.perception.metrics import EPS_LEVELS, conformal_bound, conformal_levels, error_summary, position_errors
from percopt_cli.perception.model import Architecture, PerceptionNet, build_model, resolve_architecture, save_model_dir
from percopt_cli.perception.predict import predict, predict_pixels
from percopt_cli.perception.run_dir import CHECKPOINT_FILE, deferred_interrupts, find_partial, resumable_dir
from percopt_cli.perception.sources import Batch, DatasetSource, FreshSource, Prefetcher, Split, make_split
from percopt_cli.perception.train_plan import (
    check_calibration_size,
    parse_budget,
    resolve_device,
    set_torch_threads,
)

__all__ = [
    "parse_budget", "make_split", "Split", "resolve_device", "set_torch_threads", "train", "Trainer",
    "TrainResult", "predict", "predict_pixels", "resumable_dir", "find_partial", "check_calibration_size",
    "CHECKPOINT_FILE", "lr_at", "HardPool", "heatmap_target", "GUARD_PX", "threshold_record", "SNAPSHOT_DIR", "PerceptionNet",
]

LOG_EVERY = 10  # steps between /train/loss messages
SNAPSHOT_DIR = "snapshots"  # train.snapshots: <model dir>/snapshots/step-<N>.pt
GUARD_PX = 1.5
"""The calibrated threshold also holds every calibration image with a larger error (px): the
gate of a model that is not yet good holds more instead of passing confident gross errors."""


def _seed_int(*key: int, root: int) -> int:
    """A 63-bit seed for ``key`` spawned from the root seed (SeedSequence spawn keys)."""
    ss = np.random.SeedSequence(entropy=root, spawn_key=tuple(int(k) for k in key))
    return int(ss.generate_state(1, dtype=np.uint64)[0]) >> 1


# Spawn-key roots of the independent streams (split uses SeedSequence(seed).spawn(1)[0];
# the epoch permutation is key 2 in sources.py; the fresh source uses 5 and 6).
_KEY_INIT, _KEY_EPOCH, _KEY_BATCH, _KEY_NOISE = 1, 2, 3, 4


@dataclass(frozen=True)
class TrainResult:
    """What a training run produced (also stored in ``model.json``, except ``elapsed_s``)."""

    __repr__ = short_repr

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
    steps_requested: int | None = None
    confidence: dict | None = None


class Trainer:
    """One training run: :meth:`setup`, then :meth:`fit` (steps, validations, checkpoints), then :meth:`finish`.

    ``steps`` or ``epochs`` (exactly one) is the stopping rule; ``budget_s`` an optional cap on
    the whole :meth:`fit`, measurement included, which keeps ``reserve_s`` seconds for it
    (:func:`~percopt_cli.perception.train_plan.estimate` measures them). ``snapshots``: steps
    at which the weights are also saved (:data:`SNAPSHOT_DIR`). ``on_finish(images)`` is
    called when training is done and the held-out sets are being measured.
    """

    def __init__(self, cfg, source, workdir: Path, *, steps: int | None = None, epochs: int | None = None,
                 budget_s: float | None = None, reserve_s: float = 0.0, snapshots=(), device: str = "cpu",
                 progress: Callable[..., None] | None = None, on_finish: Callable[[int], None] | None = None) -> None:
        if (steps is None) == (epochs is None):
            raise ArgumentError("give exactly one of --steps and --epochs")
        self.cfg, self.source, self.workdir = cfg, source, Path(workdir)
        self.epochs, self.budget_s, self.reserve_s, self.device = epochs, budget_s, float(reserve_s), device
        self.progress, self.on_finish = progress, on_finish
        self.root = int(cfg.seed)
        n_classes = int(source.cells.n_classes) if source.cells is not None else 0
        self.arch = resolve_architecture(cfg.model, source.camera.size, n_classes)
        check_calibration_size(source.sizes()["calibration"], cfg.train.delta, "train.delta")
        self.steps_per_epoch = source.steps_per_epoch
        self.total_steps = int(steps) if steps is not None else int(epochs) * self.steps_per_epoch
        self.snapshots = sorted({int(s) for s in snapshots if 0 < int(s) <= self.total_steps})
        self.epoch = self.batch = self.step = 0
        self.elapsed = 0.0
        self.capped = False
        self.history: dict[str, list] = {"loss": [], "val": []}
        self.resumed = False
        self.ckpt_path = self.workdir / CHECKPOINT_FILE
        self._deadline = math.inf

    def probe(self) -> Trainer:
        """A throwaway copy for timing (same config and source, no output, no progress)."""
        return Trainer(self.cfg, self.source, self.workdir / ".probe-never-written", steps=self.total_steps,
                       device=self.device)

    # ----------------------------------------------------------------- set-up

    def setup(self) -> None:
        """Model (seeded), normalization, optimizer, augmentation bank, mixed precision; resume."""
        tc, arch = self.cfg.train, self.arch
        model = build_model(arch, seed=_seed_int(_KEY_INIT, root=self.root))
        self.mean, self.std = normalization(self.source.normalization_images())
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
        """Hash of everything a checkpoint must agree with to be resumed (a cap does not change the steps)."""
        cfg = self.cfg
        train = {k: v for k, v in config_to_dict(cfg.train).items() if k not in ("budget", "snapshots", "threads")}
        return config_hash({
            "model": config_to_dict(cfg.model), "train": train, "seed": cfg.seed,
            "arch": self.arch.to_dict(), **self.source.key(), "total_steps": self.total_steps,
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
                "--steps/--epochs; rerun with the same ones or drop --resume"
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
        return self.step / self.total_steps

    def finished(self) -> bool:
        if self.step >= self.total_steps:
            return True
        if time.perf_counter() >= self._deadline:
            self.capped = True
        return self.capped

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
                per = per + self.cfg.train.heatmap_loss * heatmap_ce(out, target, self.model.head)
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

    def _forward(self, images: np.ndarray) -> dict:
        return self.model(torch.from_numpy(np.ascontiguousarray(images)).to(self.device))

    def measure_chunk(self, chunk: Batch, cut: float = 0.5) -> None:
        """The finish's work on one chunk: errors and masses, then the confidence (timed by ``estimate``)."""
        from percopt_cli.perception.confidence import confidence, mass

        self.model.eval()
        with torch.inference_mode():
            out = self._forward(chunk.images)
            mass(out)
            confidence(out, chunk.images, self._forward, self.arch, cut)
        self.model.train()

    def calibration_pass(self) -> tuple[np.ndarray, np.ndarray]:
        """Errors (metres) and masses of the calibration images, from one forward pass each."""
        from percopt_cli.perception.confidence import mass

        preds, states, masses = [], [], []
        self.model.eval()
        with torch.inference_mode():
            for b in self.source.held_out("calibration"):
                out = self._forward(b.images)
                preds.append(out["pixel"].double().cpu().numpy())
                masses.append(mass(out).double().cpu().numpy())
                states.append(np.asarray(b.states, dtype=np.float64))
        self.model.train()
        pred = np.concatenate(preds)
        err = position_errors(self.source.camera.pixel_to_world(pred), np.concatenate(states))
        return err, np.concatenate(masses)

    def calibrated_threshold(self, err_px: np.ndarray, masses: np.ndarray) -> dict:
        """The model's ``confidence`` record: its views' cut and ``perception.reject_below: auto``'s threshold.

        On the calibration images (errors ``err_px``, masses ``masses``, in stream order): the
        :data:`~percopt_cli.perception.confidence.VIEW_SHARE` quantile of the masses is the cut
        below which the views run; the threshold is the larger of the confidence at
        :data:`~percopt_cli.perception.confidence.AUTO_REJECT_SHARE` and just above the most
        confident image whose error exceeds :data:`GUARD_PX` (so a model that is not yet good
        holds more instead of accepting confident gross errors). The accepted tail there too.
        """
        from percopt_cli.perception.confidence import AUTO_REJECT_SHARE, VIEW_SHARE, confidence, view_cut

        cut = view_cut(masses) if masses.size else None
        self.model.eval()
        with torch.inference_mode():
            conf = [confidence(self._forward(b.images), b.images, self._forward, self.arch, cut).cpu().numpy()
                    for b in self.source.held_out("calibration")] if masses.size else []
        self.model.train()
        conf = np.concatenate(conf) if conf else np.zeros(0)
        if not conf.size:
            return {"view_share": VIEW_SHARE, "view_below": cut, "reject_share": AUTO_REJECT_SHARE,
                    "reject_below": None, "images": 0, "on_calibration": {}}
        rec = threshold_record(err_px, conf)
        return {"view_share": VIEW_SHARE, "view_below": cut, "reject_share": AUTO_REJECT_SHARE,
                "reject_below": rec["reject_below"], "reject_below_by_share": rec["reject_below_by_share"],
                "guard_px": GUARD_PX, "reject_below_by_guard": rec["reject_below_by_guard"], "images": int(conf.size),
                "on_calibration": rec["on_calibration"]}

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

    def save_snapshot(self) -> None:
        """The weights at this step, as ``snapshots/step-<N>.pt`` (a state dict like ``model.pt``)."""
        d = self.workdir / SNAPSHOT_DIR
        d.mkdir(exist_ok=True)
        path = d / f"step-{self.step}.pt"
        state = {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
        with atomic_file(path) as tmp:
            torch.save(state, tmp)

    # ----------------------------------------------------------------- the loop

    def fit(self) -> TrainResult:
        """Steps until ``total_steps`` (or the cap); validate and checkpoint after each epoch."""
        t_start = time.perf_counter()
        if self.budget_s is not None:
            self._deadline = t_start + self.budget_s - self.reserve_s
        self.setup()
        self.model.train()
        with deferred_interrupts() as interrupted, Prefetcher(self.source) as feed:
            try:
                while not self.finished():
                    self._run_epoch(feed, interrupted)
            except KeyboardInterrupt:
                self.save_checkpoint()
                raise
        if self.batch > 0:  # stopped inside an epoch: validate where it stopped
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
            if self.step in self.snapshots:
                self.save_snapshot()
            if interrupted.is_set():
                raise KeyboardInterrupt
            self._report(lv, len(batch.images) / max(now - t0, 1e-9), last_val)
        if self.batch >= self.steps_per_epoch:
            self.history["val"].append(self.validate())
            self.epoch += 1
            self.batch = 0
            self.save_checkpoint()
            if interrupted.is_set():
                raise KeyboardInterrupt

    def _report(self, lv: float, img_s: float, last_val: dict) -> None:
        if self.progress is None:
            return
        info = {"step": self.step, "total_steps": self.total_steps, "elapsed": self.elapsed,
                "epoch": self.epoch, "loss": lv, "lr": self.last_lr, "img_s": img_s}
        if last_val:
            info.update(val_px=last_val["mean_px"], val_m=last_val["mean_m"])
        self.progress(**info)

    # ----------------------------------------------------------------- finish

    def finish(self) -> TrainResult:
        """Held-out metrics, ``eps_hat`` at ``train.delta`` and at every level, the confidence, the model directory."""
        cam, tc = self.source.camera, self.cfg.train
        if self.on_finish is not None:
            sizes = self.source.sizes()
            self.on_finish(int(sizes["test"] + 2 * sizes["calibration"]))
        err_t, _ = self.held_out_errors("test")
        err_c, masses = self.calibration_pass()
        mpp = cam.metres_per_pixel
        metrics = {"test": error_summary(err_t, mpp), "calibration": error_summary(err_c, mpp)}
        eps = _eps_record(err_c, tc.delta, mpp)
        eps["test_coverage"] = float(np.mean(err_t <= eps["eps_hat_m"])) if eps["eps_hat_m"] is not None else None
        levels = conformal_levels(err_c, sorted({*EPS_LEVELS, float(tc.delta)}, reverse=True), mpp)
        epochs_done = self.epoch + self.batch / self.steps_per_epoch
        stopped_by = "budget" if self.capped else ("epochs" if self.epochs is not None else "steps")
        meta = self._meta(metrics, eps, levels, epochs_done, stopped_by)
        meta["confidence"] = self.calibrated_threshold(err_c / mpp, masses)
        save_model_dir(self.workdir, self.model.cpu(), meta)
        return TrainResult(
            directory=self.workdir, architecture=self.arch, epochs=epochs_done, steps=self.step,
            stopped_by=stopped_by, metrics=metrics, eps_hat=eps, history=self.history, elapsed_s=self.elapsed,
            resumed=self.resumed, eps_levels=levels, steps_requested=self.total_steps,
            confidence=meta["confidence"],
        )

    def _effective_train(self) -> dict:
        """``train`` as this run used it: the stopping rule, cap and threads in effect (however they were
        given: config, command line or API), without ``snapshots`` (they do not change the model)."""
        tc = {k: v for k, v in config_to_dict(self.cfg.train).items() if k != "snapshots"}
        tc.update(steps=None if self.epochs is not None else self.total_steps, epochs=self.epochs,
                  budget=None if self.budget_s is None else f"{self.budget_s:g}s", threads=int(torch.get_num_threads()))
        return tc

    def _meta(self, metrics: dict, eps: dict, levels: dict, epochs_done: float, stopped_by: str) -> dict:
        """``model.json``: only what the config, the seed, the thread count and the library versions fix."""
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
                "model": config_to_dict(cfg.model), "train": self._effective_train(), "seed": int(cfg.seed),
                "mode": src.mode, "device": self.device, "mixed_precision": str(self.amp_dtype).replace("torch.", "")
                if self.amp_dtype is not None else None, "stopped_by": stopped_by,
                "steps_requested": self.total_steps, "epochs_requested": self.epochs, "budget_s": self.budget_s,
                "epochs": epochs_done, "steps": self.step, "batch_size": src.batch_size,
                "steps_per_epoch": self.steps_per_epoch, "augment": dict(AUGMENT) if tc.augment else None,
                "threads": int(torch.get_num_threads()), "torch_version": torch.__version__,
            },
            "split": described["split"],
            "calibration": described["calibration"],
            "metrics": metrics,
            "eps_hat": eps,
            "eps_hat_levels": levels,
        }


def threshold_record(err_px: np.ndarray, conf: np.ndarray) -> dict:
    """``perception.reject_below: auto``'s rule on calibration errors (px) and confidences.

    The larger of the confidence at rank ``floor(AUTO_REJECT_SHARE n)`` and the next float
    above the most confident image whose error exceeds :data:`GUARD_PX`; with the accepted
    tail there (``on_calibration``).
    """
    from percopt_cli.perception.confidence import AUTO_REJECT_SHARE
    from percopt_cli.perception.evalset import reject_summary, tradeoff

    err_px, conf = np.asarray(err_px, dtype=np.float64), np.asarray(conf, dtype=np.float64)
    by_share = tradeoff(err_px, conf, (AUTO_REJECT_SHARE,))[0]["threshold"]
    bad = conf[err_px > GUARD_PX]
    guard = float(np.nextafter(bad.max(), np.inf)) if bad.size else None
    found = [v for v in (by_share, guard) if v is not None]
    thr = max(found) if found else None
    row = reject_summary(err_px, conf, thr if thr is not None else -np.inf)
    return {"reject_below": thr, "reject_below_by_share": by_share, "reject_below_by_guard": guard,
            "on_calibration": {k: v for k, v in row.items() if k not in ("threshold", "target_share")}}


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


def train(cfg, dataset, workdir: Path, *, steps: int | None = None, epochs: int | None = None,
          budget_s: float | None = None, device: str = "cpu", progress: Callable[..., None] | None = None
          ) -> TrainResult:
    """Train ``p_hat`` for ``steps`` (or ``epochs``) and write the model directory contents into ``workdir``.

    The low-level entry (no estimate, no output directory handling): the whole job, as
    ``percopt train`` and ``percopt_cli.train`` run it, is
    :func:`percopt_cli.io.train_job.train_model`. Minimizes the head's loss
    (:data:`~percopt_cli.perception.losses.LOSSES`) plus, with ``model.heading``,
    ``|h_hat - (cos theta, sin theta)|^2``; AdamW (no decay on biases and norms), one-cycle
    cosine schedule (:mod:`percopt_cli.perception.batches`). ``dataset``: an opened dataset,
    or None for fresh images rendered from ``cfg``; neither ``steps`` nor ``epochs``: the
    config's. ``budget_s``: an optional cap (no time kept for the measurement).

    Raises
    ------
    KeyboardInterrupt
        On Ctrl-C / SIGTERM, after saving a checkpoint in ``workdir``.
    ConfigError, DataError, ArgumentError
        Bad split, dataset without cells for a cells head, a calibration set too small for
        ``train.delta``, a checkpoint from another run.
    """
    from percopt_cli.perception.train_plan import schedule_from

    sched = schedule_from(cfg.train, steps=steps, epochs=epochs, budget=budget_s)
    source = FreshSource(cfg) if dataset is None else DatasetSource(dataset, cfg)
    return Trainer(cfg, source, workdir, steps=sched.steps, epochs=sched.epochs, budget_s=sched.budget_s,
                   snapshots=cfg.train.snapshots, device=device, progress=progress).fit()
