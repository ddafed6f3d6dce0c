"""Where training images come from: a fixed dataset, or fresh images rendered as training goes.

Both sources answer the same questions, so :mod:`percopt_cli.perception.train` has one
loop:

- ``batch(epoch, b) -> Batch``: the ``b``-th training batch of epoch ``epoch``, a pure
  function of the seed and ``(epoch, b)`` (so a run is reproducible and resumable);
- ``held_out(name) -> iterator of Batch``: the ``val``, ``calibration`` and ``test`` sets,
  the same images every time;
- ``steps_per_epoch``, ``camera``, ``cells``, ``normalization_images()``, ``key()`` (what a
  checkpoint must agree with) and ``describe()`` (for ``model.json``).

:class:`DatasetSource` reads a dataset written by ``percopt gen-data`` (a seeded split,
each epoch a seeded permutation). :class:`FreshSource` renders every batch from the
config's scene, camera and render sections (``percopt train`` without ``--data``): the
states are drawn from ``X_tr`` as gen-data draws them and each step has its own seed
(``SeedSequence(seed, spawn_key=(KEY_FRESH, step))``), so no image is seen twice and no
dataset is written first. An *epoch* of fresh training is ``dataset.n`` images. A share
``train.fresh.hard_share`` of every fresh batch is rendered with the effects of
``train.fresh.hard_effects`` merged over the scene's (more bridges, canopies, deep shadows,
red cars beside the vehicle: where the network errs); the held-out sets always follow the
config's own distribution, so the calibration stays exchangeable with the images the
model will see.

:class:`Prefetcher` renders (or reads) the next batches in a background thread while torch
trains: the rendering kernels are numba ``nogil`` functions and torch releases the GIL in
its operators, so the two overlap on two cores.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from percopt_cli.core.config import config_hash, config_to_dict
from percopt_cli.core.errors import ConfigError, DataError

__all__ = [
    "Batch", "DatasetSource", "FreshSource", "Sampler", "Prefetcher", "make_split", "Split", "stream",
    "config_from_meta", "data_config", "VAL_CAP", "HELD_CHUNK", "KEY_EVAL",
]

VAL_CAP = 4096  # validation images (per-epoch validation; the final metrics use the test split)
HELD_CHUNK = 1024  # held-out images are produced and predicted this many at a time

# Spawn-key roots of the fresh source's streams (train.py uses 1-4 for its own).
KEY_FRESH, KEY_HELD, KEY_EVAL = 5, 6, 7
HELD_SETS = {"val": 0, "calibration": 1, "test": 2}


class Batch(NamedTuple):
    """Images ``(n, H, W, 3)`` uint8, states ``(n, 3)`` float64 (a, b, theta), road-cell labels ``(n,)`` int64."""

    images: np.ndarray
    states: np.ndarray
    labels: np.ndarray


def _rng(root: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(entropy=int(root), spawn_key=tuple(int(k) for k in key)))


# --------------------------------------------------------------------------- fixed dataset


class Split(NamedTuple):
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


class DatasetSource:
    """Training batches from a dataset of ``percopt gen-data`` (memory-mapped shards).

    The split is :func:`make_split` of the config's seed; epoch ``e`` visits the training
    indices in the permutation of ``SeedSequence(seed, spawn_key=(2, e))`` and drops the
    last partial batch (stable batch-norm statistics).
    """

    mode = "dataset"

    def __init__(self, dataset, cfg) -> None:
        tc = cfg.train
        self.dataset = dataset
        self.camera = dataset.camera
        self.cells = dataset.cells
        if tuple(dataset.image_shape) != (self.camera.size, self.camera.size, 3):
            raise DataError(f"{dataset.path}: images are {list(dataset.image_shape)}, the camera says "
                            f"{self.camera.size}x{self.camera.size}x3")
        self.split = make_split(dataset.n, tc.split, tc.max_test, cfg.seed)
        self.root = int(cfg.seed)
        self.batch_size = min(tc.batch_size, self.split.train.size)
        self.steps_per_epoch = max(1, self.split.train.size // self.batch_size)
        self._perm: tuple[int, np.ndarray] | None = None

    def sizes(self) -> dict[str, int]:
        return {k: int(getattr(self.split, k).size) for k in ("train", "val", "calibration", "test")}

    def batch(self, epoch: int, b: int) -> Batch:
        if self._perm is None or self._perm[0] != epoch:
            self._perm = (epoch, _rng(self.root, 2, epoch).permutation(self.split.train))
        idx = np.sort(self._perm[1][b * self.batch_size:(b + 1) * self.batch_size])
        images, states, labels = self.dataset.read(idx)
        return Batch(images, np.asarray(states, dtype=np.float64), np.asarray(labels, dtype=np.int64))

    def held_indices(self, name: str) -> np.ndarray:
        idx = getattr(self.split, name)
        if name == "val":
            idx = np.unique(idx[np.linspace(0, idx.size - 1, min(VAL_CAP, idx.size)).astype(np.int64)])
        return idx

    def held_out(self, name: str) -> Iterator[Batch]:
        idx = self.held_indices(name)
        for i in range(0, idx.size, HELD_CHUNK):
            images, states, labels = self.dataset.read(idx[i:i + HELD_CHUNK])
            yield Batch(images, np.asarray(states, dtype=np.float64), np.asarray(labels, dtype=np.int64))

    def normalization_images(self) -> np.ndarray:
        """Up to 1024 training images, evenly spread over the training indices."""
        tr = self.split.train
        sample = tr[np.linspace(0, len(tr) - 1, min(1024, len(tr))).astype(np.int64)]
        return self.dataset.read(np.unique(sample))[0]

    def key(self) -> dict:
        return {"dataset": self.dataset.manifest_hash}

    def describe(self) -> dict:
        """``model.json``'s ``dataset``, ``split`` and ``scene``/data-config records."""
        ds = self.dataset
        mcfg = ds.manifest.config if isinstance(getattr(ds.manifest, "config", None), dict) else {}
        return {
            "dataset": {"manifest_hash": ds.manifest_hash, "n": int(ds.n), "name": ds.path.name},
            "split": self.split.to_dict(),
            "scene": mcfg.get("scene"),
            "data_config": {k: mcfg.get(k) for k in ("scene", "camera", "render")} | {
                "dataset": {k: (mcfg.get("dataset") or {}).get(k) for k in ("r_tr", "cells")}},
            "calibration": {"source": "dataset split", "n": int(self.split.calibration.size),
                            "seed": self.split.seed},
        }


