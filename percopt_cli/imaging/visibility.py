"""Can the vehicle be seen? Its signal: what it changes in the final image.

An image and its twin drawn without the vehicle (the same states and the same random
draws, ``Renderer.render(..., omit={renderer.vehicle_stage})``) differ only by what the vehicle
leaves after every later effect -- occluders, shadows, white balance, noise, JPEG. The
*vehicle signal* of an image is the size of that difference near the vehicle: the
Euclidean norm, in grey levels, over the three channels of every pixel within
``vehicle_reach + max_px / 2 + 1`` px of the true position (the support of the smeared
vehicle and a pixel for the filters). Noise and clutter are the same in both, so they
cancel; what is left is the vehicle as the camera delivers it.

It is the renderer's solvability check (issue 13): the share of images whose signal is
too low to show a vehicle, per preset, is in docs/perception-difficulty.md.
"""

from __future__ import annotations

import numpy as np

__all__ = ["vehicle_signal", "signal_radius_px"]


def signal_radius_px(renderer) -> float:
    """Radius, px, of the disc around the true position over which the signal is summed."""
    mb = (renderer.effect_params.get("motion_blur") or {}).get("max_px", 0.0)
    return float(renderer.vehicle_reach + 0.5 * float(mb) + 1.0)


def vehicle_signal(renderer, states: np.ndarray, seed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vehicle signal of each image of ``states`` drawn with ``default_rng(seed)``.

    Parameters
    ----------
    renderer : a :class:`percopt_cli.imaging.render.Renderer`.
    states : (N, 3) ``(a, b, theta)``.
    seed : seed of the randomization, an int or a ``SeedSequence`` (both renders use the same draws).

    Returns
    -------
    signal : (N,) float64, grey levels.
    images : (N, H, W, 3) uint8, the images as rendered.
    twin : (N, H, W, 3) uint8, the same images drawn without the vehicle.
    """
    st = np.asarray(states, dtype=np.float64)
    images = renderer.render(st, np.random.default_rng(seed))
    twin = renderer.render(st, np.random.default_rng(seed), omit=frozenset({renderer.vehicle_stage}))
    size = images.shape[1]
    px = renderer.camera.world_to_pixel(st[:, :2])
    grid = np.arange(size, dtype=np.float64)
    du = grid[None, None, :] - px[:, 0, None, None]
    dv = grid[None, :, None] - px[:, 1, None, None]
    near = du * du + dv * dv <= signal_radius_px(renderer) ** 2  # (N, H, W)
    diff = images.astype(np.int32) - twin
    return np.sqrt(np.einsum("nhwc,nhw->n", diff * diff, near.astype(np.int32)).astype(np.float64)), images, twin
