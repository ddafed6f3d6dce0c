"""render.difficulty presets end to end: the pipeline each preset names, labels under occlusion, datasets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from percopt_cli.core.config import load_config
from percopt_cli.imaging import effects as fx
from percopt_cli.imaging.render import PRESETS, Renderer
from percopt_cli.perception.centroid import CentroidEstimator


def _cfg(difficulty, effects=None, extra=()):
    from conftest import CONFIG

    cfg = load_config(CONFIG, ["dataset.shard_size=64", "dataset.chunk_size=32", "dataset.workers=1", *extra])
    cfg.render.difficulty = difficulty
    cfg.render.effects = dict(effects or {})
    return cfg


def test_presets_name_their_pipelines():
    assert PRESETS["paper"] == fx.PAPER
    for name in ("realistic", "hard"):
        r = Renderer.from_config(_cfg(name))
        names = r.effect_names
        assert r.vehicle_stage == "marked_vehicle"
        for stage in ("red_objects", "marked_vehicle", "occlusion", "shadows", "white_balance", "sensor_noise", "jpeg"):
            assert stage in names, (name, stage)
        assert "tilt" not in names  # only when the config asks
    real, hard = fx.resolve("realistic").params, fx.resolve("hard").params
    assert hard["jpeg"]["quality"] == real["jpeg"]["quality"]  # the same camera (issue 13: 40 hid the vehicle)
    assert hard["marking"]["size"] > real["marking"]["size"]
    assert hard["red_objects"]["near"] > real["red_objects"]["near"]


def test_occlusion_hides_part_of_the_vehicle_and_never_moves_the_label():
    only = {n: False for n in ("red_objects", "motion_blur", "shadows", "white_balance", "sensor_noise", "jpeg")}
    plain = _cfg("hard", only)
    occl = _cfg("hard", {**only, "occlusion": {"trees": 0.5, "bridges": 0.5, "cover": 0.5}})
    r0, r1 = Renderer.from_config(plain), Renderer.from_config(occl)
    rng = np.random.default_rng(0)
    m = r0.vehicle_margin() + 0.1
    st = np.column_stack([rng.uniform(-1 + m, 1 - m, (120, 2)), rng.uniform(-math.pi, math.pi, 120)])
    a = r0.render(st)  # clean: the marked vehicle on the background
    b = a.copy()
    from percopt_cli.imaging.render import Frame

    occ = next(e for e in r1.effects if e.name == "occlusion")
    frame = Frame(images=b, pixels=r1.camera.world_to_pixel(st[:, :2]), theta=st[:, 2],
                  draws={"occlusion": np.random.default_rng(1).random((120, occ.draws))})
    frame.gain, frame.offset = np.ones(120), np.zeros(120)
    occ.apply(frame)
    est = CentroidEstimator(camera=r0.camera, threshold=0.05)
    px_true = r0.camera.world_to_pixel(st[:, :2])
    red_a, _ = est.estimate_pixels(a)
    # the white roof square is centred on the body: the red centroid is the label
    assert np.abs(red_a - px_true).max() < 0.15
    red_b, found = est.estimate_pixels(b)
    shift = np.linalg.norm(red_b - red_a, axis=1)
    assert found.all()  # the centre is never hidden: some red always shows
    assert (b != a).any(axis=(1, 2, 3)).all()  # every image got a tree or a bridge
    assert np.quantile(shift, 0.5) > 0.2  # the visible part's centroid is off the label ...
    # ... and the label is untouched: rendering takes the states and returns only images
    assert np.array_equal(r1.render(st, np.random.default_rng(1)), r1.render(st, np.random.default_rng(1)))


@pytest.mark.parametrize("cover", [0.35, 0.5])
def test_an_occluder_never_reaches_the_vehicle_centre(cover):
    """The promise of ``occlusion``: at least ``0.5 + (0.5 - cover)`` of the vehicle stays visible.

    An occluder's edge is a straight line (bridge) or a convex arc (canopy) at a distance
    ``e >= (0.5 - cover) s`` from the vehicle centre on the occluder's side, so the visible
    part of the square holds at least the half-plane share ``0.5 + e / s`` of its area
    (every chord of a square through points near its centre is at least ``s`` long). The
    share is measured as the vehicle's redness (linear in its coverage) with and without
    the occluder over the vehicle's own pixels, on 2,000 images, the extreme draws included (tolerance 0.03: the
    tent-filtered and anti-aliased edges). Before issue 13 the edge reached ``cover * s``
    past the centre: at ``cover = 0.5`` as little as 9 % of the vehicle showed.
    """
    from percopt_cli.imaging.render import Frame, redness

    only = {n: False for n in ("red_objects", "motion_blur", "shadows", "white_balance", "sensor_noise", "jpeg",
                               "marking")}
    cfg = _cfg("hard", {**only, "occlusion": {"trees": 0.5, "bridges": 0.5, "cover": cover}})
    r = Renderer.from_config(cfg)
    n = 2000
    rng = np.random.default_rng(0)
    m = r.vehicle_margin() + 0.1
    st = np.column_stack([rng.uniform(-1 + m, 1 - m, (n, 2)), rng.uniform(-math.pi, math.pi, n)])
    a = r.render(st)
    b = a.copy()
    occ = next(e for e in r.effects if e.name == "occlusion")
    u = np.random.default_rng(1).random((n, occ.draws))
    u[:200, 1] = 1.0 - 1e-12  # the deepest reach
    frame = Frame(images=b, pixels=r.camera.world_to_pixel(st[:, :2]), theta=st[:, 2], draws={"occlusion": u})
    frame.gain, frame.offset = np.ones(n), np.zeros(n)
    occ.apply(frame)
    ra, rb = np.clip(redness(a), 0, 1), np.clip(redness(b), 0, 1)
    on = ra > 0.02  # the vehicle's pixels (concrete is slightly red itself: count only these)
    share = (rb * on).sum(axis=(1, 2)) / (ra * on).sum(axis=(1, 2))
    assert share.min() >= 0.5 + (0.5 - cover) - 0.03, share.min()
    assert np.quantile(share, 0.5) < 0.95  # and the occluders do cover part of the vehicle
    np.testing.assert_allclose(occ.edge_px(np.array([0.0, 1.0])), [0.5 * r.side_px, (0.5 - cover) * r.side_px])


def test_hard_dataset_labels_are_the_sampled_states(tmp_path):
    from percopt_cli.io.dataset import open_dataset, write_dataset

    cfg = _cfg("hard", {"occlusion": {"trees": 1.0}})
    write_dataset(cfg, tmp_path / "hard", n=96, workers=1)
    ds = open_dataset(tmp_path / "hard")
    paper = _cfg("paper")
    write_dataset(paper, tmp_path / "paper", n=96, workers=1)
    dp = open_dataset(tmp_path / "paper")
    # same seed, same sampler: the same states, whatever the images look like
    assert np.array_equal(ds.states(), dp.states())
    img_h, _, _ = ds.read(np.arange(96))
    img_p, _, _ = dp.read(np.arange(96))
    assert not np.array_equal(img_h, img_p)
    assert ds.manifest.config["render"]["difficulty"] == "hard"
    assert "occlusion" in ds.manifest.render["effects"]


@pytest.mark.parametrize("difficulty", ["realistic", "hard"])
def test_the_centroid_p99_grows_with_difficulty(difficulty):
    r = Renderer.from_config(_cfg(difficulty))
    rp = Renderer.from_config(_cfg("paper"))
    rng = np.random.default_rng(0)
    st = np.column_stack([rng.uniform(-0.85, 0.85, (150, 2)), rng.uniform(-math.pi, math.pi, 150)])
    est = CentroidEstimator(camera=r.camera)

    def p99(images):
        return np.quantile(np.linalg.norm(est.estimate(images) - st[:, :2], axis=1), 0.99) / r.camera.metres_per_pixel

    assert p99(r.render(st, np.random.default_rng(1))) > 20 * p99(rp.render(st, np.random.default_rng(1)))


def _road_states(cfg, n, seed):
    from percopt_cli.perception.sources import Sampler

    return Sampler(cfg).states(n, np.random.default_rng(seed)).astype(np.float64)


def test_the_vehicle_signal_is_what_the_vehicle_changes():
    """:func:`vehicle_signal` against an independent computation on paper images.

    The paper's vehicle is drawn before the additive noise and nothing after it spreads
    it, so the twin without the vehicle differs from the image only on the vehicle's own
    pixels (within ``vehicle_reach``), and the signal is the norm of that difference.
    """
    from percopt_cli.imaging.visibility import signal_radius_px, vehicle_signal

    cfg = _cfg("paper")
    r = Renderer.from_config(cfg)
    st = _road_states(cfg, 300, 0)
    sig, images, twin = vehicle_signal(r, st, 7)
    assert r.vehicle_stage == "vehicle"
    assert np.array_equal(images, r.render(st, np.random.default_rng(7)))
    assert np.array_equal(twin, r.render(st, np.random.default_rng(7), omit=frozenset({"vehicle"})))
    px = r.camera.world_to_pixel(st[:, :2])
    g = np.arange(r.camera.size)
    dist = np.hypot(g[None, None, :] - px[:, 0, None, None], g[None, :, None] - px[:, 1, None, None])
    changed = (images != twin).any(axis=-1)
    assert changed.any(axis=(1, 2)).all() and dist[changed].max() <= r.vehicle_reach
    d = (images.astype(float) - twin) * (dist <= signal_radius_px(r))[..., None]
    np.testing.assert_allclose(sig, np.sqrt((d ** 2).sum(axis=(1, 2, 3))), rtol=1e-12)
    # omitting a stage still consumes its draws: what follows is drawn the same
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    r.render(st[:5], rng_a)
    r.render(st[:5], rng_b, omit=frozenset({"vehicle"}))
    assert rng_a.random() == rng_b.random()


def test_the_hard_vehicle_can_be_seen():
    """Issue 13's "solvable images" on ``hard``: the vehicle survives the camera in almost every image.

    The share of 1,500 ``hard`` images whose vehicle signal is under 150 grey levels (where
    the vehicle could not be found by eye, docs/perception-difficulty.md) is at most 2 %
    with the preset's marking and JPEG quality. The reference is the preset before
    issue 13's fix (marking 0.5, quality 40), which fails the same check by far; realistic
    images pass it too.
    """
    from percopt_cli.imaging.visibility import vehicle_signal

    def low(difficulty, effects=None):
        cfg = _cfg(difficulty, effects)
        sig, _, _ = vehicle_signal(Renderer.from_config(cfg), _road_states(cfg, 1500, 11), 12)
        return float(np.mean(sig < 150))

    assert low("hard") <= 0.02
    assert low("realistic") <= 0.02
    assert low("hard", {"marking": {"size": 0.5}, "jpeg": {"quality": 40}}) >= 0.04