# --------------------------------------------------------------------------- fresh images


def data_config(cfg) -> dict:
    """The sections that shape the images and labels (what ``evaluate`` re-renders from)."""
    d = config_to_dict(cfg)
    return {"scene": d["scene"], "camera": d["camera"], "render": d["render"],
            "dataset": {"r_tr": d["dataset"]["r_tr"], "cells": d["dataset"]["cells"]}}


def hard_effects(cfg, extra: dict) -> dict:
    """``render.effects`` of the hard-case renderer: ``extra`` merged over the scene's effects.

    Only effects the scene has on are changed (the hard mix emphasises the scene's own
    difficulties, it never adds one); parameters merge over the scene's resolved ones.

    Raises
    ------
    ConfigError
        An unknown effect or parameter, or a value out of range, named as
        ``train.fresh.hard_effects.NAME.KEY``.
    """
    from percopt_cli.imaging.effects import resolve

    try:
        resolve("paper", extra)  # the names, types and ranges
    except ConfigError as exc:
        raise ConfigError(*[p.replace("render.effects.", "train.fresh.hard_effects.", 1)
                            for p in exc.problems]) from None
    on = resolve(cfg.render.difficulty, cfg.render.effects).params
    merged = copy.deepcopy(dict(cfg.render.effects or {}))
    for name, params in extra.items():
        if name in on:
            merged[name] = {**on[name], **params} if isinstance(params, dict) else params
    return merged


