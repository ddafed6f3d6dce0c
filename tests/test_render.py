"""q(x): sub-pixel accuracy, label consistency, determinism and the switchable randomization."""

from __future__ import annotations

import math

import numpy as np
import pytest

from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ConfigError
from percopt_cli.imaging.render import EFFECTS, PRESETS, Renderer, redness, redness_centroid


@pytest.fixture(scope="module")
def cfg():
    from conftest import CONFIG

    return load_config(CONFIG)


@pytest.fixture(scope="module")
def renderer(cfg):
    return Renderer.from_config(cfg)


def _states_in_view(r: Renderer, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    m = r.vehicle_margin()
    a0, a1, b0, b1 = r.camera.bounds
    return np.column_stack([rng.uniform(a0 + m, a1 - m, n), rng.uniform(b0 + m, b1 - m, n), rng.uniform(-math.pi, math.pi, n)])


def _coverage(r: Renderer, images: np.ndarray) -> np.ndarray:
    """Vehicle coverage recovered from clean images by projecting on (vehicle colour - background)."""
    bg = r.background.astype(np.float64)
    d = np.asarray(r.config.vehicle_color, dtype=np.float64) - bg
    return np.einsum("nhwc,hwc->nhw", images.astype(np.float64) - bg, d) / np.einsum("hwc,hwc->hw", d, d)


def _centroid(w: np.ndarray) -> np.ndarray:
    vv, uu = np.mgrid[0 : w.shape[1], 0 : w.shape[2]]
    s = w.sum(axis=(1, 2))
    return np.stack([(w * uu).sum(axis=(1, 2)) / s, (w * vv).sum(axis=(1, 2)) / s], axis=-1)


def test_output_shape_dtype_and_background(renderer):
    st = _states_in_view(renderer, 5)
    img = renderer.render(st)
    assert img.shape == (5, 64, 64, 3) and img.dtype == np.uint8
    # Clean images equal the background except within the vehicle's reach of its centre.
    px = renderer.camera.world_to_pixel(st[:, :2])
    vv, uu = np.mgrid[0:64, 0:64]
    for i in range(5):
        far = np.hypot(uu - px[i, 0], vv - px[i, 1]) > renderer.vehicle_reach + 0.5
        assert np.array_equal(img[i][far], renderer.background[far])
        assert not np.array_equal(img[i], renderer.background)


@pytest.mark.parametrize("theta", [0.0, 0.3, 1.0, -2.2])
@pytest.mark.parametrize("axis", [0, 1])
def test_moving_by_a_tenth_of_a_pixel_moves_the_red_centroid_by_a_tenth(renderer, theta, axis):
    mpp = renderer.camera.metres_per_pixel
    k = 31
    st = np.tile([0.0123, -0.2071, theta], (k, 1))
    direction = 1.0 if axis == 0 else -1.0  # +b moves up the image (v decreases)
    st[:, axis] += direction * 0.1 * mpp * np.arange(k)
    c = _centroid(_coverage(renderer, renderer.render(st)))[:, axis]
    step = np.diff(c) * (1.0 if axis == 0 else -1.0) * direction * (1.0 if axis == 0 else -1.0)
    assert np.all(np.abs(np.abs(step) - 0.1) <= 0.02), np.abs(np.abs(step) - 0.1).max()
    # and lies on the labelled position (a few thousandths of a pixel: 8-bit rounding)
    want = renderer.camera.world_to_pixel(st[:, :2])[:, axis]
    assert np.max(np.abs(c - want)) < 0.02


def test_coverage_area_is_the_vehicle_area(renderer):
    st = _states_in_view(renderer, 200, seed=3)
    px = renderer.camera.world_to_pixel(st[:, :2])
    alpha, _, _ = renderer.vehicle_coverage(px, st[:, 2])
    area = renderer.side_px**2
    np.testing.assert_allclose(alpha.sum(axis=(1, 2)), area, rtol=2e-3)
    assert alpha.min() >= 0 and alpha.max() <= 1


def test_the_square_turns_with_the_heading(renderer):
    # Second moments of the coverage: a square's are isotropic, so use the diagonal extent instead.
    st = np.array([[0.0, -0.2, 0.0], [0.0, -0.2, math.pi / 4]])
    w = _coverage(renderer, renderer.render(st))
    # At 45 degrees the square reaches further along the image axes than at 0.
    extent = [(wi > 0.02).any(axis=0).sum() for wi in w]
    assert extent[1] > extent[0]
    # Headings a quarter turn apart draw the same square.
    a = renderer.render(np.array([[0.0, -0.2, 0.4]]))
    b = renderer.render(np.array([[0.0, -0.2, 0.4 + math.pi / 2]]))
    assert np.array_equal(a, b)


def test_red_centroid_lies_on_the_label_with_randomization(renderer):
    st = _states_in_view(renderer, 400, seed=5)
    img = renderer.render(st, np.random.default_rng(11))
    # Noise is bounded by +-margin per channel, so redness from noise alone stays below this.
    threshold = (2 * renderer.margin + 2) / 202 + 0.01
    c = redness_centroid(img, threshold)
    err = np.abs(c - renderer.camera.world_to_pixel(st[:, :2]))
    assert np.all(err <= 0.25), err.max()


def test_same_generator_state_same_bytes_and_pieces_equal_the_whole(renderer):
    st = _states_in_view(renderer, 300, seed=7)
    a = renderer.render(st, np.random.default_rng(42))
    b = renderer.render(st, np.random.default_rng(42))
    assert np.array_equal(a, b)
    rng = np.random.default_rng(42)
    parts = np.concatenate([renderer.render(st[:1], rng), renderer.render(st[1:120], rng), renderer.render(st[120:], rng)])
    assert np.array_equal(a, parts)
    rng = np.random.default_rng(42)
    renderer.skip(rng, 120)
    assert np.array_equal(renderer.render(st[120:], rng), a[120:])
    c = renderer.render(st, np.random.default_rng(43))
    assert not np.array_equal(a, c)


def test_randomization_effects_switch_off(cfg):
    st = np.array([[0.0, -0.2, 0.3]] * 50)
    clean = Renderer.from_config(cfg).render(st)
    off = cfg.model_copy(deep=True)
    off.render.randomize.brightness = 0
    off.render.randomize.contrast = 0
    off.render.randomize.noise = 0
    off.render.randomize.distractors = 0
    r_off = Renderer.from_config(off)
    assert r_off.effect_names == ("background", "vehicle")
    assert np.array_equal(r_off.render(st, np.random.default_rng(0)), clean)
    # Each effect alone changes the images.
    for field, value in (("noise", 3.0), ("brightness", 0.1), ("contrast", 0.1), ("distractors", 3), ("blur", 0.8)):
        one = off.model_copy(deep=True)
        setattr(one.render.randomize, field, value)
        img = Renderer.from_config(one).render(st, np.random.default_rng(0))
        assert not np.array_equal(img, clean), field


def test_noise_has_the_configured_spread(cfg):
    one = cfg.model_copy(deep=True)
    rz = one.render.randomize
    rz.brightness = rz.contrast = 0
    rz.distractors = 0
    rz.noise = 4.0
    r = Renderer.from_config(one)
    st = np.array([[0.0, -0.2, 0.3]] * 40)
    diff = r.render(st, np.random.default_rng(1)).astype(np.float64) - r.render(st).astype(np.float64)
    # The noisy background is clipped to [m, 255 - m]; away from the clip the std is that of a
    # Gaussian of std 4 rounded and truncated at 3.5 sigma (about 4.0).
    sel = (r.render(st) > r.margin) & (r.render(st) < 255 - r.margin)
    assert abs(diff[sel].std() - 4.0) < 0.15
    assert abs(diff[sel].mean()) < 0.1


def test_blur_keeps_the_centroid(cfg):
    one = cfg.model_copy(deep=True)
    rz = one.render.randomize
    rz.brightness = rz.contrast = rz.noise = 0
    rz.distractors = 0
    rz.blur = 1.0
    r = Renderer.from_config(one)
    st = _states_in_view(r, 50, seed=2)
    img = r.render(st, np.random.default_rng(0))
    c = redness_centroid(img, 0.02)
    assert np.max(np.abs(c - r.camera.world_to_pixel(st[:, :2]))) < 0.1


def test_distractors_are_not_red(cfg):
    one = cfg.model_copy(deep=True)
    one.render.randomize.distractors = 8
    one.render.randomize.noise = 0
    r = Renderer.from_config(one)
    st = np.array([[5.0, 5.0, 0.0]] * 200)  # vehicle far outside the view: only distractors
    img = r.render(st, np.random.default_rng(0))
    assert (img != r.render(st)).any()  # some were drawn
    assert redness(img).max() < 0.05


def test_vehicle_partly_outside_the_image(renderer):
    a0 = renderer.camera.bounds[0]
    st = np.array([[a0, -0.2, 0.2], [a0 - 1.0, -0.2, 0.2]])
    img = renderer.render(st)
    w = _coverage(renderer, img)
    assert w[0].sum() == pytest.approx(0.5 * renderer.side_px**2, rel=0.05)  # half the square is visible
    assert np.array_equal(img[1], renderer.background)


def test_one_state_and_bad_shapes(renderer):
    st = np.array([0.1, -0.2, 0.5])
    assert np.array_equal(renderer.render(st)[0], renderer.render(st[None])[0])
    with pytest.raises(ValueError, match="states must be"):
        renderer.render(np.zeros((4, 2)))


def test_presets_and_effects_are_registries(cfg):
    assert set(PRESETS["paper"]) <= set(EFFECTS)
    bad = cfg.model_copy(deep=True)
    bad.render.effects = {"sparkles": True}
    with pytest.raises(ConfigError, match="render.effects.sparkles: unknown effect"):
        Renderer.from_config(bad)
    off = cfg.model_copy(deep=True)
    off.render.effects = {"distractors": False}
    assert "distractors" not in Renderer.from_config(off).effect_names
