"""Your own images as a percopt dataset: a folder of PNG/JPEG files and a CSV of their states.

``LABELS.csv`` has a header row and one row per image, columns (any order, no others):

========  =====================================================================
column    meaning
========  =====================================================================
image     file name inside ``IMAGES_DIR`` (``.png``, ``.jpg`` or ``.jpeg``)
a, b      the vehicle's position in the world frame, metres (a east, b north)
theta     its heading, radians (counter-clockwise from the a axis; 0 if unknown)
========  =====================================================================

The config says which camera took the images and what scene they show: ``camera``
(``size``, ``center``, ``extent``: pixel ``(u, v)`` <-> world ``(a, b)``), ``scene`` (the
road cells, the paper's classes) and ``dataset.cells``. Images must be square,
``camera.size`` pixels on a side, all the same size; they are read as 8-bit RGB (grey
images are repeated into three channels, an alpha channel is dropped). Samples keep the
CSV's row order; the same files and config give the same bytes.

The dataset is written in percopt's format (:mod:`percopt_cli.io.dataset`: shards,
manifest with SHA-256), inside a temporary sibling renamed when complete: bad input
(every problem one line) leaves nothing behind.
"""

from __future__ import annotations

import csv
import hashlib
import math
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from percopt_cli import __version__
from percopt_cli.core.atomic import atomic_dir, check_output_path
from percopt_cli.core.config import ExperimentConfig, config_hash, config_to_dict
from percopt_cli.core.errors import ConfigError, DataError
from percopt_cli.core.safepaths import noting_inputs
from percopt_cli.io.dataset import (
    FORMAT_VERSION,
    MANIFEST,
    MAX_SHARD_BYTES,
    DatasetManifest,
    _npy_bytes,
    _npy_header,
    shard_names,
)
from percopt_cli.world.camera import Camera
from percopt_cli.world.cells import road_cells
from percopt_cli.world.scene import Scene

__all__ = ["COLUMNS", "IMAGE_SUFFIXES", "Labels", "read_labels", "import_images"]

COLUMNS = ("image", "a", "b", "theta")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
#: Problems of one kind listed one per line before the rest are counted in one line.
MAX_LINES = 20
MAX_COLUMNS = 64  # a header longer than this is not a labels file (it has 4 columns)
SOURCE = "import-data"


@dataclass(frozen=True)
class Labels:
    """The rows of LABELS.csv: file names and states ``(N, 3)`` float64 (a, b, theta), in row order."""

    names: tuple[str, ...]
    states: np.ndarray
    sha256: str


def _capped(lines: list[str], what: str) -> list[str]:
    if len(lines) <= MAX_LINES:
        return lines
    return lines[:MAX_LINES] + [f"... and {len(lines) - MAX_LINES:,} more {what}"]


def _header(path: Path, header: list[str] | None) -> dict[str, int]:
    if header is None:
        raise DataError(f"{path}: is empty; write a header row {','.join(COLUMNS)} and one row per image")
    if len(header) > MAX_COLUMNS:  # a header of 10^6 columns: the first ones named, the rest counted
        head = [h.strip() for h in header[:MAX_LINES + len(COLUMNS)]]
        shown = [f"{path}:1: unknown column {c[:60]!r}; the columns are {', '.join(COLUMNS)}"
                 for c in head if c not in COLUMNS][:MAX_LINES]
        extra = len(header) - len(COLUMNS) - len(shown)
        raise DataError(*shown, f"... and {extra:,} more problems in the header (it has {len(header):,} columns; "
                                f"a labels file has {len(COLUMNS)}: {', '.join(COLUMNS)})")
    cols = [h.strip() for h in header]
    dups = [(c, n) for c, n in Counter(cols).items() if n > 1]
    unknown = [c for c in cols if c not in COLUMNS]
    missing = [c for c in COLUMNS if c not in cols]
    total = len(dups) + len(unknown) + len(missing)
    problems = [f"{path}:1: column {c[:60]!r} appears {n} times" for c, n in dups[:MAX_LINES + 1]]
    problems += [f"{path}:1: unknown column {c[:60]!r}; the columns are {', '.join(COLUMNS)}"
                 for c in unknown[:MAX_LINES + 1]]
    problems += [f"{path}:1: missing column {c!r}; the header must name {', '.join(COLUMNS)}" for c in missing]
    if problems:
        shown = problems[:MAX_LINES] if total > MAX_LINES else problems
        more = [f"... and {total - len(shown):,} more problems in the header"] if total > len(shown) else []
        raise DataError(*shown, *more)
    return {c: cols.index(c) for c in COLUMNS}


