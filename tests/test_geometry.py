"""core/geometry.py, the one obstacle geometry, against references that share no code with it.

References: analytic distances (a disc, an axis-aligned square), and for random convex
polygons a brute force: the boundary sampled densely (distance to the nearest sample),
inside-ness from scipy's Delaunay triangulation. The config's validators and the
simulator's Scene give the same clearances, since both call this module.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay

from percopt_cli.core.config import DiscObstacle, EnclosureObstacle, PolygonObstacle, load_config
from percopt_cli.core.errors import ConfigError
from percopt_cli.core.geometry import is_convex, obstacle_clearance, obstacle_geometry, polygon_area
from percopt_cli.world.scene import Scene


def _square_distance(p: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Distance of points to the boundary of [-half, half]^2 and whether they lie inside."""
    d = np.abs(p) - half
    outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
    inside = np.minimum(np.max(d, axis=1), 0.0)
    return np.where(outside > 0, outside, -inside), np.all(np.abs(p) <= half, axis=1)


def test_a_disc_analytic():
    disc = DiscObstacle(center=(0.3, -0.2), radius=0.25)
    pts = np.array([[0.3, -0.2], [0.3, 0.05], [0.3 + 0.1, -0.2], [1.3, -0.2], [0.3, -0.2 - 3.0]])
    want = np.hypot(pts[:, 0] - 0.3, pts[:, 1] + 0.2) - 0.25
    np.testing.assert_allclose(obstacle_clearance([disc], pts)[:, 0], want, atol=1e-15)


@pytest.mark.parametrize("ccw", [True, False])
def test_a_square_analytic_both_orientations(ccw):
    v = [(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)]
    if not ccw:
        v = v[::-1]
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(-2, 2, (400, 2)), [[0.0, 0.0], [0.5, 0.0], [2.0, 2.0], [0.5, 0.5]]])
    dist, inside = _square_distance(pts, 0.5)
    keep_out = obstacle_clearance([PolygonObstacle(vertices=v)], pts)[:, 0]
    keep_in = obstacle_clearance([EnclosureObstacle(vertices=v)], pts)[:, 0]
    np.testing.assert_allclose(np.abs(keep_out), dist, atol=1e-12)
    np.testing.assert_allclose(keep_in, -keep_out, atol=0)
    strictly = dist > 1e-12
    assert np.array_equal(keep_out[strictly] < 0, inside[strictly])


def _random_convex(rng: np.random.Generator) -> np.ndarray:
    k = int(rng.integers(3, 9))
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    return rng.uniform(-0.5, 0.5, 2) + rng.uniform(0.2, 1.0) * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def _sampled_boundary(v: np.ndarray, per_edge: int = 2000) -> np.ndarray:
    s = np.linspace(0.0, 1.0, per_edge, endpoint=False)[:, None]
    return np.concatenate([a + s * (b - a) for a, b in zip(v, np.roll(v, -1, axis=0))])


def test_random_convex_polygons_against_a_sampled_boundary_and_delaunay():
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(16):
        v = _random_convex(rng)
        if polygon_area(v.tolist()) == 0.0 or not is_convex(v.tolist()):
            continue
        if rng.random() < 0.5:
            v = v[::-1]
        pts = rng.uniform(-2, 2, (60, 2))
        boundary = _sampled_boundary(v)
        brute = np.min(np.linalg.norm(pts[:, None] - boundary[None], axis=-1), axis=1)
        inside = Delaunay(v).find_simplex(pts) >= 0
        got = obstacle_clearance([PolygonObstacle(vertices=[tuple(p) for p in v])], pts)[:, 0]
        # the sampled boundary over-estimates by at most half the sample spacing
        spacing = np.max(np.linalg.norm(v - np.roll(v, -1, axis=0), axis=1)) / 2000
        assert np.all(np.abs(got) <= brute + 1e-12) and np.all(brute - np.abs(got) <= spacing / 2 + 1e-12)
        clear = brute > spacing
        assert np.array_equal((got < 0)[clear], inside[clear])
        checked += 1
    assert checked >= 12


def test_the_half_plane_is_tangent_and_the_clearance_is_its_offset():
    obstacles = [DiscObstacle(center=(0.0, 0.0), radius=0.3),
                 PolygonObstacle(vertices=[(0.5, 0.5), (0.9, 0.5), (0.7, 0.9)]),
                 EnclosureObstacle(vertices=[(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)])]
    pts = np.random.default_rng(3).uniform(-0.95, 0.95, (200, 2))
    g = obstacle_geometry(obstacles, pts)
    np.testing.assert_allclose(np.linalg.norm(g.a, axis=-1), 1.0, atol=1e-12)
    offset = np.einsum("noj,noj->no", g.a, g.q0) - np.einsum("noj,nj->no", g.a, pts)
    np.testing.assert_allclose(offset, g.clearance, atol=1e-12)
    # the tangent point lies on the boundary: on the circle for the disc
    np.testing.assert_allclose(np.linalg.norm(g.q0[:, 0], axis=-1), 0.3, atol=1e-12)


def test_a_moving_obstacle_is_displaced_by_velocity_times_t():
    moving = DiscObstacle(center=(0.0, 0.0), radius=0.1, velocity=(0.2, 0.0))
    got = obstacle_clearance([moving], np.array([[1.0, 0.0], [1.0, 0.0]]), t=np.array([0.0, 5.0]))[:, 0]
    np.testing.assert_allclose(got, [0.9, -0.1], atol=1e-12)


def test_config_validation_and_scene_use_the_same_clearance():
    cfg = load_config(None)
    pts = np.array([cfg.scene.start[:2], *cfg.scene.waypoints])
    np.testing.assert_array_equal(Scene.from_config(cfg.scene).obstacle_clearance(pts),
                                  obstacle_clearance(cfg.scene.obstacles, pts))
    # the island (radius 0.25 at (0.32, -0.11)): a waypoint at its centre is refused, one
    # just outside it but within the vehicle's margin is refused with the distance
    with pytest.raises(ConfigError, match=r"waypoints\[0\].*inside obstacles\[0\] \(island\)"):
        load_config(None, ["scene.waypoints=[[0.32, -0.11]]"])
    with pytest.raises(ConfigError, match=r"inflated by the margin 0.07 m .* distance 0.01 m"):
        load_config(None, [f"scene.waypoints=[[0.32, {-0.11 + 0.26}]]"])
