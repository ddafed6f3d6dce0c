"""effects.py: each effect seeded and switchable alone; the pure functions against independent references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from percopt_cli import effects as fx
from percopt_cli.config import load_config
from percopt_cli.errors import ConfigError
from percopt_cli.render import Renderer

NEW = ("red_objects", "marking", "motion_blur", "occlusion", "shadows", "tilt", "white_balance", "sensor_noise", "jpeg")


def _cfg(difficulty="paper", effects=None):
    from conftest import CONFIG

    cfg = load_config(CONFIG)
    cfg.render.difficulty = difficulty
    cfg.render.effects = dict(effects or {})
    return cfg


def _states(n=48, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.85, 0.85, (n, 2)), rng.uniform(-math.pi, math.pi, n)])


_CACHE: dict = {}


def _renderer(cfg) -> Renderer:
    """Renderers are built once per distinct render section (building one takes about a second)."""
    key = repr(cfg.render.model_dump())
    if key not in _CACHE:
        _CACHE[key] = Renderer.from_config(cfg)
    return _CACHE[key]


def _render(cfg, seed=1, n=48):
    return _renderer(cfg).render(_states(n), np.random.default_rng(seed))


@pytest.fixture(scope="module")
def paper_images():
    return _render(_cfg())


@pytest.mark.parametrize("name", NEW)
def test_each_effect_alone_is_seeded_and_changes_the_image(name, paper_images):
    cfg = _cfg("paper", {name: True})
    a, b = _render(cfg, seed=1), _render(cfg, seed=1)
    assert np.array_equal(a, b), f"{name}: same seed must give the same bytes"
    assert not np.array_equal(a, paper_images), f"{name}: switching it on must change the images"
    if name not in ("tilt", "jpeg"):  # these two are deterministic: no draws of their own
        assert not np.array_equal(a, _render(cfg, seed=2)), f"{name}: another seed must give other images"


@pytest.mark.parametrize("name", NEW)
def test_each_effect_switches_off_alone(name):
    hard = _cfg("hard", {"tilt": True})
    off = _cfg("hard", {"tilt": True, name: False})
    r_on, r_off = _renderer(hard), _renderer(off)
    stage = "marked_vehicle" if name in ("marking", "motion_blur") else name
    assert stage in r_on.effect_names
    if stage == "marked_vehicle":
        assert (r_off.effect_params["marked_vehicle"][name] is None)
    else:
        assert stage not in r_off.effect_names
    assert not np.array_equal(_render(hard), _render(off))


def test_every_effect_off_is_the_paper_preset_byte_for_byte(paper_images):
    for difficulty in ("realistic", "hard"):
        cfg = _cfg(difficulty, {name: False for name in NEW})
        assert _renderer(cfg).effect_names == _renderer(_cfg()).effect_names
        assert np.array_equal(_render(cfg), paper_images)
        assert np.array_equal(_renderer(cfg).render(_states()), _renderer(_cfg()).render(_states()))


def test_batch_equals_its_pieces_on_hard():
    r = _renderer(_cfg("hard", {"tilt": True}))
    st = _states(40)
    whole = r.render(st, np.random.default_rng(5))
    rng = np.random.default_rng(5)
    parts = np.concatenate([r.render(st[:13], rng), r.render(st[13:], rng)])
    assert np.array_equal(whole, parts)


def test_resolve_merges_presets_and_overrides():
    res = fx.resolve("hard", {"jpeg": {"quality": 20}, "shadows": False, "tilt": {"degrees": 2.0}})
    assert res.params["jpeg"] == {"quality": 20}
    assert res.params["red_objects"]["cars"] == 4  # hard's table over the default 2
    assert "shadows" not in res.names and "tilt" in res.names
    assert res.names.index("red_objects") < res.names.index("marked_vehicle") < res.names.index("occlusion")
    assert fx.resolve("paper").names == fx.PAPER


@pytest.mark.parametrize(
    ("effects", "message"),
    [
        ({"sparkles": True}, "render.effects.sparkles: unknown effect"),
        ({"jpeg": {"qualty": 5}}, "render.effects.jpeg.qualty: unknown parameter; expected one of quality"),
        ({"jpeg": {"quality": 0}}, r"render.effects.jpeg.quality: must be in \[1, 100\] \(got 0\)"),
        ({"jpeg": {"quality": 2.5}}, "render.effects.jpeg.quality: must be an integer"),
        ({"jpeg": "yes"}, "render.effects.jpeg: must be true, false or a mapping"),
        ({"vehicle": False}, "render.effects.vehicle: the vehicle cannot be switched off"),
        ({"blur": {"sigma": 1}}, "render.effects.blur: must be true or false"),
    ],
)
def test_bad_effect_overrides_are_one_line_each(effects, message):
    with pytest.raises(ConfigError, match=message):
        Renderer.from_config(_cfg("realistic", effects))  # fails in resolve, before any drawing


def test_jpeg_mosaic_equals_per_image_encoding(paper_images):
    import cv2

    out = fx.jpeg(paper_images[:12], 35)
    for i in range(12):
        assert np.array_equal(out[i], fx.jpeg(paper_images[i:i + 1], 35)[0])  # independent of the batch
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(paper_images[i, ..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 35])
        ref = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
        # libjpeg on the image alone: the same except where chroma upsampling reads the rows beyond it
        assert np.array_equal(out[i, 1:-1], ref[1:-1])
    # lower quality, larger error (the artefacts grow as the quality drops)
    err = [np.abs(fx.jpeg(paper_images, q).astype(int) - paper_images).mean() for q in (95, 60, 20)]
    assert err[0] < err[1] < err[2]


def test_white_balance_and_shadows_against_float_references(paper_images):
    x = paper_images[:8].copy()
    gains = np.random.default_rng(0).uniform(0.7, 1.3, (8, 3))
    ref = np.clip(np.rint(x * gains[:, None, None, :]), 5, 250)
    fx.white_balance(x, gains, 5, 250)
    assert np.abs(x.astype(int) - ref).max() <= 1  # float32 vs float64 rounding at .5
    y = paper_images[:8].copy()
    masks = np.random.default_rng(1).integers(60, 256, y.shape, dtype=np.uint8)
    ref = np.maximum(np.rint(y.astype(np.float64) * masks / 255.0), 7)
    fx.apply_shadows(y, masks, lo=7)
    assert np.abs(y.astype(int) - ref).max() <= 1


def test_sensor_noise_variance_follows_the_signal():
    rng = np.random.default_rng(0)
    levels = np.array([30, 120, 200], np.uint8)
    x = np.repeat(levels, 4096 * 3 // 3).reshape(1, 64, 64, 3).copy()
    x = np.broadcast_to(levels[:, None, None, None], (3, 64, 64, 3)).copy()
    z = np.rint(16 * np.clip(rng.standard_normal(x.shape), -4, 4)).astype(np.int16)
    y = x.copy()
    fx.sensor_noise(y, z, read=2.0, shot=0.5)
    d = y.astype(np.float64) - x
    for i, lv in enumerate(levels):
        want = math.sqrt(4.0 + 0.5 * lv)
        assert abs(d[i].std() / want - 1) < 0.05, (lv, d[i].std(), want)
        assert abs(d[i].mean()) < 0.15


def test_sensor_noise_in_uint8_passes_equals_the_integer_formula(paper_images):
    # x + round(sigma(x) z) in int64 numpy, sigma tabulated in 1/16 grey levels, z in 1/16: the
    # five saturating uint8 OpenCV passes must give exactly this, clipped to [0, 255]
    rng = np.random.default_rng(3)
    x = paper_images[:8].copy()
    x[0, :8] = 0  # both saturation ends
    x[1, :8] = 255
    z = np.rint(16 * np.clip(rng.standard_normal(x.shape), -4, 4)).astype(np.int16)
    read, shot = 3.0, 0.4
    lut = np.clip(np.rint(16.0 * np.sqrt(read * read + shot * np.arange(256))), 0, 255).astype(np.int64)
    ref = np.clip(x.astype(np.int64) + np.rint(lut[x] * z.astype(np.int64) / 256.0).astype(np.int64), 0, 255)
    fx.sensor_noise(x, z, read, shot)
    assert np.array_equal(x, ref)
    assert (ref != paper_images[:8]).mean() > 0.5  # the noise is there


def test_square_coverage_keeps_area_and_centroid_under_motion_blur():
    cov = fx.SquareCoverage(3.2)
    rng = np.random.default_rng(0)
    px = rng.uniform(20, 40, (64, 2))
    th = rng.uniform(-math.pi, math.pi, 64)
    for length in (0.0, 2.5):
        a, r0, c0 = fx.smeared_coverage(cov, px, th, np.full(64, length), taps=5, pad=2)
        assert np.allclose(a.sum(axis=(1, 2)), 3.2 * 3.2, rtol=2e-3)
        p = a.shape[1]
        vv, uu = np.mgrid[0:p, 0:p]
        cu = (a * uu).sum(axis=(1, 2)) / a.sum(axis=(1, 2)) + c0
        cv = (a * vv).sum(axis=(1, 2)) / a.sum(axis=(1, 2)) + r0
        assert np.abs(cu - px[:, 0]).max() < 0.05 and np.abs(cv - px[:, 1]).max() < 0.05


def test_tilt_is_identity_at_zero_degrees_and_moves_the_image_otherwise(paper_images):
    mu, mv = fx.perspective_map(64, 0.0, 30.0)
    vv, uu = np.mgrid[0:64, 0:64]
    assert np.allclose(mu, uu, atol=1e-4) and np.allclose(mv, vv, atol=1e-4)
    x = paper_images[:4].copy()
    fx.warp(x, mu, mv)
    assert np.array_equal(x, paper_images[:4])
    mu, mv = fx.perspective_map(64, 5.0, 0.0)
    assert np.abs(mu - uu).max() > 1.0  # a few pixels at the edges
    assert abs(mu[32, 32] - 32) < 0.6 and abs(mv[32, 32] - 32) < 0.6  # re-aimed: the centre stays


def test_stamp_matches_a_float_blend_and_drops_parts_outside():
    images = np.full((2, 16, 16, 3), 100, np.uint8)
    alpha = np.full((2, 5, 5), 0.5, np.float32)
    fx.stamp(images, np.array([0, 1]), np.array([2, -2]), np.array([3, 13]), alpha, np.array([[200, 0, 100]] * 2))
    assert np.array_equal(images[0, 2:7, 3:8], np.broadcast_to(np.array([150, 50, 100], np.uint8), (5, 5, 3)))
    assert np.array_equal(images[1, 0:3, 13:16, 0], np.full((3, 3), 150))  # the visible corner only
    assert (images[1, 3:, :, 0] == 100).all() and (images[1, :, :13, 0] == 100).all()
