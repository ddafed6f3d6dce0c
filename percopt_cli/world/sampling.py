"""The training set's states X_tr = X_eq + B[r_tr] (Sec. 5): positions near the road, headings uniform."""

from __future__ import annotations

import math

import numpy as np

from percopt_cli.core.errors import ConfigError
from percopt_cli.world.camera import Camera
from percopt_cli.world.scene import Scene, wrap_angle

__all__ = ["sampling_box", "acceptance", "sample_states"]


def sampling_box(scene: Scene, camera: Camera, margin: float) -> tuple[float, float, float, float]:
    """``(a_min, a_max, b_min, b_max)``: the workspace inside the camera view shrunk by ``margin``.

    ``margin`` is the vehicle's reach (half-diagonal plus the one-pixel filter), so every
    sampled vehicle lies wholly in the image.
    """
    a0, a1, b0, b1 = camera.bounds
    ws = scene.config.workspace
    return (max(a0 + margin, ws.a[0]), min(a1 - margin, ws.a[1]), max(b0 + margin, ws.b[0]), min(b1 - margin, ws.b[1]))


def acceptance(scene: Scene, box: tuple[float, float, float, float], r_tr: float) -> float:
    g = 256
    a = np.linspace(box[0], box[1], g)
    b = np.linspace(box[2], box[3], g)
    pts = np.stack(np.meshgrid(a, b), axis=-1).reshape(-1, 2)
    return float(np.mean(scene.road_distance(pts) <= r_tr))


def sample_states(
    scene: Scene, box: tuple[float, float, float, float], r_tr: float, n: int, rng: np.random.Generator,
    accept: float = 0.5,
) -> np.ndarray:
    """``(n, 3)`` states uniform on ``X_tr = {p in box : road_distance(p) <= r_tr}``, headings uniform.

    Rejection sampling: candidates uniform in ``box``, kept when within ``r_tr`` of the
    drivable region; ``theta`` uniform in (-pi, pi].  Deterministic given ``rng``.
    """
    lo = np.array([box[0], box[2]])
    hi = np.array([box[1], box[3]])
    got: list[np.ndarray] = []
    have = 0
    for _ in range(10_000):
        if have >= n:
            break
        m = max(64, int(math.ceil(1.25 * (n - have) / max(accept, 1e-3))))
        cand = lo + (hi - lo) * rng.random((m, 2))
        keep = cand[scene.road_distance(cand) <= r_tr]
        got.append(keep)
        have += keep.shape[0]
    else:  # pragma: no cover - guarded by the acceptance check
        raise ConfigError("dataset.r_tr: the training region X_tr is (almost) empty inside the camera view")
    pos = np.concatenate(got)[:n] if got else np.zeros((0, 2))
    theta = wrap_angle(rng.uniform(-math.pi, math.pi, n))
    return np.column_stack([pos, theta])
