"""``l_F``, ``l_self`` and ``jump`` against finite differences of the free space percopt builds (world/scene.py).

For one obstacle at a time (a disc, a keep-out triangle, the enclosure), with
``g(r; p) = lambda a(p) / (b(p) - a(p)^T r)`` the barrier gradient of the half-plane built at ``p``:

* the partial derivative in the build point on the diagonal, ``|d g(r; p) / dp|`` at ``r = p``, is at
  most ``lambda / ((margin + rho0 + s) s)`` (``s`` the point's slack; ``rho0`` a disc's radius, 0 for a
  polygon) -- the per-obstacle term of ``l_F`` -- and is attained (tangential direction);
* the total derivative of ``G(p) = g(p; p)`` is at most ``lambda / s^2`` -- ``l_self``'s term -- and is
  attained (normal direction);
* the enclosure's ``g`` is constant in ``p`` inside a cell of its medial axis and jumps across it,
  by at most ``lambda (1 / s(x_hat) + 1 / s(r))``.

The derivatives are central differences (step 1e-6 m) over random points with slack in
``[delta, 0.6]`` and random directions plus the two principal ones.
"""

from __future__ import annotations

import numpy as np
import pytest

from percopt_cli.control.bounds import freespace_constants
from percopt_cli.core.config import load_config
from percopt_cli.world.scene import Scene

LAM, MARGIN, DELTA, H = 0.01, 0.07, 0.05, 1e-6
OBSTACLES = {
    "disc": {"name": "d", "kind": "disc", "center": [0.1, -0.1], "radius": 0.25},
    "polygon": {"name": "p", "kind": "polygon", "vertices": [[-0.2, -0.3], [0.3, -0.2], [0.0, 0.25]]},
    "enclosure": {"name": "w", "kind": "enclosure", "vertices": [[-1, -1], [1, -1], [1, 1], [-1, 1]]},
}


def scene(kind: str) -> Scene:
    sets = [f"scene.obstacles={[OBSTACLES[kind]]}", "scene.start=[0.85, 0.85, 0.0]", "scene.waypoints=[[0.85, 0.8]]"]
    return Scene.from_config(load_config(None, sets).scene)


def g(sc: Scene, r: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``lambda a(p) / s(r; p)`` for points ``r, p (N, 2)``."""
    a, b = sc.obstacle_geometry(p, 0.0).halfplanes(MARGIN)
    s = b - np.einsum("nmj,nj->nm", a, r)
    return LAM * a[:, 0] / s[:, :1]


def slack(sc: Scene, p: np.ndarray) -> np.ndarray:
    return sc.obstacle_clearance(p, 0.0)[:, 0] - MARGIN


def points(sc: Scene, n: int, rng: np.random.Generator) -> np.ndarray:
    cand = rng.uniform(-0.95, 0.95, (20 * n, 2))
    s = slack(sc, cand)
    return cand[(s >= DELTA) & (s <= 0.6)][:n]


def directions(sc: Scene, p: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """Random unit directions, and the normal and tangential ones of each point's half-plane."""
    a = sc.obstacle_geometry(p, 0.0).a[:, 0]
    rnd = rng.standard_normal(p.shape)
    return [rnd / np.linalg.norm(rnd, axis=1, keepdims=True), a, np.stack([-a[:, 1], a[:, 0]], axis=1)]


@pytest.mark.parametrize("kind", ["disc", "polygon"])
def test_partial_in_the_build_point_matches_l_F(kind):
    sc = scene(kind)
    rng = np.random.default_rng(1)
    p = points(sc, 400, rng)
    s = slack(sc, p)
    rho0 = OBSTACLES[kind].get("radius", 0.0)
    local = LAM / ((MARGIN + rho0 + s) * s)
    ratio = []
    for v in directions(sc, p, rng):
        fd = (g(sc, p, p + H * v) - g(sc, p, p - H * v)) / (2 * H)
        ratio.append(np.linalg.norm(fd, axis=1) / local)
    ratio = np.max(ratio, axis=0)
    assert np.all(ratio <= 1 + 1e-4)
    # Attained where the nearest boundary point turns with p (all of a disc; a polygon's vertices).
    assert np.max(ratio) >= 0.999
    fs = freespace_constants(sc, MARGIN, LAM, DELTA)
    assert fs.l_F == pytest.approx(LAM / ((MARGIN + rho0 + DELTA) * DELTA))
    assert np.max(local) <= fs.l_F * (1 + 1e-12)


@pytest.mark.parametrize("kind", ["disc", "polygon", "enclosure"])
def test_total_derivative_matches_l_self(kind):
    sc = scene(kind)
    rng = np.random.default_rng(2)
    p = points(sc, 400, rng)
    s = slack(sc, p)
    a = sc.obstacle_geometry(p, 0.0).a[:, 0]
    n2 = sc.obstacle_geometry(p + H * a, 0.0).a[:, 0]
    same_cell = np.linalg.norm(n2 - a, axis=1) < 1e-9  # the enclosure: stay inside one cell
    ratio = []
    for v in directions(sc, p, rng):
        fd = (g(sc, p + H * v, p + H * v) - g(sc, p - H * v, p - H * v)) / (2 * H)
        ratio.append(np.linalg.norm(fd, axis=1) * s ** 2 / LAM)
    ratio = np.max(ratio, axis=0)
    if kind == "enclosure":
        ratio = ratio[same_cell & (np.max(ratio) < 1e3)]
    assert np.all(ratio <= 1 + 1e-4)
    assert np.max(ratio) >= 0.999  # the normal direction: d/dr of lambda / s
    fs = freespace_constants(sc, MARGIN, LAM, DELTA)
    assert fs.l_self == pytest.approx(1 + LAM / DELTA ** 2)


def test_enclosure_jumps_across_its_medial_axis_within_the_bound():
    sc = scene("enclosure")
    rng = np.random.default_rng(3)
    # Points near the diagonal b = a (the medial axis in the first quadrant), pairs straddling it.
    t = rng.uniform(-0.8, 0.8, 300)
    off = rng.uniform(1e-4, 0.05, 300)
    r = np.stack([t + off, t - off], axis=1)
    x_hat = np.stack([t - off, t + off], axis=1)
    keep = (slack(sc, r) >= DELTA) & (slack(sc, x_hat) >= DELTA)
    r, x_hat = r[keep], x_hat[keep]
    gap = np.linalg.norm(g(sc, x_hat, x_hat) - g(sc, r, r), axis=1)
    bound = LAM * (1 / slack(sc, x_hat) + 1 / slack(sc, r))
    assert np.all(gap <= bound * (1 + 1e-9))
    # Not Lipschitz: the gap stays of the size of the jump however close the two points are.
    close = np.linalg.norm(x_hat - r, axis=1) < 1e-3
    lip = LAM / np.minimum(slack(sc, r), slack(sc, x_hat)) ** 2  # the cell's own Lipschitz constant
    assert close.sum() >= 3
    assert np.all(gap[close] / np.linalg.norm(x_hat - r, axis=1)[close] > 10 * lip[close])
    # Inside one cell the half-plane does not move with the point it is built at.
    p = np.array([[0.5, 0.1], [-0.2, -0.6]])
    assert np.allclose(g(sc, p, p + 1e-3), g(sc, p, p), rtol=1e-12, atol=1e-15)
    fs = freespace_constants(sc, MARGIN, LAM, DELTA)
    assert fs.jump == pytest.approx(2 * LAM / DELTA) and fs.l_F == 0.0
