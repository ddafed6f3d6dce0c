"""`percopt import-data`: your own images and a CSV of states become a dataset that train and evaluate read.

The images are percopt's own renders written out as PNG (lossless), so the imported dataset
must hold exactly the original arrays: an independent reference for every byte."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core.config import config_to_yaml, load_config
from percopt_cli.io.dataset import open_dataset

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "paper.yaml"
runner = CliRunner()


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


def _write_folder(ds, folder: Path, count: int | None = None) -> tuple[Path, Path]:
    """PNG files of the dataset's images (shuffled names) and LABELS.csv in a column order of its own."""
    n = ds.n if count is None else count
    images, states, _ = ds.read(np.arange(n))
    imgs = folder / "images"
    imgs.mkdir(parents=True)
    rows = []
    for i in range(n):
        name = f"frame_{(i * 7919) % 100003:06d}.png"
        assert cv2.imwrite(str(imgs / name), cv2.cvtColor(images[i], cv2.COLOR_RGB2BGR))
        rows.append([repr(float(states[i, 2])), name, repr(float(states[i, 0])), repr(float(states[i, 1]))])
    labels = folder / "labels.csv"
    with open(labels, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["theta", "image", "a", "b"])
        w.writerows(rows)
    return imgs, labels


@pytest.fixture(scope="module")
def folder(tiny_dataset, tmp_path_factory):
    ds = open_dataset(tiny_dataset)
    root = tmp_path_factory.mktemp("own")
    imgs, labels = _write_folder(ds, root)
    cfg_path = root / "config.yaml"
    cfg_path.write_text(config_to_yaml(load_config(CONFIG)))
    return ds, imgs, labels, cfg_path


def test_imported_images_are_the_dataset_they_came_from(folder, tmp_path):
    ds, imgs, labels, cfg_path = folder
    out = tmp_path / "imported"
    res = _run("import-data", imgs, labels, "--out", out, "--config", cfg_path, "--set", "dataset.shard_size=128")
    assert res.exit_code == 0, res.stderr
    assert f"{ds.n} images 64x64 in 3 shard(s)" in res.stdout
    got = open_dataset(out, verify=True)
    want_img, want_st, want_cells = ds.read(np.arange(ds.n))
    img, st, cells = got.read(np.arange(got.n))
    np.testing.assert_array_equal(img, want_img)  # PNG is lossless: every byte
    np.testing.assert_array_equal(st, want_st)  # float32 -> repr -> float32 is exact
    np.testing.assert_array_equal(cells, want_cells)  # the same road cells from the same positions
    assert got.camera == ds.camera and got.cells.n_classes == ds.cells.n_classes
    assert got.manifest.render["source"] == "import-data"
    # The same files and config give the same bytes (and --json says what was written).
    again = tmp_path / "again"
    res = _run("import-data", imgs, labels, "--out", again, "--config", cfg_path, "--set", "dataset.shard_size=128",
               "--json")
    assert res.exit_code == 0, res.stderr
    assert json.loads(res.stdout) | {"seconds": 0} == {"out": str(again), "n": ds.n, "image_shape": [64, 64, 3],
                                                       "shards": 3, "n_classes": ds.cells.n_classes, "seconds": 0}
    for f in sorted(out.iterdir()):
        assert (again / f.name).read_bytes() == f.read_bytes(), f.name


def test_train_and_evaluate_work_on_imported_data(folder, tmp_path, one_torch_thread):
    _, imgs, labels, cfg_path = folder
    data = tmp_path / "imported"
    assert _run("import-data", imgs, labels, "--out", data, "--config", cfg_path).exit_code == 0
    model = tmp_path / "model"
    res = _run("train", cfg_path, "--data", data, "--out", model, "--epochs", 1, "--threads", 1,
               "--set", "model.preset=tiny", "--set", "train.delta=0.1", "--quiet")  # 15 calibration images
    assert res.exit_code == 0, res.stderr
    assert (model / "model.pt").is_file() and (model / "train.mcap").is_file()
    res = _run("evaluate", model, "--data", data, "--fresh", 0, "--json", "--threads", 1)
    assert res.exit_code == 0, res.stderr
    ev = json.loads(res.stdout)
    assert ev["subset"].startswith("test split") and ev["metrics"]["n"] > 0
    assert np.isfinite(ev["metrics"]["mean_m"])


def test_jpeg_and_grey_images_are_read_as_rgb(tiny_dataset, tmp_path):
    ds = open_dataset(tiny_dataset)
    imgs, labels = _write_folder(ds, tmp_path / "own", count=12)
    names = sorted(p.name for p in imgs.iterdir())
    first = cv2.imread(str(imgs / names[0]))
    (imgs / names[0]).unlink()
    cv2.imwrite(str(imgs / names[0].replace(".png", ".jpg")), first, [cv2.IMWRITE_JPEG_QUALITY, 100])
    text = labels.read_text().replace(names[0], names[0].replace(".png", ".jpg"))
    labels.write_text(text)
    cv2.imwrite(str(imgs / names[1]), cv2.cvtColor(first, cv2.COLOR_BGR2GRAY))
    out = tmp_path / "imported"
    res = _run("import-data", imgs, labels, "--out", out, "--config", CONFIG)
    assert res.exit_code == 0, res.stderr
    got = open_dataset(out)
    assert got.n == 12 and got.image_shape == (64, 64, 3)


def _bad(tmp_path, res, *texts: str) -> None:
    assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == len(texts), lines
    for line, text in zip(lines, texts):
        assert line.startswith("error: ") and text in line, (line, text)
    assert "Traceback" not in res.stderr + res.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["own"]  # nothing written, no partial directory


