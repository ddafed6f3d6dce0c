"""A model directory's files checked before anything is built or loaded (issue 33).

``model.json`` is validated by a schema (pydantic, as for configs): strict on what loading
needs -- the architecture, the camera, the normalization, the stated bounds (types,
finiteness, ranges) -- and tolerant of informational keys that a later ``percopt train``
adds or drops. The architecture's memory is estimated by arithmetic (the state dict's
elements and the heads' non-persistent buffers) and refused before a tensor is allocated
when it cannot fit; ``model.pt``'s zip archive is measured member by member (compressed
members decompressed as a stream, up to a budget) before ``torch.load`` sees it.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Annotated, Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, ValidationError

from percopt_cli.core.errors import ModelError

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Open(BaseModel):
    """Informational keys beside the checked ones are kept (a newer train may add some)."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False)


class ArchitectureSchema(BaseModel):
    """The fields :class:`~percopt_cli.perception.model.Architecture` takes, with the bounds
    of any network percopt trains (a width of 10^6 or 10,000 stages is not one)."""

    model_config = ConfigDict(extra="forbid")
    head: Literal["cells", "regress", "heatmap"]
    width: StrictInt = Field(ge=1, le=4096)
    depth: list[Annotated[StrictInt, Field(ge=1, le=64)]] = Field(min_length=1, max_length=8)
    stem: Literal["conv", "resnet", "patch"] = "conv"
    stem_stride: StrictInt = Field(2, ge=1, le=8)
    heading: StrictBool = False
    image_size: StrictInt = Field(64, ge=1, le=4096)
    n_classes: StrictInt = Field(0, ge=0, le=1_000_000)
    window: StrictInt = Field(0, ge=0, le=4096)


class CameraSchema(_Open):
    size: StrictInt = Field(ge=1, le=4096)
    center: tuple[Finite, Finite]
    extent: Positive


class NormalizationSchema(_Open):
    mean: tuple[Finite, Finite, Finite]
    std: tuple[Positive, Positive, Positive]


class LevelSchema(_Open):
    delta: Optional[Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)]] = None
    eps_hat_m: Optional[NonNeg] = None
    value: Optional[NonNeg] = None
    eps_hat_px: Optional[NonNeg] = None


class CalibrationMetrics(_Open):
    max_m: Optional[NonNeg] = None
    n: Optional[StrictInt] = Field(None, ge=0)


class MetricsSchema(_Open):
    calibration: Optional[CalibrationMetrics] = None


class ModelMeta(_Open):
    """``model.json``: what loading and the bounds read, checked; the rest kept as written."""

    format_version: StrictInt = Field(ge=1)
    architecture: ArchitectureSchema
    camera: CameraSchema
    normalization: NormalizationSchema
    eps_hat: Optional[LevelSchema] = None
    eps_hat_levels: Optional[dict[str, LevelSchema]] = None
    metrics: Optional[MetricsSchema] = None


def _loc(loc: tuple) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else (f".{p}" if i else str(p)) for i, p in enumerate(loc))


def validate_meta(meta: Any, where: Path) -> None:
    """Raise :class:`ModelError` with one line per problem of ``model.json`` (at most 20)."""
    try:
        ModelMeta.model_validate(meta)
    except ValidationError as exc:
        lines = []
        for err in exc.errors(include_url=False):
            got = err.get("input")
            got = "" if err["type"] == "missing" or isinstance(got, (dict, list)) else f" (got {str(got)[:40]})"
            msg = "must be a finite number" if err["type"] == "finite_number" else err["msg"]
            lines.append(f"{where}: {_loc(err['loc']) or '(top level)'}: {msg}{got}; retrain the model")
        raise ModelError(*lines[:20], *([f"{where}: and {len(lines) - 20} more"] if len(lines) > 20 else [])) from None


# ---------------------------------------------------------------------------- reading

FORMAT_VERSION = 1
"""Version of the model directory format (``model.json`` ``format_version``)."""

WEIGHTS_FILE = "model.pt"
META_FILE = "model.json"