def _number(text: str, where: str, col: str, problems: list[str]) -> float:
    try:
        v = float(text)
    except ValueError:
        problems.append(f"{where}: {col} is {text.strip()!r}, not a number")
        return math.nan
    if not math.isfinite(v):
        problems.append(f"{where}: {col} is {text.strip()}; labels must be finite")
    return v


def read_labels(path: Path) -> Labels:
    """Parse LABELS.csv; raises :class:`DataError` with one line per bad row or column."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file; pass the CSV of labels (columns {', '.join(COLUMNS)})")
    try:
        raw = path.read_bytes()
        text = raw.decode("utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read it as UTF-8 text ({exc})") from None
    rows = csv.reader(text.splitlines())
    try:
        return _parse_rows(path, raw, rows)
    except csv.Error as exc:  # a field past the csv module's limit (131,072 characters), a NUL byte
        why = "a field is longer than 131,072 characters" if "field limit" in str(exc) else str(exc)
        raise DataError(f"{path}:{rows.line_num}: {why}; not a labels file of {', '.join(COLUMNS)}") from None


def _parse_rows(path: Path, raw: bytes, rows) -> Labels:
    col = _header(path, next(rows, None))
    names, states, problems, seen = [], [], [], {}
    for line, row in enumerate(rows, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        where = f"{path}:{line}"
        if len(row) != len(col):
            problems.append(f"{where}: {len(row)} values, expected {len(col)} ({', '.join(COLUMNS)})")
            continue
        name = row[col["image"]].strip()
        if name in seen:
            problems.append(f"{where}: image {name!r} is already labelled on line {seen[name]}")
            continue
        seen[name] = line
        names.append(name)
        states.append([_number(row[col[c]], where, c, problems) for c in ("a", "b", "theta")])
    if problems:
        raise DataError(*_capped(problems, "bad rows"))
    if not names:
        raise DataError(f"{path}: has a header but no rows; one row per image")
    return Labels(names=tuple(names), states=np.array(states, dtype=np.float64),
                  sha256=hashlib.sha256(raw).hexdigest())


def _image_files(images_dir: Path) -> dict[str, Path]:
    if not images_dir.is_dir():
        raise DataError(f"{images_dir}: no such directory; pass the folder of PNG or JPEG images")
    files = {p.name: p for p in sorted(images_dir.iterdir())
             if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")}
    if not files:
        raise DataError(f"{images_dir}: holds no .png, .jpg or .jpeg file")
    return files


def _match(labels: Labels, files: dict[str, Path], csv_path: Path, images_dir: Path) -> list[Path]:
    """The image of each row, in row order; every row needs an image and every image a row."""
    missing = [f"{csv_path}: row for {n!r} has no image {images_dir / n}" for n in labels.names if n not in files]
    named = set(labels.names)
    extra = [f"{p}: has no row in {csv_path}" for n, p in files.items() if n not in named]
    problems = _capped(missing, "rows without an image") + _capped(extra, "images without a row")
    if problems:
        raise DataError(*problems)
    return [files[n] for n in labels.names]


def _check_views(labels: Labels, camera: Camera, csv_path: Path) -> None:
    a0, a1, b0, b1 = camera.bounds
    a, b = labels.states[:, 0], labels.states[:, 1]
    out = np.flatnonzero((a < a0) | (a > a1) | (b < b0) | (b > b1))
    problems = [f"{csv_path}: {labels.names[i]!r} at (a, b) = ({a[i]:.4g}, {b[i]:.4g}) lies outside the camera view "
                f"a in [{a0:.4g}, {a1:.4g}], b in [{b0:.4g}, {b1:.4g}] (camera.center, camera.extent)" for i in out]
    if problems:
        raise DataError(*_capped(problems, "positions outside the view"))


def _decode(path: Path) -> np.ndarray | None:
    """The image as RGB uint8 ``(H, W, 3)``, or None when it cannot be decoded."""
    import cv2

    data = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class _Sizes:
    """Sizes seen so far; the problems they make (unreadable, not square, not camera.size, mixed)."""

    def __init__(self, size: int, images_dir: Path) -> None:
        self.size, self.dir = size, images_dir
        self.by_size: dict[tuple[int, int], list[str]] = {}
        self.unreadable: list[str] = []

    def see(self, path: Path, wh: tuple[int, int] | None) -> bool:
        """Record one image's (width, height) (None: unreadable); True when it is the camera's size."""
        if wh is None:
            self.unreadable.append(f"{path}: not a readable PNG or JPEG image")
            return False
        self.by_size.setdefault(wh, []).append(path.name)
        return wh == (self.size, self.size)

    def problems(self) -> list[str]:
        out = _capped(self.unreadable, "unreadable images")
        if len(self.by_size) > 1:
            parts = ", ".join(f"{len(v)} are {w}x{h} (e.g. {v[0]})" for (w, h), v in sorted(self.by_size.items()))
            out.append(f"{self.dir}: images of mixed sizes: {parts}; every image must be "
                       f"{self.size}x{self.size} (camera.size)")
        elif self.by_size:
            ((w, h),) = self.by_size
            if w != h:
                out.append(f"{self.dir}: the images are {w}x{h} (width x height); percopt's camera is square")
            elif w != self.size:
                out.append(f"{self.dir}: the images are {w}x{h} but camera.size is {self.size}; pass "
                           f"--set camera.size={w} (and the camera that took them)")
        return out


def _check_sizes(paths: list[Path], size: int, images_dir: Path) -> None:
    """Every image's size from its header (Pillow reads only the header; Pillow comes with matplotlib)."""
    from PIL import Image, UnidentifiedImageError

    sizes = _Sizes(size, images_dir)
    for p in paths:
        try:
            with warnings.catch_warnings():  # a large header is refused below, not warned about
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                with Image.open(p) as im:
                    wh = (int(im.size[0]), int(im.size[1])) if im.format in ("PNG", "JPEG", "MPO") else None
        except Image.DecompressionBombError:
            sizes.unreadable.append(f"{p}: its header claims more than {2 * Image.MAX_IMAGE_PIXELS:,} pixels (a "
                                    f"decompression bomb); not decoded, every image must be {size}x{size}")
            continue
        except (OSError, UnidentifiedImageError, ValueError, SyntaxError):
            wh = None
        sizes.see(p, wh)
    problems = sizes.problems()
    if problems:
        raise DataError(*problems)


