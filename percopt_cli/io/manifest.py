"""A dataset's ``manifest.json``: what it says, checked field by field before it is used.

The schema (pydantic, as for configs) checks types, finite numbers and ranges, and what
the fields must agree on -- shard files that are plain names in the directory, shards that
tile ``0..n``, an image shape of the camera's size, a cell table of ``n_classes`` cells
inside its grid -- so ``train --data`` and ``gen-data --verify`` read the same rules and a
malformed manifest is one line per problem, never a KeyError. Informational keys are kept.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, StrictStr, ValidationError, model_validator

from percopt_cli.core.atomic import PARTIAL_TAG
from percopt_cli.core.errors import DataError
from percopt_cli.core.reprs import short_repr

if TYPE_CHECKING:
    from percopt_cli.core.config import ExperimentConfig

COMPATIBLE_SECTIONS = ("camera", "scene", "render", "dataset.cells")  # what shapes images and labels: must agree

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
MAX_MANIFEST_BYTES = 256 << 20  # a 10^7-image dataset's manifest is a few MB (its cell table and shard list)

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Count = Annotated[StrictInt, Field(ge=0, le=10**12)]
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,200}$")
_HEX = re.compile(r"^[0-9a-f]{64}$")


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow", allow_inf_nan=False)


def _file_name(v: str) -> str:
    if not _NAME.match(v) or ".." in v:
        raise ValueError(f"must be a plain file name in the dataset directory (got {v[:60]!r})")
    return v


FileName = Annotated[StrictStr, Field(min_length=1)]


class ShardHashes(_Open):
    images: StrictStr = Field(pattern=_HEX.pattern)
    states: StrictStr = Field(pattern=_HEX.pattern)
    cells: StrictStr = Field(pattern=_HEX.pattern)


class ShardSchema(_Open):
    index: Count
    start: Count
    n: Count
    images: FileName
    states: FileName
    cells: FileName
    sha256: ShardHashes

    @model_validator(mode="after")
    def _names(self) -> "ShardSchema":
        for key in ("images", "states", "cells"):
            _file_name(getattr(self, key))
        return self


class CameraSchema(_Open):
    size: StrictInt = Field(ge=1, le=4096)
    center: tuple[Finite, Finite]
    extent: Positive


class CellsSchema(_Open):
    nx: StrictInt = Field(ge=1, le=100_000)
    ny: StrictInt = Field(ge=1, le=100_000)
    origin: tuple[Finite, Finite]
    cell_size: tuple[Positive, Positive]
    index: list[tuple[Count, Count]]
    centres: list[tuple[Finite, Finite]]

    @model_validator(mode="after")
    def _inside(self) -> "CellsSchema":
        if len(self.index) != len(self.centres):
            raise ValueError(f"index has {len(self.index)} cells but centres {len(self.centres)}")
        bad = next((i for i, (x, y) in enumerate(self.index) if x >= self.nx or y >= self.ny), None)
        if bad is not None:
            raise ValueError(f"index[{bad}] = {list(self.index[bad])} lies outside the {self.nx} x {self.ny} grid")
        return self


class ManifestSchema(_Open):
    format_version: Literal[1]
    percopt_version: StrictStr
    config: dict[str, Any]
    config_hash: StrictStr
    seed: Count
    n: Count
    image_shape: tuple[Annotated[StrictInt, Field(ge=1, le=4096)], Annotated[StrictInt, Field(ge=1, le=4096)],
                       Literal[3]]
    camera: CameraSchema
    cells: CellsSchema
    n_classes: Count
    shards: list[ShardSchema] = Field(max_length=1_000_000)
    chunk_size: StrictInt = Field(ge=1)
    shard_size: StrictInt = Field(ge=1)
    r_tr: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    sampling_box: tuple[Finite, Finite, Finite, Finite]
    render: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _agree(self) -> "ManifestSchema":
        size = self.camera.size
        if tuple(self.image_shape[:2]) != (size, size):
            raise ValueError(f"image_shape {list(self.image_shape)} is not the camera's {size} x {size} x 3")
        if len(self.cells.index) != self.n_classes:
            raise ValueError(f"n_classes is {self.n_classes} but the cell table has {len(self.cells.index)} cells")
        start = 0
        for i, s in enumerate(self.shards):
            if s.index != i or s.start != start:
                raise ValueError(f"shards[{i}] has index {s.index} and start {s.start}; expected {i} and {start} "
                                 "(the shards tile the images in order)")
            start += s.n
        if start != self.n:
            raise ValueError(f"the shards hold {start} images but n is {self.n}")
        return self


def _loc(loc: tuple) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else (f".{p}" if i else str(p)) for i, p in enumerate(loc))


def validate(d: Any, source: str) -> None:
    """Raise :class:`DataError`, one line per problem (at most 20 and a count), unless ``d``
    is a manifest this percopt reads."""
    if not isinstance(d, dict):
        raise DataError(f"{source}: must be a JSON object; regenerate the dataset with percopt gen-data")
    if "format_version" in d and d["format_version"] != FORMAT_VERSION:
        raise DataError(f"{source}: format_version is {str(d['format_version'])[:20]} but this percopt reads "
                        f"{FORMAT_VERSION}; regenerate the dataset")
    try:
        ManifestSchema.model_validate(d)
    except ValidationError as exc:
        lines = []
        for err in exc.errors(include_url=False):
            got = err.get("input")
            got = "" if err["type"] == "missing" or isinstance(got, (dict, list)) else f" (got {str(got)[:40]})"
            msg = {"finite_number": "must be a finite number", "missing": "missing"}.get(
                err["type"], err["msg"].removeprefix("Value error, "))
            lines.append(f"{source}: {_loc(err['loc']) or '(top level)'}: {msg}{got}")
        more = [f"{source}: and {len(lines) - 20:,} more"] if len(lines) > 21 else []
        raise DataError(*(lines[:20] if more else lines), *more,
                        f"{source}: regenerate the dataset with percopt gen-data") from None




@dataclass(frozen=True)
class DatasetManifest:
    """What ``manifest.json`` says about a dataset (written last; it marks the dataset complete).

    ``shards`` lists, per shard: ``index``, ``start`` (global index of its first image),
    ``n``, the three file names (``images``, ``states``, ``cells``) and ``sha256`` (a
    mapping from those keys to the hex digest of each file).
    """

    __repr__ = short_repr

    format_version: int
    percopt_version: str
    config: dict[str, Any]
    config_hash: str
    seed: int
    n: int
    image_shape: tuple[int, int, int]
    camera: dict[str, Any]
    cells: dict[str, Any]
    n_classes: int
    shards: tuple[dict[str, Any], ...]
    chunk_size: int
    shard_size: int
    r_tr: float
    sampling_box: tuple[float, float, float, float]
    render: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format_version": self.format_version,
            "percopt_version": self.percopt_version,
            "seed": self.seed,
            "n": self.n,
            "image_shape": list(self.image_shape),
            "camera": self.camera,
            "n_classes": self.n_classes,
            "chunk_size": self.chunk_size,
            "shard_size": self.shard_size,
            "r_tr": self.r_tr,
            "sampling_box": list(self.sampling_box),
            "render": self.render,
            "shards": [dict(s) for s in self.shards],
            "config_hash": self.config_hash,
            "config": self.config,
            "cells": self.cells,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = MANIFEST) -> "DatasetManifest":
        """The manifest of ``d`` after :func:`validate` (one line per problem, DataError)."""
        validate(d, source)
        return cls(
            format_version=int(d["format_version"]),
            percopt_version=str(d["percopt_version"]),
            config=dict(d["config"]),
            config_hash=str(d["config_hash"]),
            seed=int(d["seed"]),
            n=int(d["n"]),
            image_shape=tuple(int(v) for v in d["image_shape"]),
            camera=dict(d["camera"]),
            cells=dict(d["cells"]),
            n_classes=int(d["n_classes"]),
            shards=tuple(dict(s) for s in d["shards"]),
            chunk_size=int(d["chunk_size"]),
            shard_size=int(d["shard_size"]),
            r_tr=float(d["r_tr"]),
            sampling_box=tuple(float(v) for v in d["sampling_box"]),
            render=dict(d.get("render", {})),
        )

    def to_json(self) -> bytes:
        return (json.dumps(self.to_dict(), indent=1) + "\n").encode()


def read_manifest(path: Path) -> tuple[DatasetManifest, bytes]:
    """``(manifest, its bytes)`` of a dataset directory; DataError with one line per problem."""
    path = Path(path)
    if PARTIAL_TAG in path.name:
        raise DataError(f"{path}: is an incomplete dataset left by an interrupted gen-data; delete it and regenerate")
    if not path.exists():
        raise DataError(f"{path}: dataset directory not found")
    if not path.is_dir():
        raise DataError(f"{path}: is not a directory; pass the dataset directory written by percopt gen-data")
    mf = path / MANIFEST
    if not mf.is_file():
        raise DataError(f"{mf}: missing; {path} is not a complete percopt dataset (regenerate it with percopt gen-data)")
    if mf.stat().st_size > MAX_MANIFEST_BYTES:
        raise DataError(f"{mf}: is larger than {MAX_MANIFEST_BYTES >> 20} MiB, not a percopt manifest; "
                        "regenerate the dataset")
    try:
        raw = mf.read_bytes()
        data = json.loads(raw)
    except OSError as exc:
        raise DataError(f"{mf}: cannot read ({exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        where = f":{exc.lineno}:{exc.colno}" if isinstance(exc, json.JSONDecodeError) else ""
        raise DataError(f"{mf}{where}: not valid JSON; the dataset is corrupt, regenerate it") from None
    return DatasetManifest.from_dict(data, source=str(mf)), raw


def _section(d: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        d = d.get(part, {}) if isinstance(d, dict) else {}
    return d


def check_compatible(manifest: DatasetManifest, cfg: ExperimentConfig, source: str | None = None) -> None:
    """Raise :class:`DataError` naming every value of camera, scene, render, dataset.cells that differs.

    (``render`` is not compared for a dataset of imported images: nothing rendered them.)

    The fix names the ``--set`` that reproduces the dataset's value.
    """
    from percopt_cli.core.config import config_to_dict, flat_fields

    where = source or MANIFEST
    ours = config_to_dict(cfg)
    problems = []
    # Imported images (percopt import-data) were not rendered: the render section does not shape them.
    imported = manifest.render.get("source") == "import-data"
    for sec in COMPATIBLE_SECTIONS:
        if imported and sec == "render":
            continue
        a = flat_fields(_section(manifest.config, sec), sec)
        b = flat_fields(_section(ours, sec), sec)
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                old = json.dumps(a.get(key))
                problems.append(
                    f"{where}: {key} is {old} but the config asks for {json.dumps(b.get(key))}; "
                    f"regenerate the dataset or pass --set {key}={old}"
                )
    if problems:
        raise DataError(*problems)
