"""The fused drawing kernel (percopt_cli/imaging/kernels.py) against an independent numpy drawing.

The reference below draws the ``paper`` effects with vectorized numpy, pass by pass, from
the renderer's own prepared parameters (the formulation the renderer used before the
kernel): background rows gathered, discs and the vehicle blended with fancy indexing,
noise added through a sliding window. The kernel must give the same bytes (tolerance 0).
"""

from __future__ import annotations

import numpy as np
import pytest

from percopt_cli.core.config import load_config
from percopt_cli.imaging.render import Frame, Renderer


def _cfg(*sets: str):
    from conftest import CONFIG

    return load_config(CONFIG, list(sets))


def _blend(images, img, rows, cols, alpha, colour):
    """``x += alpha (colour - x)`` in float32, + 0.5, truncated; pixels outside the image dropped."""
    n, h, w, _ = images.shape
    p = alpha.shape[1]
    for a in range(p):
        for b in range(p):
            y, x = rows[:, a], cols[:, b]
            ok = (y >= 0) & (y < h) & (x >= 0) & (x < w)
            ii, yy, xx = img[ok], y[ok], x[ok]
            v = images[ii, yy, xx].astype(np.float32)
            v += alpha[ok, a, b][:, None] * (colour[ok] - v)
            v += np.float32(0.5)
            images[ii, yy, xx] = v.astype(np.uint8)


def _reference(r: Renderer, states: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
    """The paper pipeline drawn with numpy (one block)."""
    n = states.shape[0]
    out = np.empty((n,) + r.image_shape, np.uint8)
    draws = None
    if rng is not None:
        u = rng.random((n, r.n_draws))
        draws = r.split_draws(u)
    frame = Frame(images=out, pixels=r.camera.world_to_pixel(states[:, :2]), theta=states[:, 2], draws=draws)
    for eff in r.effects:
        if eff.randomizes and frame.clean:
            continue
        if eff.slot is None:
            eff.apply(frame)
            continue
        p = eff.prepare(frame)
        if eff.slot == "bg":
            out.reshape(n, -1)[:] = p["bank"][p["level"]]
        elif eff.slot == "discs":  # the blobs from the uniforms, vectorized (Distractors.prepare's formulas)
            u, k, (h, w) = p["d_u"], p["d_k"], r.image_shape[:2]
            count = np.minimum((u[:, 0] * (k + 1)).astype(np.int64), k)
            blob = u[:, 1:].reshape(n, k, 4)
            cu, cv = (blob[..., 0] * w).astype(np.int64), (blob[..., 1] * h).astype(np.int64)
            far = np.hypot(cu - frame.pixels[:, :1], cv - frame.pixels[:, 1:2]) > p["d_keepout"]
            img, jj = np.nonzero((np.arange(k)[None, :] < count[:, None]) & far)
            b = blob[img, jj]
            radius = (p["d_rmin"] + (p["d_rmax"] - p["d_rmin"]) * b[:, 2]).astype(np.float32)
            pal = p["d_palette"]
            colour = pal[np.minimum((b[:, 3] * len(pal)).astype(np.int64), len(pal) - 1)]
            colour = frame.gain[img, None] * (colour - 128.0) + 128.0 + frame.offset[img, None]
            colour = np.clip(colour, p["d_margin"], 255 - p["d_margin"]).astype(np.float32)
            rows, cols = cv[img, jj], cu[img, jj]
            kk = np.arange(-p["half"], p["half"] + 1)
            alpha = np.clip(radius[:, None, None] + np.float32(0.5) - p["dist"][None], 0, 1).astype(np.float32)
            for j in range(k):  # the j-th blob of an image is drawn after the (j-1)-th
                m = jj == j
                _blend(out, img[m], rows[m, None] + kk, cols[m, None] + kk, alpha[m], colour[m])
        elif eff.slot == "vehicle":
            alpha, rows, cols = r.vehicle_coverage(frame.pixels, frame.theta)  # numpy coverage
            _blend(out, np.arange(n), rows, cols, alpha, p["colour"])
        elif eff.slot == "noise":
            win = np.lib.stride_tricks.sliding_window_view(p["noise_bank"], r.image_bytes)
            flat = out.reshape(n, -1)
            np.add(flat, win[p["noise_off"]], out=flat)
    return out


def _states(n: int, seed: int, reach: float = 1.08) -> np.ndarray:
    g = np.random.default_rng(seed)
    return np.c_[g.uniform(-reach, reach, (n, 2)), g.uniform(-4, 4, n)]


@pytest.mark.parametrize("sets", [(), ("render.randomize.distractors=5", "render.randomize.noise=6"),
                                  ("render.randomize.blur=0.7",), ("camera.size=37",)])
def test_kernel_equals_the_numpy_drawing(sets):
    r = Renderer.from_config(_cfg(*sets))
    st = _states(300, 1)  # some vehicles and discs partly outside the image
    got = r.render(st, np.random.default_rng(5))
    want = _reference(r, st, np.random.default_rng(5))
    assert np.array_equal(got, want)
    assert np.array_equal(r.render(st), _reference(r, st, None))  # clean images


def test_one_large_block_gives_the_bytes_of_small_blocks_at_every_alignment():
    """A block of 700 images (past the core's cache) against blocks of 7; 37 x 37 x 3 rows are not 64-byte aligned."""
    r = Renderer.from_config(_cfg("camera.size=37", "render.randomize.distractors=3"))
    n = 700
    assert n <= r.block
    st = _states(n, 2)
    big = r.render(st, np.random.default_rng(9))  # one block
    small = np.concatenate([r.render(st[i:i + 7], g) for g in [np.random.default_rng(9)]
                            for i in range(0, n, 7)])  # blocks of 7 images, same generator
    assert np.array_equal(big, small)
    buf = np.zeros(n * r.image_bytes + 3, np.uint8)  # an output that starts off any alignment
    out = buf[3:].reshape((n,) + r.image_shape)
    r.render(st, np.random.default_rng(9), out=out)
    assert np.array_equal(out, big) and buf[:3].tolist() == [0, 0, 0]
