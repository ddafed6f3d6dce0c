"""The dataset: determinism across workers, manifest checksums, labels, reading, corrupt and interrupted output."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from percopt_cli.core.atomic import PARTIAL_TAG
from percopt_cli.core.config import load_config
from percopt_cli.core.errors import DataError
from percopt_cli.imaging.render import Renderer, redness_centroid
from percopt_cli.io.dataset import check_compatible, open_dataset, verify_dataset, write_dataset
from percopt_cli.world.scene import Scene

ROOT = Path(__file__).resolve().parents[1]


def _files(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def test_bytes_do_not_depend_on_the_number_of_workers(small_cfg, tmp_path):
    # 400 images, shards of 150 and chunks of 64: chunks straddle shard boundaries.
    write_dataset(small_cfg, tmp_path / "w1", n=400, workers=1)
    write_dataset(small_cfg, tmp_path / "w3", n=400, workers=3)
    a, b = _files(tmp_path / "w1"), _files(tmp_path / "w3")
    assert sorted(a) == sorted(b) and len(a) == 1 + 3 * 3
    for name in a:
        assert a[name] == b[name], name


def test_chunks_are_renderer_calls_with_their_seeds(small_cfg, tmp_path):
    # Independent recomputation of chunk 2 (images 128..191) from its SeedSequence child.
    write_dataset(small_cfg, tmp_path / "d", n=400, workers=1)
    ds = open_dataset(tmp_path / "d")
    child = np.random.SeedSequence(small_cfg.seed).spawn(7)[2]
    img_seed = np.random.SeedSequence(child.entropy, spawn_key=tuple(child.spawn_key) + (1,))
    r = Renderer.from_config(small_cfg)
    st = ds.states()[128:192].astype(np.float64)
    want = r.render(st, np.random.Generator(np.random.PCG64(img_seed)))
    got, _, _ = ds.read(np.arange(128, 192))
    assert np.array_equal(got, want)


def test_manifest_checksums_and_shapes(tiny_dataset):
    m = json.loads((tiny_dataset / "manifest.json").read_text())
    assert m["n"] == 300 and m["image_shape"] == [64, 64, 3]
    assert sum(s["n"] for s in m["shards"]) == 300
    for s in m["shards"]:
        for key in ("images", "states", "cells"):
            f = tiny_dataset / s[key]
            assert hashlib.sha256(f.read_bytes()).hexdigest() == s["sha256"][key]
            arr = np.load(f, mmap_mode="r")
            assert arr.shape[0] == s["n"] and f.stat().st_size < 1 << 30
        assert np.load(tiny_dataset / s["images"], mmap_mode="r").dtype == np.uint8
        assert np.load(tiny_dataset / s["states"]).dtype == np.float32
        assert np.load(tiny_dataset / s["cells"]).dtype == np.int32
    assert verify_dataset(tiny_dataset).n == 300


def test_labels_positions_in_x_tr_and_cells(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    cfg = load_config(ROOT / "configs" / "roundabout.yaml")
    scene = Scene.from_config(cfg.scene)
    st = ds.states().astype(np.float64)
    assert np.all(scene.road_distance(st[:, :2]) <= cfg.dataset.r_tr + 1e-6)
    box = ds.manifest.sampling_box
    assert np.all((st[:, 0] >= box[0]) & (st[:, 0] <= box[1]) & (st[:, 1] >= box[2]) & (st[:, 1] <= box[3]))
    assert np.all((st[:, 2] > -np.pi) & (st[:, 2] <= np.pi))
    # cell label = the nearest road-cell centre (independent brute force)
    centres = np.asarray(ds.manifest.cells["centres"])
    d = ((st[:, None, :2] - centres[None]) ** 2).sum(-1)
    assert np.array_equal(ds.cell_labels(), np.argmin(d, axis=1))
    assert ds.cells.n_classes == ds.manifest.n_classes == len(centres)


def test_red_centroid_of_every_image_is_on_its_label(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    images, states, _ = ds.read(np.arange(ds.n))
    margin = ds.manifest.render["noise_margin"]
    c = redness_centroid(images, (2 * margin + 2) / 202 + 0.01)
    err = np.abs(c - ds.camera.world_to_pixel(states[:, :2].astype(np.float64)))
    assert np.all(err <= 0.25), err.max()


def test_read_in_any_order_matches_the_shards(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    full = np.concatenate([np.load(tiny_dataset / s["images"]) for s in ds.manifest.shards])
    states = np.concatenate([np.load(tiny_dataset / s["states"]) for s in ds.manifest.shards])
    idx = np.random.default_rng(0).permutation(ds.n)[:77]
    for sel in (idx, np.sort(idx), np.arange(100, 180), np.array([5, 5, 299, 0])):
        im, st, cl = ds.read(sel)
        assert np.array_equal(im, full[sel]) and np.array_equal(st, states[sel])
        assert np.array_equal(cl, ds.cell_labels()[sel])
    assert ds.read(np.array([], dtype=np.int64))[0].shape == (0, 64, 64, 3)
    with pytest.raises(IndexError):
        ds.read(np.array([300]))


def test_manifest_hash_and_round_trip(tiny_dataset):
    from percopt_cli.io.dataset import DatasetManifest

    ds = open_dataset(tiny_dataset)
    assert ds.manifest_hash == hashlib.sha256((tiny_dataset / "manifest.json").read_bytes()).hexdigest()
    assert DatasetManifest.from_dict(ds.manifest.to_dict()) == ds.manifest


def test_check_compatible_names_the_differing_field(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    cfg = load_config(ROOT / "configs" / "paper.yaml", ["dataset.shard_size=128", "dataset.chunk_size=64"])
    check_compatible(ds.manifest, cfg)  # same config: fine
    ds.check_compatible(load_config(ROOT / "configs" / "paper.yaml", ["train.lr=0.1"]))
    other = load_config(ROOT / "configs" / "paper.yaml", ["camera.size=96"])
    with pytest.raises(DataError) as exc:
        ds.check_compatible(other)
    assert exc.value.problems == (
        f"{tiny_dataset}/manifest.json: camera.size is 64 but the config asks for 96; "
        "regenerate the dataset or pass --set camera.size=64",
    )


def test_corruption_and_missing_files_are_data_errors(tiny_dataset, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(tiny_dataset, bad)
    f = bad / "images-00001.npy"
    raw = bytearray(f.read_bytes())
    raw[-5] ^= 0xFF
    f.write_bytes(bytes(raw))
    open_dataset(bad)  # shapes are fine; only the checksum tells
    with pytest.raises(DataError, match="images-00001.npy: SHA-256 is"):
        verify_dataset(bad)
    with pytest.raises(DataError, match="SHA-256"):
        open_dataset(bad, verify=True)
    (bad / "cells-00000.npy").unlink()
    with pytest.raises(DataError, match="cells-00000.npy: shard file is missing"):
        open_dataset(bad)
    (bad / "manifest.json").write_text("{ not json")
    with pytest.raises(DataError, match=r"manifest.json:1:3: not valid JSON"):
        open_dataset(bad)
    (bad / "manifest.json").unlink()
    with pytest.raises(DataError, match="manifest.json: missing"):
        open_dataset(bad)
    with pytest.raises(DataError, match="dataset directory not found"):
        open_dataset(tmp_path / "nope")


def _interrupted(cmd, folder, out, sig, attempts=5):
    """Run ``cmd`` and send ``sig`` as soon as its partial output has a file; the process, once it ended.

    The whole job takes about a second, so on a busy machine (the suite runs two files at
    once) the poll can miss the partial folder and the job finish first: such an attempt
    is not an interruption, its output is removed and the job is run again.
    """
    for _ in range(attempts):
        # (Ctrl-C's default disposition in the child, as in a terminal: a SIGINT ignored by
        # whatever runs the tests would be inherited through exec, and Python keeps it ignored)
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        deadline = time.time() + 60
        while (time.time() < deadline and proc.poll() is None
               and not any(PARTIAL_TAG in p.name and any(p.iterdir()) for p in folder.iterdir())):
            time.sleep(0.02)
        if proc.poll() is None:
            os.kill(proc.pid, sig)
            proc.wait(timeout=60)
            return proc
        proc.stderr.close()
        shutil.rmtree(out, ignore_errors=True)  # finished before the signal: not an interruption
    raise AssertionError(f"gen-data finished before it could be interrupted, {attempts} times")


def test_an_interrupted_write_leaves_nothing_that_looks_complete(tmp_path):
    out = tmp_path / "data"
    cmd = [sys.executable, "-m", "percopt_cli", "gen-data", str(ROOT / "configs" / "roundabout.yaml"),
           "--out", str(out), "--n", "60000", "--workers", "2"]
    for sig in (signal.SIGINT, signal.SIGKILL):
        proc = _interrupted(cmd, tmp_path, out, sig)
        assert proc.returncode != 0, f"signal {sig!r}: exit 0 after it; stderr: {proc.stderr.read()[-2000:]!r}"
        assert not out.exists()
        # SIGKILL cannot clean up: what is left is named partial and has no manifest, and the
        # killed writer's lock file (unlocked: the next writer takes it over; tests/test_locks.py)
        left = [p for p in tmp_path.iterdir() if p.name != ".data.lock"]
        for p in left:
            assert PARTIAL_TAG in p.name and not (p / "manifest.json").exists()
        if sig == signal.SIGINT:
            assert left == [] and proc.returncode == 130
        with pytest.raises(DataError):
            open_dataset(out)
        for p in left:
            with pytest.raises(DataError, match="incomplete dataset"):
                open_dataset(p)
