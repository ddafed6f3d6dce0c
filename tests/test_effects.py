"""effects.py: each effect seeded and switchable alone; the pure functions against independent references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ConfigError
from percopt_cli.imaging import effects as fx
from percopt_cli.imaging.effects.sensor_noise import _noise_fast
from percopt_cli.imaging.render import Renderer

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


# --------------------------------------------------------------------------- the kernels against the numpy code


def _random_frame(r, eff, n=300, seed=0, spread=4.0):
    """A frame of random images for one effect: noise images, vehicle positions up to ``spread`` px
    outside the image (patches cut by the border), random headings, background jitter and draws."""
    from percopt_cli.imaging.render import Frame

    rng = np.random.default_rng(seed)
    size = r.camera.size
    images = rng.integers(0, 256, (n,) + r.image_shape, dtype=np.uint8)
    images[: n // 3] = r.background  # and some real scenes
    pixels = rng.uniform(-spread, size + spread, (n, 2))
    pixels[n // 2:] = rng.uniform(size * 0.2, size * 0.8, (n - n // 2, 2))
    frame = Frame(images=images, pixels=pixels, theta=rng.uniform(-2 * math.pi, 2 * math.pi, n),
                  draws={eff.name: rng.random((n, eff.draws))})
    bg = next(e for e in r.effects if e.name == "background")
    level = rng.integers(0, len(bg.gains), n)
    frame.gain, frame.offset = bg.gains[level], bg.offsets[level]
    return frame


def _copy(frame):
    from dataclasses import replace

    return replace(frame, images=frame.images.copy())


KERNEL_CASES = [
    ("realistic", {"tilt": True}),
    ("hard", {"tilt": {"degrees": 6.0, "azimuth_degrees": -100.0}}),
    ("hard", {"red_objects": {"cars": 5, "roofs": 3, "brake_lights": 3, "near": 0.5},
              "occlusion": {"trees": 0.5, "bridges": 0.4, "cover": 0.5}, "motion_blur": {"max_px": 6.0},
              "marking": {"size": 0.7}, "shadows": {"probability": 0.9, "strength": 0.8, "length_px": 30.0},
              "white_balance": {"exposure": 1.0, "balance": 0.5}, "sensor_noise": {"read": 7.0, "shot": 2.5}}),
    ("realistic", {"motion_blur": False, "marking": {"size": 0.3}}),
    ("realistic", {"marking": False}),
    # a (read, shot) whose float32 sigma misses the float64 table at some grey level: the table path
    ("realistic", {"sensor_noise": {"read": 4.685413206095355, "shot": 1.6172707164631817}}),
]


@pytest.mark.parametrize(("difficulty", "effects"), KERNEL_CASES)
def test_kernels_draw_the_bytes_of_the_numpy_effects(difficulty, effects):
    import fx_reference as ref

    r = _renderer(_cfg(difficulty, effects))
    m0 = r.margin
    for margin in (m0, 0):  # the clip range with the paper's noise, and without it
        r.margin = margin
        try:
            for i, eff in enumerate(e for e in r.effects if e.name in ref.APPLY):
                for clean in (False, True):
                    if clean and eff.randomizes:
                        continue
                    frame = _random_frame(r, eff, seed=i + 10 * margin)
                    if clean:
                        frame.draws = None
                        frame.gain, frame.offset = np.ones(frame.n), np.zeros(frame.n)
                    old, new = _copy(frame), _copy(frame)
                    ref.APPLY[eff.name](eff, old)
                    eff.apply(new)
                    diff = old.images != new.images
                    assert not diff.any(), f"{eff.name} (margin {margin}, clean {clean}): {diff.sum()} bytes differ"
                    assert not np.array_equal(new.images, frame.images), f"{eff.name} changed nothing"
        finally:
            r.margin = m0


def test_the_sensor_noise_table_path_is_taken_and_exact(paper_images):
    import fx_reference as ref

    read, shot = 4.685413206095355, 1.6172707164631817
    assert _noise_fast(read, shot) is None  # so this exercises the slower, exact table path
    assert _noise_fast(3.0, 0.4) is not None  # the presets take the vectorized one
    rng = np.random.default_rng(4)
    x = np.concatenate([paper_images, rng.integers(0, 256, paper_images.shape, dtype=np.uint8)])
    z = np.rint(16 * np.clip(rng.standard_normal(x.shape), -4, 4)).astype(np.int16)
    zp, zn = np.maximum(z, 0).astype(np.uint8), np.maximum(-z, 0).astype(np.uint8)
    for r, s in ((read, shot), (3.0, 0.4), (0.0, 0.0), (32.0, 4.0)):
        a, b = x.copy(), x.copy()
        fx.sensor_noise_split(a, zp, zn, r, s)
        ref.sensor_noise_split(b, zp, zn, r, s)
        assert np.array_equal(a, b), (r, s)


def test_shadows_kernel_is_opencv_multiply_on_every_pair():
    import cv2

    pairs = np.arange(6 * 64 * 64 * 3) % 65536  # every (x, m) pair, in six 64 x 64 RGB images
    xs, ms = (pairs // 256).astype(np.uint8), (pairs % 256).astype(np.uint8)
    want = cv2.multiply(xs.reshape(1, -1), ms.reshape(1, -1), scale=1.0 / 255.0).reshape(6, 64, 64, 3)
    masks = ms.reshape(6, 64, 64, 3)
    for lo in (0, 9):
        x = xs.reshape(6, 64, 64, 3).copy()
        fx.apply_shadows(x, masks, lo=lo)
        assert np.array_equal(x, np.maximum(want, lo))


def test_white_balance_kernel_equals_the_per_image_tables():
    import fx_reference as ref

    rng = np.random.default_rng(5)
    x = rng.integers(0, 256, (200, 64, 64, 3), dtype=np.uint8)
    x[0] = np.arange(256, dtype=np.uint8).repeat(48).reshape(64, 64, 3)  # every grey level, every channel
    gains = rng.uniform(0.3, 2.5, (200, 3))
    gains[1] = 1.0
    gains[2] = [0.5, 1.5, 2.0]  # exact halves: rounding to even
    for lo, hi in ((0, 255), (11, 244)):
        a, b = x.copy(), x.copy()
        fx.white_balance(a, gains, lo, hi)
        ref.white_balance(b, gains, lo, hi)
        assert np.array_equal(a, b)
    odd = rng.integers(0, 256, (5, 7, 9, 3), dtype=np.uint8)  # not a multiple of the vector step
    a, b = odd.copy(), odd.copy()
    fx.white_balance(a, gains[:5], 0, 255)
    ref.white_balance(b, gains[:5], 0, 255)
    assert np.array_equal(a, b)


@pytest.mark.parametrize("difficulty,size", [("realistic", 64), ("hard", 48)])
def test_shadow_masks_equal_the_whole_image_formula(difficulty, size):
    """Each caster is computed over its bounding box only; the reference computes it over every sample."""
    import cv2
    from conftest import CONFIG

    r = Renderer.from_config(load_config(CONFIG, [f"render.difficulty={difficulty}", f"camera.size={size}"]))
    shadows = next(f for f in r.effects if f.name == "shadows")
    p = shadows.p
    rng = np.random.default_rng(np.random.SeedSequence([r.config.texture_seed, 31]))
    g = (np.arange(size)[:, None] + np.array([-0.25, 0.25])[None, :]).ravel()
    uu, vv = np.meshgrid(g, g)
    for b in range(fx.Shadows.BANK):
        az = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(az), math.sin(az)])
        shade = np.zeros(uu.shape, bool)
        for _ in range(int(rng.integers(8, 15))):
            c0 = rng.uniform(-0.2 * size, 1.2 * size, 2)
            rad = rng.uniform(0.03, 0.09) * size
            ln = float(p["length_px"]) * rng.uniform(0.6, 1.4)
            t = np.clip((uu - c0[0]) * d[0] + (vv - c0[1]) * d[1], 0.0, ln)
            shade |= np.hypot(uu - c0[0] - t * d[0], vv - c0[1] - t * d[1]) <= rad
        cov = cv2.GaussianBlur(shade.reshape(size, 2, size, 2).mean(axis=(1, 3)).astype(np.float32), (0, 0), 0.6)
        want = np.rint(255.0 * (1.0 - float(p["strength"]) * cov)).astype(np.uint8)
        np.testing.assert_array_equal(shadows.masks[b, :, :, 0], want, err_msg=f"mask {b}")
    assert (shadows.masks[fx.Shadows.BANK] == 255).all()
