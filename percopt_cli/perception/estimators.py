"""Estimators behind one protocol: ``estimate(observation) -> (N, 2)`` positions.

``needs_images`` says whether the observation is a batch of camera images
``(N, H, W, 3)`` uint8 or the true states ``(N, >=2)``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from percopt_cli.core.errors import ConfigError


class Estimator(Protocol):
    """What the closed loop needs of a perception map."""

    needs_images: bool

    def estimate(self, observation: np.ndarray) -> np.ndarray:
        """Positions ``(N, 2)`` from images ``(N, H, W, 3)`` or states ``(N, n)``."""
        ...


class ExactEstimator:
    """Perfect state: ``x_hat = x[:, :2]`` (the paper's perfect-state baseline)."""

    needs_images = False

    def estimate(self, observation: np.ndarray) -> np.ndarray:
        return np.asarray(observation, dtype=np.float64)[:, :2].copy()


class NoisyEstimator:
    """``x_hat = x + e`` with a seeded error of size ``noise`` metres.

    ``kind='bounded'``: uniform on the disc of radius ``noise`` (so ``|e| <= noise``,
    the theorem's ``eps_bar``); ``'gaussian'``: isotropic normal with standard deviation
    ``noise`` per axis; ``'bias'``: a constant offset of length ``noise`` along
    ``direction`` (default +a).
    """

    needs_images = False

    def __init__(self, noise: float, kind: str = "bounded", rng: np.random.Generator | None = None,
                 direction: tuple[float, float] = (1.0, 0.0)) -> None:
        if noise < 0:
            raise ValueError(f"noise must be >= 0 (got {noise})")
        if kind not in ("bounded", "gaussian", "bias"):
            raise ValueError(f"unknown noise kind {kind!r}; expected bounded, gaussian or bias")
        self.noise = float(noise)
        self.kind = kind
        self.rng = rng if rng is not None else np.random.default_rng(0)
        d = np.asarray(direction, dtype=np.float64)
        self.direction = d / np.linalg.norm(d)

    def estimate(self, observation: np.ndarray) -> np.ndarray:
        x = np.asarray(observation, dtype=np.float64)[:, :2]
        n = x.shape[0]
        if self.kind == "bias":
            return x + self.noise * self.direction
        if self.kind == "gaussian":
            return x + self.noise * self.rng.standard_normal((n, 2))
        radius = self.noise * np.sqrt(self.rng.random(n))
        angle = self.rng.uniform(-np.pi, np.pi, n)
        return x + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def _first_difference(a, b, path: str = "") -> str | None:
    """The first YAML-style path where two JSON-like values differ, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            if k not in a or k not in b:
                return f"{path}.{k}" if path else str(k)
            d = _first_difference(a[k], b[k], f"{path}.{k}" if path else str(k))
            if d is not None:
                return d
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return f"{path} (length {len(a)} vs {len(b)})"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = _first_difference(x, y, f"{path}[{i}]")
            if d is not None:
                return d
        return None
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return None if abs(float(a) - float(b)) <= 1e-12 * max(1.0, abs(float(a))) else path
    return None if a == b else path


def _lookup(d, path: str):
    import re

    node = d
    for tok in re.findall(r"[^.\[\]]+|\[\d+\]", path.split(" ")[0]):
        if tok.startswith("["):
            node = node[int(tok[1:-1])]
        else:
            node = node.get(tok) if isinstance(node, dict) else None
    return node


UNDRAWN = ("start", "waypoints")
"""Scene fields that neither the images nor the training states depend on."""


def check_model_matches(meta: dict, cfg, where: str) -> None:
    """Raise ModelError when the config's camera or scene differs from the model's.

    ``where`` names the model.json for the message.
    """
    from percopt_cli.core.config import config_to_dict
    from percopt_cli.core.errors import ModelError

    problems = []
    want_cam = {"size": cfg.camera.size, "center": list(cfg.camera.center), "extent": cfg.camera.extent}
    have_cam = meta.get("camera") or {}
    for key in ("size", "center", "extent"):
        if _first_difference(have_cam.get(key), want_cam[key]) is not None:
            fix = f"retrain or pass --set camera.{key}={json_short(have_cam.get(key))}"
            problems.append(
                f"{where}: camera.{key} is {json_short(have_cam.get(key))} but the config asks for "
                f"{json_short(want_cam[key])}; {fix}"
            )
    scene = meta.get("scene")
    if scene is not None:
        # The route (start, waypoints) is not drawn and does not shape X_tr: a model serves any route.
        scene = {k: v for k, v in scene.items() if k not in UNDRAWN}
        want_scene = {k: v for k, v in config_to_dict(cfg.scene).items() if k not in UNDRAWN}
        d = _first_difference(scene, want_scene)
        if d is not None:
            problems.append(
                f"{where}: scene.{d} is {json_short(_lookup(scene, d))} in the model's training data but "
                f"{json_short(_lookup(want_scene, d))} in the config; retrain on data of this scene"
            )
    if problems:
        raise ModelError(*problems)


def json_short(v) -> str:
    import json

    text = json.dumps(v)
    return text if len(text) <= 60 else text[:57] + "..."


SMALL_BATCH = 16
"""Batches of at most this many images run on one torch thread (:meth:`NetworkEstimator.estimate`)."""


class NetworkEstimator:
    """The trained network ``p_hat``: camera images -> positions, metres, and a confidence.

    ``estimate(images (N, H, W, 3) uint8) -> (N, 2)`` float64 world coordinates, batched
    (``batch_size`` images per forward pass) under ``torch.inference_mode``;
    ``estimate_with_confidence(images) -> (positions (N, 2), confidence (N,))`` adds how far
    to trust each estimate, in [0, 1] (:mod:`percopt_cli.perception.confidence`: the
    heatmap's mass at the estimate and, where that mass is below the model's ``view_below``
    (the median of its calibration images' masses: about half of the images),
    the agreement with four other views of the image -- three translations and a mirror
    image --, so it costs a second forward pass on four times those images; the closed loop
    holds its step when it is below
    ``perception.reject_below``). Load with
    :meth:`load`; ``metrics`` and ``eps_hat`` are those stored in ``model.json``. Every
    forward pass goes through :meth:`forward`, which runs the inference backend
    (:mod:`percopt_cli.perception.backends`; ``backend`` names it, ``choice`` holds what
    ``auto`` measured).
    """

    needs_images = True

    def __init__(self, model, meta: dict, device: str = "cpu", batch_size: int = 1024,
                 reject_below: float = 0.0, backend=None, choice=None) -> None:
        from percopt_cli.perception.backends import build
        from percopt_cli.perception.confidence import VIEW_BELOW_MASS
        from percopt_cli.world.camera import Camera

        self.model = model
        self._backend = backend if backend is not None else build("eager", model, device)
        self.choice = choice  # backends.Choice when perception.backend was auto
        self.meta = meta
        self.device = device
        self.batch_size = int(batch_size)
        self.reject_below = float(reject_below)
        cam = meta["camera"]
        self.camera = dict(cam)
        self._camera = Camera(size=int(cam["size"]), center=tuple(cam["center"]), extent=float(cam["extent"]))
        self.metrics = dict(meta.get("metrics", {}))
        self.eps_hat = dict(meta.get("eps_hat", {}))
        # the mass below which the confidence consults the views: the model's own cut (written by
        # percopt train), or for a model trained before it was kept the rule it was calibrated under
        cut = _confidence_number(meta, "view_below")
        self.view_below = VIEW_BELOW_MASS if cut is None else cut

    @classmethod
    def load(cls, model_dir, cfg=None, device: str | None = None, batch_size: int | None = None,
             backend: str | None = None) -> NetworkEstimator:
        """Read a model directory (``percopt train``'s output).

        Parameters
        ----------
        model_dir : the directory with ``model.json`` and ``model.pt``.
        cfg : an ExperimentConfig; when given, its camera (size, center, extent) and
            scene must equal the model's, else ModelError names the differing field; its
            ``perception`` section gives the defaults of ``device``, ``batch_size`` and
            ``reject_below``.
        device : ``cpu``, ``cuda`` or ``auto`` (default ``perception.device``, else cpu).
        backend : the inference backend, one of :data:`~percopt_cli.perception.backends.CHOICES`
            (default ``perception.backend``, else ``auto``): ``auto`` is the first of onnx, jit,
            eager that runs here (:func:`~percopt_cli.perception.backends.auto_name`).

        Raises
        ------
        ModelError
            Incomplete directory, newer format, unsafe or mismatched weights, a camera or
            scene that differs from ``cfg``.
        ArgumentError
            ``perception.device: cuda`` on a machine without CUDA.
        ConfigError
            A backend that cannot run here (onnx without onnxruntime, bf16 without bf16
            instructions, int8 without calibration images).
        """
        from pathlib import Path

        from percopt_cli.perception.model import META_FILE, load_model_dir
        from percopt_cli.perception.train import resolve_device

        pc = getattr(cfg, "perception", None)
        where = "perception.device" if device is None else "device"
        dev = resolve_device(device or (pc.device if pc is not None else "cpu"), where)
        model, meta = load_model_dir(model_dir, device=dev)
        if cfg is not None:
            check_model_matches(meta, cfg, str(Path(model_dir) / META_FILE))
        bs = batch_size if batch_size is not None else (pc.batch_size if pc is not None else 1024)
        name = backend or (pc.backend if pc is not None else "auto")
        run, choice = _backend(model, meta, name, dev, Path(model_dir) / META_FILE)
        est = cls(model, meta, device=dev, batch_size=bs, backend=run, choice=choice)
        est.reject_below = resolve_reject_below(pc.reject_below, est) if pc is not None else 0.0
        return est

    @property
    def calibrated_reject_below(self) -> float | None:
        """The threshold ``percopt train`` measured for this model (``perception.reject_below: auto``), or None.

        Raises ModelError when ``model.json`` holds one that is not a number in [0, 1].
        """
        return _confidence_number(self.meta, "reject_below")

    @property
    def backend(self) -> str:
        """The inference backend's name (what ``auto`` chose)."""
        return self._backend.name

    def _check(self, observation: np.ndarray) -> np.ndarray:
        images = np.asarray(observation)
        s = self._camera.size
        if images.ndim != 4 or images.shape[1:] != (s, s, 3) or images.dtype != np.uint8:
            raise ValueError(
                f"expected uint8 images of shape (N, {s}, {s}, 3), got {images.dtype} {list(images.shape)}"
            )
        return images

    def forward(self, images: np.ndarray) -> dict:
        """The network's outputs for one batch of uint8 images (the one place inference runs)."""
        return self._backend(images)

    def _run(self, images: np.ndarray, with_confidence: bool) -> tuple[np.ndarray, np.ndarray | None]:
        import torch

        from percopt_cli.perception.confidence import confidence

        n = images.shape[0]
        pixels = np.empty((n, 2), dtype=np.float64)
        conf = np.empty(n, dtype=np.float64) if with_confidence else None
        # A few images are too little work to share between threads: one thread avoids the
        # synchronization, which on a busy machine costs 100x the computation
        # (docs/performance-train.md). It also makes the result independent of --threads.
        threads = torch.get_num_threads()
        single = self.device == "cpu" and n <= SMALL_BATCH and threads != 1
        if single:
            torch.set_num_threads(1)
        try:
            with torch.inference_mode():
                for i in range(0, n, self.batch_size):
                    chunk = images[i:i + self.batch_size]
                    out = self.forward(chunk)
                    k = out["pixel"].shape[0]
                    pixels[i:i + k] = out["pixel"].double().cpu().numpy()
                    if conf is not None:  # the mass, and the other views where it is doubtful (confidence.py)
                        conf[i:i + k] = confidence(out, chunk, self.forward, self.model.arch, self.view_below).cpu().numpy()
        finally:
            if single:
                torch.set_num_threads(threads)
        return pixels, conf

    def estimate(self, observation: np.ndarray) -> np.ndarray:
        """Positions ``(N, 2)`` metres from camera images ``(N, H, W, 3)`` uint8."""
        pixels, _ = self._run(self._check(observation), False)
        return self._camera.pixel_to_world(pixels)

    def estimate_with_confidence(self, observation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(N, 2)`` metres (as :meth:`estimate`) and a confidence ``(N,)`` in [0, 1]."""
        pixels, conf = self._run(self._check(observation), True)
        return self._camera.pixel_to_world(pixels), conf


def _confidence_number(meta: dict, key: str) -> float | None:
    """``model.json`` ``confidence.<key>``: None when absent; ModelError when not a number in [0, 1]."""
    import math

    from percopt_cli.core.errors import ModelError

    rec = meta.get("confidence")
    v = rec.get(key) if isinstance(rec, dict) else None
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0 <= v <= 1):
        raise ModelError(f"model.json: confidence.{key} is {v!r}, not a number in [0, 1]; train the model again")
    return float(v)


def resolve_reject_below(value, estimator) -> float:
    """``perception.reject_below`` for ``estimator``: the number given, or for ``auto`` the model's own threshold.

    ``auto`` for an estimator without a confidence is 0: it is never held anyway.

    Raises
    ------
    ConfigError
        ``auto`` for an estimator without a calibrated threshold (not a network model, or
        one trained before percopt kept it in ``model.json``).
    """
    if value != "auto":
        return float(value)
    if not hasattr(estimator, "estimate_with_confidence"):
        return 0.0  # no confidence, nothing to hold
    thr = getattr(estimator, "calibrated_reject_below", None)
    if thr is None:
        raise ConfigError("perception.reject_below: auto needs a network model whose model.json holds its "
                          "calibrated threshold (confidence.reject_below, written by percopt train); this estimator "
                          "has none: train the model again or give a number in [0, 1]")
    return float(thr)


INT8_CALIBRATION = 512
"""Fresh images the int8 backend's observers see (``SeedSequence(0, spawn_key=(8, 0|1))``)."""


def _backend(model, meta: dict, name: str, device: str, where):
    """``(backend, auto's Choice or None)`` for ``perception.backend: name``."""
    from percopt_cli.perception import backends

    if name == "auto":
        if device != "cpu":
            return backends.build("eager", model, device), None
        picked = backends.auto_name(device)
        choice = backends.Choice(picked, backends.build(picked, model, device))
        return choice.backend, choice
    calibration = None
    if name == "int8" and backends.unavailable(name, device) is None:
        calibration = _calibration_images(meta, where)
    return backends.build(name, model, device, calibration=calibration), None


def _calibration_images(meta: dict, where) -> np.ndarray:
    """Fresh images of the model's own data config for int8's observers (ModelError without one)."""
    from percopt_cli.perception.sources import Sampler, config_from_meta, stream

    sampler = Sampler(config_from_meta(meta, str(where)))
    return np.concatenate([b.images for b in stream(sampler, INT8_CALIBRATION, 0, 8)])


from percopt_cli.perception.centroid import CentroidEstimator  # noqa: E402,F401  (perception.kind: centroid)