def read_meta(directory) -> dict:
    """Read and check ``model.json`` of a model directory.

    Raises
    ------
    ModelError
        The directory or a file is missing, the JSON is corrupt, or it is from a newer
        format version.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise ModelError(f"{directory}: model directory not found; train one with `percopt train`")
    missing = [f for f in (META_FILE, WEIGHTS_FILE) if not (directory / f).is_file()]
    if missing:
        raise ModelError(
            f"{directory}: incomplete model directory, {' and '.join(missing)} missing; retrain with `percopt train`"
        )
    if (directory / META_FILE).stat().st_size > 64 << 20:
        raise ModelError(f"{directory / META_FILE}: is larger than 64 MiB, not a percopt model.json; retrain the model")
    try:
        meta = json.loads((directory / META_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ModelError(f"{directory / META_FILE}: not valid JSON ({exc}); retrain the model") from None
    if not isinstance(meta, dict):
        raise ModelError(f"{directory / META_FILE}: expected a JSON object; retrain the model")
    version = meta.get("format_version")
    if not isinstance(version, int):
        raise ModelError(f"{directory / META_FILE}: format_version missing or not an integer; retrain the model")
    if version > FORMAT_VERSION:
        raise ModelError(
            f"{directory / META_FILE}: format_version {version} is newer than this percopt reads "
            f"({FORMAT_VERSION}); upgrade percopt"
        )
    for key in ("architecture", "camera", "normalization"):
        if key not in meta:
            raise ModelError(f"{directory / META_FILE}: '{key}' missing; retrain the model")
    validate_meta(meta, directory / META_FILE)  # types, finiteness, bounds of what loading reads
    return meta


def precheck(directory) -> dict:
    """Everything about a model directory that can be checked without torch (a second and
    200 MB to import): ``model.json`` by schema, the architecture's memory, ``model.pt``'s
    archive sizes. Returns the meta. Commands call it before they import torch."""
    directory = Path(directory)
    meta = read_meta(directory)
    arch = ArchitectureSchema.model_validate(meta["architecture"])
    stride = arch.stem_stride * 2 ** (len(arch.depth) - 1)
    if arch.image_size % stride:
        raise ModelError(f"{directory / META_FILE}: architecture is invalid (image_size {arch.image_size} is not "
                         f"divisible by the stride {stride}); retrain the model")
    check_fits(arch, directory / META_FILE)
    check_archive(directory / WEIGHTS_FILE, arch)
    return meta


# ---------------------------------------------------------------------------- sizes


def state_elements(arch) -> tuple[int, int]:
    """``(float32 elements, int64 elements)`` of the network's state dict, by arithmetic
    (the same count as building it: tests/test_model_files.py)."""
    w, f = arch.width, 6  # mean and std buffers
    i64 = 0

    def bn(c: int) -> int:
        nonlocal i64
        i64 += 1  # num_batches_tracked
        return 4 * c

    k = arch.stem_stride if arch.stem == "patch" else 3
    f += 3 * w * k * k + bn(w)
    cin = w
    for i, n in enumerate(arch.depth):
        cout = w * 2**i
        for j in range(n):
            c_in, stride = (cin, 1 if i == 0 else 2) if j == 0 else (cout, 1)
            f += 9 * c_in * cout + bn(cout) + 9 * cout * cout + bn(cout)
            if stride != 1 or c_in != cout:
                f += c_in * cout + bn(cout)
        cin = cout
    if arch.head == "heatmap":
        f += 3 * cin + 3
    elif arch.head == "regress":
        f += 2 * cin + 2
    else:
        f += cin * arch.n_classes + arch.n_classes + 2 * arch.n_classes
    if arch.heading:
        f += 2 * cin + 2
    return f, i64


def build_bytes(arch) -> int:
    """Memory to build the network and load its weights: the state twice (the module and
    the loaded dict), the heatmap head's buffers (centres; with a window, the (h w)^2 mask)."""
    f, i64 = state_elements(arch)
    n = arch.image_size // max(1, arch.stem_stride * 2 ** (len(arch.depth) - 1))
    extra = 8 * n * n if arch.head == "heatmap" else 0
    if arch.head == "heatmap" and arch.window:
        extra += n**4
    return 2 * (4 * f + 8 * i64) + extra


def check_fits(arch, where: Path, available: int | None = None) -> None:
    """Refuse an architecture whose network cannot be built in the memory there is."""
    from percopt_cli.core.resources import available_memory, format_bytes

    need = build_bytes(arch)
    room = available_memory() if available is None else available
    if need > room:
        raise ModelError(f"{where}: the architecture (width {arch.width}, depth {list(arch.depth)}, image "
                         f"{arch.image_size}) needs about {format_bytes(need)} of memory to build "
                         f"({format_bytes(room)} available); it is not a network percopt trained here")


def check_archive(path: Path, arch) -> None:
    """Measure ``model.pt``'s zip members before torch loads them: their sizes must add up
    to about the state dict the architecture has (a 2 MB file that expands to 2 GiB is
    refused after reading at most that budget)."""
    f, i64 = state_elements(arch)
    budget = 2 * (4 * f + 8 * i64) + (16 << 20)  # any dtype up to 8 bytes, plus the pickle and records
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise ModelError(f"{path}: not a torch weights archive ({exc.__class__.__name__}); retrain the model") from None
    with zf:
        infos = zf.infolist()
        if len(infos) > 4 * (f + i64) + 64:
            raise ModelError(f"{path}: {len(infos):,} archive members, far more than the architecture's tensors; "
                             "retrain the model")
        total = 0
        for info in infos:
            total += info.file_size
            if total > budget:
                raise ModelError(f"{path}: its members expand to more than {budget:,} bytes, far more than "
                                 "the architecture's weights; refused before loading")
            if info.compress_type != zipfile.ZIP_STORED:  # torch writes stored members: read, up to the budget
                seen = 0
                try:
                    with zf.open(info) as fh:
                        while chunk := fh.read(1 << 20):
                            seen += len(chunk)
                            if total - info.file_size + seen > budget:
                                raise ModelError(f"{path}: member {info.filename} expands past {budget:,} bytes, far "
                                                 "more than the architecture's weights; refused before loading")
                except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
                    raise ModelError(f"{path}: corrupt archive member {info.filename} "
                                     f"({exc.__class__.__name__}); retrain the model") from None