class Sampler:
    """States on ``X_tr`` and their images, as gen-data draws them (one renderer, one cell table)."""

    def __init__(self, cfg, effects: dict | None = None) -> None:
        from percopt_cli.imaging.render import Renderer
        from percopt_cli.world.cells import road_cells
        from percopt_cli.world.sampling import acceptance, sampling_box

        if effects:
            merged = hard_effects(cfg, effects)
            cfg = cfg.model_copy(deep=True)
            cfg.render.effects = merged
        self.renderer = Renderer.from_config(cfg)
        self.scene, self.camera = self.renderer.scene, self.renderer.camera
        self.cells = road_cells(self.scene, self.camera, cfg.dataset.cells)
        self.r_tr = float(cfg.dataset.r_tr)
        self.box = sampling_box(self.scene, self.camera, self.renderer.vehicle_margin())
        if not (self.box[0] < self.box[1] and self.box[2] < self.box[3]):
            raise ConfigError("camera: no part of the workspace shows the whole vehicle; check camera.center/extent")
        self.acceptance = acceptance(self.scene, self.box, self.r_tr)
        if self.acceptance <= 0:
            raise ConfigError(f"dataset.r_tr: no position within {self.r_tr} m of the road lies inside the camera view")

    def states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        from percopt_cli.world.sampling import sample_states

        # float32 like a dataset's stored states: the label is what a dataset would hold
        return sample_states(self.scene, self.box, self.r_tr, n, rng, self.acceptance).astype(np.float32)

    def draw(self, states: np.ndarray, rng: np.random.Generator, out: np.ndarray | None = None) -> Batch:
        st = np.asarray(states, dtype=np.float64)
        images = self.renderer.render(st, rng, out=out)
        return Batch(images, st, self.cells.label(st[:, :2]).astype(np.int64))


