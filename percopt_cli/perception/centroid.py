"""The classical baseline: colour threshold and centroid, no training.

``x_hat = pixel_to_world(c)``, ``c = sum_p w_p p / sum_p w_p`` over the pixels ``p`` of
the image, with the weight ``w_p = rho_p`` where the normalised redness

    rho_p = (R_p - (G_p + B_p)/2 - base) / (R_v - (G_v + B_v)/2 - base)

clipped to ``[0, 1]`` is at least ``threshold`` and 0 elsewhere (``(R_v, G_v, B_v)`` is
the vehicle colour, ``base`` the redness of the paper's scene colours, -12). On the
``paper`` preset every scene colour has redness ``base`` and the vehicle is drawn with
tent-filtered coverage, so ``rho`` *is* the vehicle's coverage and the centroid is its
centre, to about 0.02 px. On ``realistic`` and ``hard`` images other red objects, shade,
white balance and occlusion pull it away; :mod:`percopt_cli.perception.compare` puts it
beside the network in every ``percopt evaluate``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CentroidEstimator"]

BASE_REDNESS = -12.0  # the paper palette's redness (render.py)


@dataclass
class CentroidEstimator:
    """Colour threshold + centroid behind the :class:`~percopt_cli.perception.estimators.Estimator` protocol.

    Parameters
    ----------
    camera : :class:`percopt_cli.world.scene.Camera` the images come from (pixels -> metres).
    vehicle_color : RGB of the vehicle (``render.vehicle_color``).
    threshold : minimum normalised redness a pixel needs to count (0.1 drops sensor noise
        of the paper's images; raise it against faint red, lower it against dark shade).
    base : redness of the scene's colours (render.py's palette: -12).
    batch_size : images processed per numpy pass (memory: about 12 bytes per pixel).

    Notes
    -----
    An image with no pixel over the threshold has no centroid; its estimate is the
    image centre and :meth:`estimate_pixels` reports it as not found. The estimator is
    stateless, so it works on one image and on ten thousand alike.
    """

    camera: object
    vehicle_color: tuple[int, int, int] = (220, 30, 30)
    threshold: float = 0.1
    base: float = BASE_REDNESS
    batch_size: int = 4096

    needs_images = True

    @classmethod
    def from_config(cls, cfg) -> CentroidEstimator:
        """The baseline for an experiment: its camera and vehicle colour, default threshold."""
        from percopt_cli.world.camera import Camera

        return cls(camera=Camera.from_config(cfg.camera), vehicle_color=tuple(cfg.render.vehicle_color),
                   batch_size=max(1, int(cfg.perception.batch_size)))

    def redness(self, images: np.ndarray) -> np.ndarray:
        """Normalised redness ``rho (N, H, W)`` float32 (1 on the vehicle colour, 0 on the scene's)."""
        img = np.asarray(images, dtype=np.float32)
        vc = np.asarray(self.vehicle_color, dtype=np.float32)
        scale = float(vc[0] - 0.5 * (vc[1] + vc[2]) - self.base)
        return (img[..., 0] - 0.5 * (img[..., 1] + img[..., 2]) - self.base) / scale

    def estimate_pixels(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centroids ``(N, 2)`` as pixel ``(u, v)`` and ``found (N,)`` (False: no red pixel; centre returned)."""
        x = np.asarray(images)
        if x.ndim != 4 or x.shape[-1] != 3 or x.dtype != np.uint8:
            raise ValueError(f"expected uint8 images of shape (N, H, W, 3), got {x.dtype} {list(x.shape)}")
        n, h, w, _ = x.shape
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
        out = np.empty((n, 2))
        found = np.empty(n, bool)
        for s in range(0, n, self.batch_size):
            rho = np.clip(self.redness(x[s:s + self.batch_size]), 0.0, 1.0)
            rho[rho < self.threshold] = 0.0
            m = rho.reshape(rho.shape[0], -1).astype(np.float64)
            total = m.sum(axis=1)
            ok = total > 0
            safe = np.where(ok, total, 1.0)
            out[s:s + m.shape[0], 0] = np.where(ok, m @ uu.ravel() / safe, (w - 1) / 2)
            out[s:s + m.shape[0], 1] = np.where(ok, m @ vv.ravel() / safe, (h - 1) / 2)
            found[s:s + m.shape[0]] = ok
        return out, found

    def estimate(self, observation: np.ndarray) -> np.ndarray:
        """Positions ``(N, 2)`` metres from camera images ``(N, H, W, 3)`` uint8."""
        pixels, _ = self.estimate_pixels(observation)
        return self.camera.pixel_to_world(pixels)