@pytest.fixture
def small(tiny_dataset, tmp_path):
    ds = open_dataset(tiny_dataset)
    imgs, labels = _write_folder(ds, tmp_path / "own", count=10)
    return imgs, labels, tmp_path / "data"


def test_images_of_mixed_sizes_are_refused(small, tmp_path):
    imgs, labels, out = small
    name = sorted(imgs.iterdir())[3]
    cv2.imwrite(str(name), np.zeros((32, 32, 3), np.uint8))
    res = _run("import-data", imgs, labels, "--out", out, "--config", CONFIG)
    _bad(tmp_path, res, f"images of mixed sizes: 1 are 32x32 (e.g. {name.name}), 9 are 64x64")


def test_images_of_another_size_than_the_camera_are_refused(small, tmp_path):
    imgs, labels, out = small
    res = _run("import-data", imgs, labels, "--out", out, "--config", CONFIG, "--set", "camera.size=32")
    _bad(tmp_path, res, "the images are 64x64 but camera.size is 32; pass --set camera.size=64")


def test_a_row_without_an_image_and_an_image_without_a_row_are_refused(small, tmp_path):
    imgs, labels, out = small
    files = sorted(imgs.iterdir())
    files[0].unlink()
    cv2.imwrite(str(imgs / "stray.png"), np.zeros((64, 64, 3), np.uint8))
    res = _run("import-data", imgs, labels, "--out", out, "--config", CONFIG)
    _bad(tmp_path, res, f"row for '{files[0].name}' has no image", "stray.png: has no row in")


@pytest.mark.parametrize("value, text", [("abc", "a is 'abc', not a number"), ("", "a is '', not a number"),
                                         ("nan", "a is nan; labels must be finite"),
                                         ("-inf", "a is -inf; labels must be finite")])
def test_non_numeric_and_non_finite_labels_are_refused(small, tmp_path, value, text):
    imgs, labels, out = small
    rows = list(csv.reader(labels.read_text().splitlines()))
    rows[4][2] = value  # column a of the fourth image (line 5 of the file)
    with open(labels, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    res = _run("import-data", imgs, labels, "--out", out, "--config", CONFIG)
    _bad(tmp_path, res, f"labels.csv:5: {text}")


def test_a_label_outside_the_camera_view_and_bad_headers_are_refused(small, tmp_path):
    imgs, labels, out = small
    rows = list(csv.reader(labels.read_text().splitlines()))
    rows[2][2] = "5.0"
    with open(labels, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    res = _run("import-data", imgs, labels, "--out", out, "--config", CONFIG)
    _bad(tmp_path, res, "at (a, b) = (5, ")
    rows[0][0] = "heading"
    with open(labels, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    res = _run("import-data", imgs, labels, "--out", out, "--config", CONFIG)
    _bad(tmp_path, res, "unknown column 'heading'", "missing column 'theta'")


def test_an_import_too_large_for_the_disk_is_refused_before_any_output(folder, tmp_path, monkeypatch):
    from percopt_cli.core import resources

    _, imgs, labels, cfg_path = folder
    monkeypatch.setattr(resources, "free_disk", lambda path: 1000)  # a nearly full volume
    out = tmp_path / "imported"
    res = _run("import-data", imgs, labels, "--out", out, "--config", cfg_path)
    assert res.exit_code == 2 and res.stderr.startswith("error: import-data needs about"), res.stderr
    assert "--no-space-check" in res.stderr and not out.exists() and list(tmp_path.iterdir()) == []
    assert _run("import-data", imgs, labels, "--out", out, "--config", cfg_path, "--no-space-check").exit_code == 0


# ------------------------------------------------------------------ bounded for any input (issue 33)


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width x height`` (8-bit RGB) with one empty IDAT: no pixels behind it."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")


def test_a_png_header_claiming_100000_squared_pixels_is_one_line(small, tmp_path):
    imgs, labels, out = small
    name = sorted(imgs.iterdir())[2]
    name.write_bytes(_png_header(100_000, 100_000))
    res = _run("import-data", imgs, labels, "--out", out, "--config", CONFIG)
    _bad(tmp_path, res, f"{name.name}: its header claims more than")
    assert "decompression bomb" in res.stderr and "Warning" not in res.stderr


def test_a_header_of_a_million_columns_is_capped(small, tmp_path):
    imgs, labels, out = small
    text = labels.read_text().splitlines()
    labels.write_text(",".join(["theta", "image", "a", "b"] + [f"c{i}" for i in range(1_000_000)]) + "\n"
                      + "\n".join(text[1:]) + "\n")
    res = _run("import-data", imgs, labels, "--out", out, "--config", CONFIG)
    texts = ["unknown column 'c"] * 20 + ["... and 999,980 more problems in the header (it has 1,000,004 columns"]
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 21, res.stderr[-500:]
    _bad(tmp_path, res, *texts)


def test_a_200k_character_field_is_one_line(small, tmp_path):
    imgs, labels, out = small
    rows = labels.read_text().splitlines()
    rows[3] = rows[3] + "x" * 200_000
    labels.write_text("\n".join(rows) + "\n")
    res = _run("import-data", imgs, labels, "--out", out, "--config", CONFIG)
    _bad(tmp_path, res, "labels.csv:4: a field is longer than 131,072 characters; not a labels file")


def test_the_python_api_never_imports_onto_its_own_images(small, tmp_path):
    from percopt_cli.core.errors import ArgumentError
    from percopt_cli.io.import_images import import_images

    imgs, labels, _ = small
    before = sorted(p.name for p in imgs.iterdir())
    with pytest.raises(ArgumentError, match="is the image folder"):
        import_images(load_config(CONFIG), imgs, labels, imgs, force=True)
    assert sorted(p.name for p in imgs.iterdir()) == before