def _write_shards(tmp: Path, paths: list[Path], states: np.ndarray, cells: np.ndarray, size: int,
                  shard_size: int, sizes: _Sizes, progress: Callable[[int], None] | None) -> list[dict]:
    """Decode and stream the images into shards (hashing as they are written); the shard entries.

    (The headers were checked before; a file whose pixels do not decode to its header's
    size is recorded in ``sizes``, and the caller refuses the whole import.)
    """
    shards = []
    shape = (size, size, 3)
    for i, start in enumerate(range(0, len(paths), shard_size)):
        count = min(shard_size, len(paths) - start)
        names = shard_names(i)
        h_img = hashlib.sha256()
        with open(tmp / names["images"], "wb") as f:
            header = _npy_header((count,) + shape, np.uint8)
            f.write(header)
            h_img.update(header)
            for p in paths[start:start + count]:
                img = _decode(p)
                if sizes.see(p, None if img is None else (img.shape[1], img.shape[0])):
                    data = np.ascontiguousarray(img, dtype=np.uint8).tobytes()
                    f.write(data)
                    h_img.update(data)
                if progress is not None:
                    progress(1)
        digests = {"images": h_img.hexdigest()}
        for key, arr in (("states", states[start:start + count]), ("cells", cells[start:start + count])):
            data = _npy_bytes(np.ascontiguousarray(arr))
            (tmp / names[key]).write_bytes(data)
            digests[key] = hashlib.sha256(data).hexdigest()
        shards.append({"index": i, "start": start, "n": count, **names, "sha256": digests})
    return shards


