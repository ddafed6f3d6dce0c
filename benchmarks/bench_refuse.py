"""How fast and how small each refusal is: every probe of docs/reliability.md as a fresh process.

Each probe (a job too large for the machine, an output that overlaps an input, a bomb, a
broken file, a bad option; issues 16 and 33) runs as a fresh ``percopt`` process,
``--repeat`` times, interleaved with the baseline ``percopt config show`` (the floor of any
command: the interpreter, the imports, a config's validation). Each must exit 2 with
``error:`` lines only and leave its working directory as it found it (the same files, the
same bytes). Prints per probe the median wall time, the peak RSS of the process (its own
``wait4`` rusage, so one probe's peak is not another's), the first line, and whether it
is under the targets (2 s, 200 MB); then the CPU and the load average.

    python benchmarks/bench_refuse.py [--repeat 3] [--no-train] [--only NAME,...]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import statistics
import struct
import subprocess
import sys
import tempfile
import time
import zipfile
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.core.machine import cpu_model  # noqa: E402

CONFIG = ROOT / "configs" / "roundabout.yaml"
PAPER = ROOT / "configs" / "paper.yaml"
SECONDS, MEGABYTES = 2.0, 200
TIME = shutil.which("time", path="/usr/bin:/bin") or "/usr/bin/time"  # GNU time: the child's peak RSS


def percopt(args, cwd: Path, limit_fsize: bool = False) -> tuple[float, int, int, str]:
    """``(wall s, peak RSS bytes, exit code, stderr)`` of one fresh ``percopt ARGS`` in ``cwd``.

    The peak is GNU time's ``%M`` of its own child: Linux carries the high-water mark of
    the memory a process replaces at ``exec`` into its own, so a child of this (large)
    process would report this one's peak; time's child starts from time's few MB. Through
    ``sh`` where a file-size limit is set (``ulimit -f``, SIGXFSZ ignored: a write past it
    fails with EFBIG)."""
    with tempfile.NamedTemporaryFile("r") as rss, tempfile.TemporaryFile() as err:
        argv = [TIME, "-f", "%M", "-o", rss.name, sys.executable, "-m", "percopt_cli", *map(str, args)]
        if limit_fsize:
            argv = ["/bin/sh", "-c", 'trap "" XFSZ; ulimit -f 128; exec "$@"', "sh", *argv]
        t0 = time.perf_counter()
        res = subprocess.run(argv, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
        wall = time.perf_counter() - t0
        err.seek(0)
        text = err.read().decode("utf-8", "replace")
        lines = rss.read().split()
        peak = int(lines[-1]) * 1024 if lines and lines[-1].isdigit() else 0
        return wall, peak, res.returncode, text


def snapshot(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_symlink():
            out[str(p.relative_to(root))] = "-> " + os.readlink(p)
        elif p.is_file():
            h = hashlib.sha256()
            with open(p, "rb") as fh:
                while chunk := fh.read(1 << 22):
                    h.update(chunk)
            out[str(p.relative_to(root))] = h.hexdigest()
        else:
            out[str(p.relative_to(root))] = "dir"
    return out


def _png(width: int, height: int) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b""))


def _laughs(levels: int) -> str:
    out = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    out += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, levels + 1)]
    return "\n".join(out) + "\n"


def _model(d: Path, edit=None) -> Path:
    from percopt_cli.perception.model import Architecture, build_model, save_model_dir

    arch = Architecture(head="heatmap", width=4, depth=(1, 1), stem="conv", stem_stride=2, image_size=64)
    d.mkdir(parents=True)
    save_model_dir(d, build_model(arch), {"camera": {"size": 64, "center": [0.0, 0.0], "extent": 2.0},
                                          "normalization": {"mean": [80.0, 110.0, 70.0], "std": [20.0, 21.0, 29.0]}})
    if edit is not None:
        meta = json.loads((d / "model.json").read_text())
        edit(meta)
        (d / "model.json").write_text(json.dumps(meta))
    return d


def _manifest(src: Path, dst: Path, edit) -> Path:
    dst.mkdir(parents=True)
    for f in src.iterdir():
        if f.name != "manifest.json":
            os.link(f, dst / f.name)
    m = json.loads((src / "manifest.json").read_text())
    edit(m)
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def prepare(work: Path, train: bool) -> dict[str, tuple]:
    """Every probe: ``name -> (argv, where it is refused[, limit the file size])``, its inputs made in ``work``."""
    w = work
    _, _, rc, err = percopt(["gen-data", PAPER, "--out", w / "data", "--n", "20", "--workers", "1",
                             "--set", "dataset.shard_size=8", "--set", "dataset.chunk_size=8"], w)
    assert rc == 0, err
    (w / "proj").mkdir()
    (w / "proj" / "cfg.yaml").write_bytes(PAPER.read_bytes())
    m = _model(w / "m")
    (w / "precious.txt").write_text("the user's words\n")
    os.symlink(w / "precious.txt", w / ".lk.lock")
    (w / "lol.yaml").write_text(_laughs(9))
    (w / "deep.yaml").write_text("a: " + "[" * 990 + "]" * 990 + "\n")
    (w / "dup.yaml").write_text(CONFIG.read_text() + "\nseed: 5\n")
    _model(w / "wide", lambda mt: mt["architecture"].__setitem__("width", 10**6))
    _model(w / "deep_arch", lambda mt: mt["architecture"].__setitem__("depth", [1] * 10_000))
    _model(w / "nan", lambda mt: mt["camera"].__setitem__("extent", math.nan))
    bomb = _model(w / "bomb")
    with zipfile.ZipFile(bomb / "model.pt", "a", compression=zipfile.ZIP_DEFLATED) as zf, \
            zf.open("model/data/999", "w", force_zip64=True) as fh:
        block = bytes(1 << 24)
        for _ in range(128):  # 2 GiB of zeros, about 2 MB compressed
            fh.write(block)
    imgs = w / "imgs"
    imgs.mkdir()
    import numpy as np
    from PIL import Image

    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(imgs / "a.png")
    (imgs / "b.png").write_bytes(_png(100_000, 100_000))
    (w / "labels.csv").write_text("image,a,b,theta\na.png,0,0,0\nb.png,0.1,0,0\n")
    (w / "wide.csv").write_text(",".join(["image", "a", "b", "theta"] + [f"c{i}" for i in range(10**6)])
                                + "\na.png,0,0,0\n")
    (w / "field.csv").write_text("image,a,b,theta\na.png,0,0,0" + "x" * 200_000 + "\n")
    _manifest(w / "data", w / "d_abc", lambda mf: mf["shards"][0].__setitem__("n", "abc"))
    _manifest(w / "data", w / "d_shape", lambda mf: mf.__setitem__("image_shape", [64, 64]))
    _manifest(w / "data", w / "d_cam", lambda mf: mf["camera"].pop("size"))
    _manifest(w / "data", w / "d_cells", lambda mf: mf["cells"].__setitem__("index", [[1, 2, 3]]))
    sweep = w / "big.yaml"
    sweep.write_text(f"base: {CONFIG}\nset: {{simulation.horizon: 1000000}}\naxes:\n  controller.eta: [0.1, 0.2]\n"
                     "compute:\n  simulate: {episodes: 100000}\n")
    small_sweep = w / "s.yaml"
    small_sweep.write_text(f"base: {CONFIG}\naxes:\n  controller.eta: [0.1, 0.2]\n")
    exact = ["--set", "perception.kind=exact"]
    probes = {
        # issue 16: jobs that cannot fit
        "simulate 46 TiB": (["simulate", CONFIG, "--out", "o", "--episodes", "100000", "--set",
                             "simulation.horizon=1000000"], "core/resources.check"),
        "gen-data 11 TiB": (["gen-data", CONFIG, "--out", "o", "--n", "1000000000"], "core/resources.check"),
        "sweep 23 TiB": (["sweep", sweep, "--out", "o", "--scheduler", "sequential"], "core/resources.check"),
        # issue 33: outputs that overlap inputs, locks through links
        "evaluate m --out m": (["evaluate", m, "--out", "m", "--force"], "core/safepaths.check_overlap"),
        "simulate --model m --out m": (["simulate", "proj/cfg.yaml", "--model", "m", "--out", "m", "--force"],
                                       "core/safepaths.check_overlap"),
        "train --data d --out d": (["train", PAPER, "--data", "data", "--out", "data", "--force"],
                                   "core/safepaths.check_overlap"),
        "simulate proj/cfg --out proj": (["simulate", "proj/cfg.yaml", "--out", "proj", "--force"],
                                         "core/safepaths.check_overlap"),
        "lock is a symlink": (["simulate", CONFIG, "--out", "lk", *exact], "core/atomic._open_lock"),
        "--out .": (["simulate", CONFIG, "--out", ".", *exact], "core/safepaths.check_name"),
        "--out ''": (["simulate", CONFIG, "--out", "", *exact], "core/safepaths.check_name"),
        "--out of 240 chars": (["simulate", CONFIG, "--out", "x" * 240, *exact], "core/safepaths.check_name"),
        # bounded work
        "billion laughs (9 levels)": (["config", "show", "lol.yaml"], "core/yamlio._check_nodes"),
        "config show /dev/zero": (["config", "show", "/dev/zero"], "core/yamlio._read_capped"),
        "YAML nested 990 deep": (["config", "show", "deep.yaml"], "core/yamlio._check_depth"),
        "bounds --k 10^12": (["bounds", CONFIG, "--derive", "--k", str(10**12)], "cli/bounds._main_plain"),
        "model.json width 10^6": (["evaluate", "wide"], "perception/modelfile.validate_meta"),
        "model.json depth [1]*10^4": (["evaluate", "deep_arch"], "perception/modelfile.validate_meta"),
        "model.pt 2 MB -> 2 GiB": (["evaluate", "bomb"], "perception/modelfile.check_archive"),
        "labels.csv 10^6 columns": (["import-data", "imgs", "wide.csv", "--out", "o", "--config", PAPER],
                                    "io/import_images._header"),
        "labels.csv 200k field": (["import-data", "imgs", "field.csv", "--out", "o", "--config", PAPER],
                                  "io/import_images.read_labels"),
        "PNG 100000 x 100000": (["import-data", "imgs", "labels.csv", "--out", "o", "--config", PAPER],
                                "io/import_images._check_sizes"),
        # broken files
        "duplicate seed": (["config", "show", "dup.yaml"], "core/yamlio._check_nodes"),
        "model.json extent nan": (["evaluate", "nan"], "perception/modelfile.validate_meta"),
        "manifest shards[0].n 'abc'": (["gen-data", "--verify", "d_abc"], "io/manifest.validate"),
        "manifest 2-number image_shape": (["gen-data", "--verify", "d_shape"], "io/manifest.validate"),
        "manifest camera without size": (["train", PAPER, "--data", "d_cam", "--out", "t"], "io/manifest.validate"),
        "manifest bad cells": (["gen-data", "--verify", "d_cells"], "io/manifest.validate"),
        # the machine and peers
        "write past ulimit -f (EFBIG)": (["gen-data", PAPER, "--out", "o", "--n", "40", "--workers", "1"],
                                         "cli/exits.os_error_line", True),
        "--connect-timeout inf": (["sweep", small_sweep, "--out", "o", "--scheduler", "tcp://127.0.0.1:1",
                                   "--connect-timeout", "inf"], "runs/dask_peer.check_timeout"),
    }
    if train:
        _, _, rc, err = percopt(["gen-data", PAPER, "--out", w / "data300", "--n", "300", "--workers", "1"], w)
        assert rc == 0, err
        probes["train 109 GiB"] = (["train", PAPER, "--data", "data300", "--out", "o", "--epochs", "1", "--set",
                                    "model.preset=custom", "--set", "model.width=512", "--set",
                                    "model.depth=[8, 8, 8]", "--set", "model.stem_stride=1", "--set",
                                    "train.batch_size=300", "--set", "train.delta=0.1"], "cli/train.saved_lower_bound")
    return probes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-train", action="store_true", help="skip train's probe (it needs a 300-image dataset)")
    ap.add_argument("--only", default="", help="comma-separated probe names (substrings)")
    args = ap.parse_args()
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average at the start {os.getloadavg()}", flush=True)
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        probes = prepare(work, train=not args.no_train)
        if args.only:
            keep = [s.strip() for s in args.only.split(",")]
            probes = {k: v for k, v in probes.items() if any(s in k for s in keep)}
        times: dict[str, list[float]] = {"baseline: config show": []}
        peaks: dict[str, int] = {"baseline: config show": 0}
        lines: dict[str, str] = {}
        bad: list[str] = []
        for _ in range(args.repeat):
            t, rss, rc, _ = percopt(["config", "show", CONFIG], work)
            assert rc == 0
            times["baseline: config show"].append(t)
            peaks["baseline: config show"] = max(peaks["baseline: config show"], rss)
            for name, (argv, _where, *pre) in probes.items():
                before = snapshot(work)
                t, rss, rc, err = percopt(argv, work, bool(pre and pre[0]))
                errs = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("gen-data ", "compiling"))]
                errs = [ln for ln in errs if "━" not in ln]  # a progress bar that started (EFBIG: mid-run)
                ok = rc == 2 and errs and all(ln.startswith("error: ") for ln in errs)
                if not ok:
                    bad.append(f"{name}: exit {rc}: {err[-400:]!r}")
                if snapshot(work) != before:
                    bad.append(f"{name}: the working directory changed")
                times.setdefault(name, []).append(t)
                peaks[name] = max(peaks.get(name, 0), rss)
                lines[name] = errs[0] if errs else err[-200:]
    base = statistics.median(times["baseline: config show"])
    print(f"{'probe':<32} {'median s':>9} {'x base':>7} {'peak MB':>8}  {'< 2 s, < 200 MB':<16} refused in")
    for name, ts in times.items():
        med, mb = statistics.median(ts), peaks[name] / 1e6
        verdict = "yes" if med < SECONDS and mb < MEGABYTES else "NO"
        where = probes[name][1] if name in probes else ""
        print(f"{name:<32} {med:9.2f} {med / base:7.2f} {mb:8.0f}  {verdict:<16} {where}")
    print()
    for name, line in lines.items():
        print(f"{name}: {line[:220]}")
    print(f"\nload average at the end {os.getloadavg()}")
    if bad:
        print("\nNOT CLEAN:\n" + "\n".join(bad))
        sys.exit(1)


if __name__ == "__main__":
    main()