class FreshSource:
    """Training batches rendered from the config as training goes (``percopt train`` without ``--data``).

    Step ``s`` draws its states and its images from ``SeedSequence(seed, spawn_key=(5, s))``;
    its first ``round(hard_share * batch)`` images use the hard-case renderer. The held-out
    sets (``val`` ``min(4096, train.max_test)``, ``calibration`` ``train.calibration``,
    ``test`` ``train.max_test`` images) are rendered chunk by chunk from ``spawn_key=(6, set, chunk)`` with the
    config's own effects.
    """

    mode = "fresh"

    def __init__(self, cfg) -> None:
        tc = cfg.train
        fc = tc.fresh
        self.cfg = cfg
        self.root = int(cfg.seed)
        self.sampler = Sampler(cfg)
        self.camera, self.cells = self.sampler.camera, self.sampler.cells
        self.batch_size = int(tc.batch_size)
        self.steps_per_epoch = max(1, int(cfg.dataset.n) // self.batch_size)
        hard_effects(cfg, fc.hard_effects)  # a bad entry is an error even when the share is 0
        self.n_hard = int(round(fc.hard_share * self.batch_size)) if fc.hard_effects else 0
        self.hard = Sampler(cfg, fc.hard_effects) if self.n_hard else None
        self._sizes = {"val": min(VAL_CAP, int(tc.max_test)), "calibration": int(tc.calibration),
                       "test": int(tc.max_test)}

    def sizes(self) -> dict[str, int]:
        return {"train": self.steps_per_epoch * self.batch_size, **self._sizes}

    def batch(self, epoch: int, b: int) -> Batch:
        step = epoch * self.steps_per_epoch + b
        pos_rng, img_rng = _rng(self.root, KEY_FRESH, step, 0), _rng(self.root, KEY_FRESH, step, 1)
        states = self.sampler.states(self.batch_size, pos_rng)
        if not self.n_hard:
            return self.sampler.draw(states, img_rng)
        k = self.n_hard
        out = np.empty((self.batch_size,) + self.sampler.renderer.image_shape, np.uint8)
        hard = self.hard.draw(states[:k], img_rng, out=out[:k])
        easy = self.sampler.draw(states[k:], img_rng, out=out[k:])
        return Batch(out, np.concatenate([hard.states, easy.states]), np.concatenate([hard.labels, easy.labels]))

    def held_out(self, name: str) -> Iterator[Batch]:
        return stream(self.sampler, self._sizes[name], self.root, KEY_HELD, HELD_SETS[name])

    def normalization_images(self) -> np.ndarray:
        """1024 images of the config's distribution (the first validation chunk)."""
        return next(self.held_out("val")).images

    def key(self) -> dict:
        return {"fresh": config_hash(data_config(self.cfg)), "fresh_train": config_to_dict(self.cfg.train.fresh),
                "n": int(self.cfg.dataset.n)}

    def describe(self) -> dict:
        dc = data_config(self.cfg)
        return {
            "dataset": {"fresh": True, "n_per_epoch": self.steps_per_epoch * self.batch_size,
                        "config_hash": config_hash(dc)},
            "split": {"seed": self.root, "sizes": self.sizes(),
                      "spawn_keys": {"train": [KEY_FRESH, "step"], **{k: [KEY_HELD, v, "chunk"]
                                                                        for k, v in HELD_SETS.items()}}},
            "scene": dc["scene"],
            "data_config": dc,
            "calibration": {"source": "fresh", "n": self._sizes["calibration"], "seed": self.root,
                            "spawn_key": [KEY_HELD, HELD_SETS["calibration"]]},
        }


def stream(sampler: Sampler, n: int, root: int, *key: int) -> Iterator[Batch]:
    """``n`` images in chunks of :data:`HELD_CHUNK`, chunk ``c`` from ``SeedSequence(root, (*key, c, 0|1))``.

    The held-out sets of :class:`FreshSource` (``key = (6, set)``) and the fresh images of
    ``percopt evaluate`` (``key = (7,)`` and its ``--seed`` as root) are such streams.
    """
    for c, i in enumerate(range(0, int(n), HELD_CHUNK)):
        m = min(HELD_CHUNK, int(n) - i)
        states = sampler.states(m, _rng(root, *key, c, 0))
        yield sampler.draw(states, _rng(root, *key, c, 1))


def config_from_meta(meta: dict, where: str = "model.json", seed: int | None = None):
    """An ExperimentConfig holding a model's ``data_config`` (scene, camera, render, dataset r_tr / cells).

    Raises
    ------
    ModelError
        When the model directory predates ``data_config`` or holds an invalid one.
    """
    from percopt_cli.core.config import ExperimentConfig
    from percopt_cli.core.errors import ModelError

    dc = meta.get("data_config")
    if not isinstance(dc, dict) or not all(isinstance(dc.get(k), dict) for k in ("scene", "camera", "render")):
        raise ModelError(f"{where}: no data_config (a model from before fresh-image evaluation); retrain it, or "
                         "evaluate on a dataset with --data and --fresh 0")
    training = meta.get("training") or {}
    body = {k: dc[k] for k in ("scene", "camera", "render")}
    body["dataset"] = {k: v for k, v in (dc.get("dataset") or {}).items() if v is not None}
    for sec in ("train", "model"):
        if isinstance(training.get(sec), dict):
            body[sec] = training[sec]
    body["seed"] = int(training.get("seed", 0) if seed is None else seed)
    try:
        return ExperimentConfig.model_validate(body)
    except Exception as exc:  # noqa: BLE001 - pydantic's ValidationError and anything a hand edit caused
        first = str(exc).strip().splitlines()[0][:160]
        raise ModelError(f"{where}: data_config is not a valid experiment ({first}); retrain the model") from None


# --------------------------------------------------------------------------- prefetching


class Prefetcher:
    """``source.batch(epoch, b)`` for the next positions, computed ``depth`` steps ahead in one thread.

    ``get(epoch, b)`` returns that batch (computing it now if it was not queued) and queues
    the ones after it; positions wrap at ``steps_per_epoch``. The results are the
    source's, in any order of calls, so prefetching never changes a run.
    """

    def __init__(self, source, depth: int = 2) -> None:
        self.source = source
        self.depth = int(depth)
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="percopt-batches") if self.depth > 0 else None
        self.queued: dict[tuple[int, int], Future] = {}

    def _next(self, epoch: int, b: int) -> tuple[int, int]:
        b += 1
        return (epoch + 1, 0) if b >= self.source.steps_per_epoch else (epoch, b)

    def get(self, epoch: int, b: int) -> Batch:
        fut = self.queued.pop((epoch, b), None)
        for stale in list(self.queued):  # a jump (resume, a new epoch order): drop what was queued
            if stale < (epoch, b):
                self.queued.pop(stale).cancel()
        if self.pool is not None:
            pos = (epoch, b)
            for _ in range(self.depth):
                pos = self._next(*pos)
                if pos not in self.queued:
                    self.queued[pos] = self.pool.submit(self.source.batch, *pos)
        return fut.result() if fut is not None else self.source.batch(epoch, b)

    def close(self) -> None:
        for fut in self.queued.values():
            fut.cancel()
        self.queued.clear()
        if self.pool is not None:
            self.pool.shutdown(wait=True)

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
