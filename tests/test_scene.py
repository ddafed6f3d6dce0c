"""Scene and camera: pixel convention, round trips, road geometry, road cells, obstacle half-planes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from percopt_cli.core.config import CameraConfig, load_config
from percopt_cli.world.camera import Camera
from percopt_cli.world.cells import road_cells
from percopt_cli.world.scene import Scene, wrap_angle


@pytest.fixture(scope="module")
def cfg():
    from conftest import CONFIG

    return load_config(CONFIG)


@settings(max_examples=50, deadline=None)
@given(
    size=st.integers(16, 512),
    ca=st.floats(-5, 5),
    cb=st.floats(-5, 5),
    extent=st.floats(0.1, 20),
    pts=st.lists(st.tuples(st.floats(-10, 10), st.floats(-10, 10)), min_size=1, max_size=20),
)
def test_pixel_world_round_trip(size, ca, cb, extent, pts):
    cam = Camera.from_config(CameraConfig(size=size, center=(ca, cb), extent=extent))
    p = np.asarray(pts)
    np.testing.assert_allclose(cam.pixel_to_world(cam.world_to_pixel(p)), p, atol=1e-9 * (1 + extent))
    q = cam.world_to_pixel(p)
    np.testing.assert_allclose(cam.world_to_pixel(cam.pixel_to_world(q)), q, atol=1e-6)


def test_pixel_centre_convention():
    cam = Camera(size=64, center=(0.0, 0.0), extent=2.0)
    # the top-left corner of the view is the top-left corner of pixel (0, 0): (-0.5, -0.5)
    np.testing.assert_allclose(cam.world_to_pixel(np.array([[-1.0, 1.0]])), [[-0.5, -0.5]])
    np.testing.assert_allclose(cam.world_to_pixel(np.array([[1.0, -1.0]])), [[63.5, 63.5]])
    np.testing.assert_allclose(cam.world_to_pixel(np.array([[0.0, 0.0]])), [[31.5, 31.5]])
    # a grows to the right (u), b grows upwards (v decreases)
    d = cam.world_to_pixel(np.array([[0.1, 0.0], [0.0, 0.1]])) - 31.5
    np.testing.assert_allclose(d, [[3.2, 0.0], [0.0, -3.2]])
    c = cam.pixel_centres()
    assert c.shape == (64, 64, 2)
    np.testing.assert_allclose(c[0, 0], [-1 + 1 / 64, 1 - 1 / 64])


def test_road_distance_against_the_ring_and_roads(cfg):
    scene = Scene.from_config(cfg.scene)
    c = np.array(cfg.scene.roundabout.center)
    r_in, r_out = cfg.scene.roundabout.island_radius, cfg.scene.roundabout.outer_radius
    ang = np.linspace(0, 2 * np.pi, 13)[:-1]
    # inside the island, the distance to the ring is island_radius - r (roads do not reach it)
    for r in (0.05, 0.15):
        p = c + r * np.column_stack([np.cos(ang), np.sin(ang)])
        np.testing.assert_allclose(scene.road_distance(p), r_in - r, atol=1e-12)
    p = c + 0.5 * (r_in + r_out) * np.column_stack([np.cos(ang), np.sin(ang)])
    assert np.all(scene.drivable(p))
    # a point north of the west road: distance to its edge (b = -0.14 + 0.08)
    np.testing.assert_allclose(scene.road_distance(np.array([[-0.6, 0.0]])), [0.0 - (-0.06)], atol=1e-12)
    assert scene.drivable(np.array([[-0.6, -0.14]]))[0]


def test_road_coverage_is_the_drivable_fraction(cfg):
    scene = Scene.from_config(cfg.scene)
    cam = Camera.from_config(cfg.camera)
    cov = scene.road_coverage(cam, supersample=4)
    assert cov.shape == (64, 64) and cov.min() >= 0 and cov.max() <= 1
    centres = cam.pixel_centres().reshape(-1, 2)
    far = scene.road_distance(centres).reshape(64, 64) > cam.metres_per_pixel
    assert np.all(cov[far] == 0)
    inside = (scene.road_distance(centres).reshape(64, 64) == 0)
    assert cov[inside].mean() > 0.9


def test_road_cells_are_on_the_road_and_label_is_the_nearest(cfg):
    scene = Scene.from_config(cfg.scene)
    cam = Camera.from_config(cfg.camera)
    table = road_cells(scene, cam, cfg.dataset.cells)
    assert 50 < table.n_classes < 400
    # each class cell is at least min_road_fraction drivable (independent 16x16 sampling)
    ca, cb = table.cell_size
    offs = (np.arange(16) + 0.5) / 16 - 0.5
    for centre in table.centres[:: max(1, table.n_classes // 20)]:
        g = np.stack(np.meshgrid(centre[0] + offs * ca, centre[1] + offs * cb), -1).reshape(-1, 2)
        assert scene.drivable(g).mean() >= cfg.dataset.cells.min_road_fraction - 0.08
    pts = np.random.default_rng(0).uniform(-1, 1, (100, 2))
    want = np.argmin(((pts[:, None] - table.centres[None]) ** 2).sum(-1), axis=1)
    assert np.array_equal(table.label(pts), want)
    back = type(table).from_dict(table.to_dict())
    assert np.array_equal(back.index, table.index) and np.allclose(back.centres, table.centres)


def test_disc_obstacle_halfplane_is_the_tangent(cfg):
    scene = Scene.from_config(cfg.scene)
    p = np.array([[-0.6, -0.14], [0.32 + 0.4, -0.11]])
    geo = scene.obstacle_geometry(p)
    # island (obstacle 0): clearance = |p - c| - r, normal from p towards the centre
    c, r = np.array([0.32, -0.11]), 0.25
    d = np.linalg.norm(p - c, axis=1)
    np.testing.assert_allclose(geo.clearance[:, 0], d - r)
    np.testing.assert_allclose(geo.a[:, 0], (c - p) / d[:, None])
    a, b = geo.halfplanes(0.0)
    # the position itself is on the free side: a^T p <= b, with slack = clearance
    np.testing.assert_allclose(b[:, 0] - np.einsum("nj,nj->n", a[:, 0], p), d - r)
    # the workspace enclosure (obstacle 2): clearance = distance to the nearest wall
    np.testing.assert_allclose(geo.clearance[:, 2], [1 - 0.6, 1 - 0.72])


def test_wrap_angle():
    th = np.array([-math.pi, math.pi, 3 * math.pi, 0.5, -7.0])
    w = wrap_angle(th)
    assert np.all((w > -math.pi) & (w <= math.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(th), atol=1e-12)


def test_cell_label_lookup_equals_brute_force_nearest_centre(cfg):
    scene, cam = Scene.from_config(cfg.scene), Camera.from_config(cfg.camera)
    table = road_cells(scene, cam, cfg.dataset.cells)
    rng = np.random.default_rng(3)
    near_road = rng.uniform(-1, 1, (20000, 2))
    near_road = near_road[scene.road_distance(near_road) <= 0.05]
    # Cell edges and corners (ties) and points outside the grid take the brute-force path.
    a_min, b_max = table.origin
    edges = np.stack(np.meshgrid(a_min + np.arange(table.nx + 1) * table.cell_size[0],
                                 b_max - np.arange(table.ny + 1) * table.cell_size[1]), -1).reshape(-1, 2)
    pts = np.concatenate([near_road, edges, table.centres, rng.uniform(-1.5, 1.5, (2000, 2))])
    d2 = ((pts[:, None, :] - table.centres[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(table.label(pts), np.argmin(d2, axis=1))