def import_images(cfg: ExperimentConfig, images_dir: Path, labels_csv: Path, out: Path, *, force: bool = False,
                  progress: Callable[[int], None] | None = None) -> DatasetManifest:
    """Turn ``images_dir`` and ``labels_csv`` into a percopt dataset at ``out``; returns its manifest.

    ``cfg`` gives the camera and scene the images come from (and ``seed``, ``dataset.cells``,
    ``dataset.shard_size``). ``progress(n)`` is called as images are written.

    Raises
    ------
    DataError, ConfigError, ArgumentError
        One line per problem; nothing is left at ``out``.
    """
    images_dir, labels_csv, out = Path(images_dir), Path(labels_csv), Path(out)
    with noting_inputs([("image folder", images_dir), ("labels file", labels_csv)]):  # called from Python too
        check_output_path(out, force, "output directory")
    labels = read_labels(labels_csv)
    paths = _match(labels, _image_files(images_dir), labels_csv, images_dir)
    camera = Camera.from_config(cfg.camera)
    _check_views(labels, camera, labels_csv)
    _check_sizes(paths, camera.size, images_dir)
    table = road_cells(Scene.from_config(cfg.scene), camera, cfg.dataset.cells)
    if table.n_classes == 0:
        raise ConfigError("dataset.cells: no grid cell of the camera view is drivable enough to be a class; "
                          "lower dataset.cells.min_road_fraction or check the camera and roads")
    states = labels.states.astype(np.float32)
    cells = table.label(states[:, :2].astype(np.float64))
    size = camera.size
    shard_size = max(1, min(cfg.dataset.shard_size, MAX_SHARD_BYTES // (size * size * 3)))
    resolved = config_to_dict(cfg)
    resolved["dataset"]["n"] = len(paths)
    resolved["dataset"].pop("workers", None)
    with atomic_dir(out, force=force) as tmp:
        sizes = _Sizes(size, images_dir)
        shards = _write_shards(tmp, paths, states, cells, size, shard_size, sizes, progress)
        problems = sizes.problems()
        if problems:
            raise DataError(*problems)
        a, b = states[:, 0].astype(np.float64), states[:, 1].astype(np.float64)
        manifest = DatasetManifest(
            format_version=FORMAT_VERSION, percopt_version=__version__, config=resolved,
            config_hash=config_hash(resolved), seed=cfg.seed, n=len(paths), image_shape=(size, size, 3),
            camera=camera.to_dict(), cells=table.to_dict(), n_classes=table.n_classes, shards=tuple(shards),
            chunk_size=cfg.dataset.chunk_size, shard_size=shard_size, r_tr=cfg.dataset.r_tr,
            sampling_box=(float(a.min()), float(a.max()), float(b.min()), float(b.max())),
            render={"source": SOURCE, "images": images_dir.name, "labels": labels_csv.name,
                    "labels_sha256": labels.sha256},
        )
        (tmp / MANIFEST).write_bytes(manifest.to_json())  # last: its presence marks completion
    return manifest
