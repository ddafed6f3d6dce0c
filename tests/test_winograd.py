"""perception/winograd: the compiled loops against direct computations in float64, and the backend's rules."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_backends import ONE_STAGE, _eager, _images, _net  # tests/ is on sys.path (pytest rootdir)

from percopt_cli.core.errors import ConfigError
from percopt_cli.perception import backends as B
from percopt_cli.perception.model import PRESETS, Architecture
from percopt_cli.perception.winograd import kernels as K
from percopt_cli.perception.winograd import unsupported
from percopt_cli.perception.winograd.net import kernel_transform

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _direct(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """3x3 convolution (cross-correlation, padding 1) of NHWC ``x`` with ``w (K, C, 3, 3)``, in float64."""
    n, h, wd, _ = x.shape
    xp = np.pad(x.astype(np.float64), ((0, 0), (1, 1), (1, 1), (0, 0)))
    out = np.zeros((n, h, wd, w.shape[0]))
    for r in range(3):
        for s in range(3):
            out += np.einsum("nhwc,kc->nhwk", xp[:, r:r + h, s:s + wd], w[:, :, r, s].astype(np.float64))
    return out


@pytest.mark.parametrize("depth,width,n_rows", [(48, 32, 12), (5, 16, 6), (32, 48, 18)])
def test_the_products_match_matmul(depth, width, n_rows):
    rng = np.random.default_rng(depth)
    V = rng.normal(size=(3, 24, depth)).astype(np.float32)
    U = rng.normal(size=(3, depth, width)).astype(np.float32)
    M = np.full((3, 24, width), 7.0, np.float32)
    K._gemm(V, U, M, n_rows)
    ref = np.matmul(V.astype(np.float64), U)
    # float32 sums of `depth` products of unit normals: rounding ~ 1e-7 sqrt(depth) |terms|
    np.testing.assert_allclose(M[:, :n_rows], ref[:, :n_rows], atol=1e-5 * depth, rtol=0)
    assert np.all(M[:, n_rows:] == 7.0)  # rows past n_rows are left alone


@pytest.mark.parametrize("channels,width,skip", [(24, 32, False), (16, 16, True), (32, 32, True)])
def test_one_convolution_matches_the_direct_one(channels, width, skip):
    rng = np.random.default_rng(channels + width)
    n, side = 3, 8
    x = rng.normal(size=(n, side, side, channels)).astype(np.float32)
    w = (rng.normal(size=(width, channels, 3, 3)) / np.sqrt(9 * channels)).astype(np.float32)
    bias = rng.normal(size=width).astype(np.float32)
    src = np.zeros((n + 1, side + 2, side + 2, channels), np.float32)  # one spare image: left untouched
    src[:n, 1:-1, 1:-1] = x
    res = np.zeros((n + 1, side + 2, side + 2, width), np.float32)
    res[:n, 1:-1, 1:-1] = rng.normal(size=(n, side, side, width))
    out = res.copy() if skip else np.full_like(res, 0.0)
    tiles = K.rows(n * (side // 4) ** 2)
    V = np.zeros((36, tiles, channels), np.float32)
    M = np.zeros((36, tiles, width), np.float32)
    K._transform_in(src, V, n)
    K._gemm(V, kernel_transform(w), M, tiles)
    K._transform_out(M, bias, out, out if skip else res, n, skip)
    ref = _direct(x, w) + bias + (res[:n, 1:-1, 1:-1] if skip else 0.0)
    ref = np.maximum(ref, 0.0)
    # F(4x4, 3x3) in float32: the transforms' constants (up to 8 and 1/24) cost ~1e-5 relative
    np.testing.assert_allclose(out[:n, 1:-1, 1:-1], ref, atol=2e-5 * np.abs(ref).max(), rtol=0)
    assert not out[:, 0].any() and not out[:, -1].any() and not out[:, :, 0].any() and not out[:, :, -1].any()
    assert not out[n].any() or skip  # the spare image: written only where it was already the residual
    if skip:
        np.testing.assert_array_equal(out[n], res[n])


def test_the_network_matches_eager_and_its_features_do_not_depend_on_threads_or_batch():
    model = _net("heatmap", 1, **ONE_STAGE)
    backend = B.build("winograd", model)
    images = _images(37, seed=4)  # slices of 16, 16 and 5
    ref = _eager(model, images)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with torch.inference_mode():
            two = backend(images)
        feats_two = backend.net.features(images, 2)
    finally:
        torch.set_num_threads(old)
    assert torch.get_num_threads() == old  # the head's one-thread spell is undone
    feats_one = np.concatenate([backend.net.features(images[i:i + 3], 1) for i in range(0, 37, 3)])
    np.testing.assert_array_equal(feats_one, feats_two)  # each image's features: its own, the same bits
    with torch.inference_mode():
        body = model.body(model.prepare(torch.from_numpy(images))).permute(0, 2, 3, 1).numpy()
    np.testing.assert_allclose(feats_two, body, atol=2e-5 * np.abs(body).max(), rtol=0)
    np.testing.assert_allclose(two["pixel"].numpy(), ref["pixel"].numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(two["prob"].numpy(), ref["prob"].numpy(), atol=1e-5, rtol=1e-5)
    np.testing.assert_array_equal(two["near"].numpy(), ref["near"].numpy())
    for bad in (images[:, :16], images.astype(np.float32), images[..., :2]):  # the loops read by address
        with pytest.raises(ValueError, match=r"expected uint8 images of shape \(N, 32, 32, 3\)"):
            backend(bad)
    assert backend(images[:0])["pixel"].shape == (0, 2)


def test_the_default_preset_is_supported_and_the_others_get_a_reason():
    from percopt_cli.perception.winograd import WIDTH_STEP

    assert WIDTH_STEP % K.COLS == 0 and K.COLS % K.LANES == 0  # the rule covers the products' strips
    default = Architecture(**PRESETS["default"], image_size=64)
    assert unsupported(default) is None and B.unavailable("winograd", arch=default) is None
    paper = Architecture(**PRESETS["paper"], image_size=64, n_classes=4)
    tiny = Architecture(**PRESETS["tiny"], image_size=32)
    assert "patch stem and one stage" in unsupported(paper)
    assert "width divisible by 16" in unsupported(tiny)
    assert "feature map side divisible by 4" in unsupported(Architecture(**{**PRESETS["default"], "width": 16},
                                                                         image_size=24))
    names, left = B.candidates(arch=tiny)
    assert "winograd" not in names and left["winograd"] == unsupported(tiny)
    assert "winograd" in B.candidates(arch=default)[0]
    with pytest.raises(ConfigError, match=r"^perception.backend: winograd runs networks with a patch stem and one"):
        B.build("winograd", _net("heatmap", 1))  # width 8, two stages


def test_warm_compiles_every_loop_the_backend_runs(capsys):
    from percopt_cli.imaging.warm import CompileWatch
    from percopt_cli.perception.winograd import warm

    assert warm.main([]) == 0  # what make install runs: compiles, or loads from numba's cache
    assert "winograd backend's loops" in capsys.readouterr().out
    backend = B.build("winograd", _net("cells", 0, **ONE_STAGE))  # another head, width and image size
    with CompileWatch() as watch:
        backend(_images(40, seed=6))
    assert watch.result.compiled == 0
    assert warm.main(["--now"]) == 2 and "usage:" in capsys.readouterr().err
