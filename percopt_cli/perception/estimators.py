"""Estimators behind one protocol: ``estimate(observation) -> (N, 2)`` positions.

``needs_images`` says whether the observation is a batch of camera images
``(N, H, W, 3)`` uint8 or the true states ``(N, >=2)``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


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
